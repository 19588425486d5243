"""Rotations that are not orthonormal, near gimbal lock, or not rotations at all (docs/robustness.md)."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from nbf_addon import datasets, envmap, sphere
from nbf_addon.errors import InputError

_IMG = {}


def _equirect():
    if "img" not in _IMG:
        _IMG["img"] = datasets._small_equirect("city")
    return _IMG["img"]


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(0.5, 2.0), shear=st.floats(-0.05, 0.05))
def test_a_scaled_or_slightly_sheared_matrix_is_its_nearest_rotation(seed, scale, shear):
    r = datasets.random_rotation(np.random.default_rng(seed))
    m = scale * (r + shear * np.triu(np.ones((3, 3)), 1))
    near = sphere.nearest_rotation(m)
    assert np.allclose(near @ near.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(near), 1.0)
    assert np.abs(near - r).max() < 3 * abs(shear) + 1e-9


def test_the_light_of_a_drifted_matrix_equals_the_light_of_its_rotation():
    r = sphere.euler_xyz_matrix((0.3, -1.1, 2.0))
    drifted = 1.02 * r + 1e-3 * np.random.default_rng(1).normal(size=(3, 3))
    exact = envmap.equirect_to_octahedral(_equirect(), 16, sphere.nearest_rotation(drifted))
    assert np.array_equal(envmap.equirect_to_octahedral(_equirect(), 16, drifted), exact)
    fast = envmap.FastRotation(_equirect(), 16)
    assert np.array_equal(fast.light(drifted), fast.light(sphere.nearest_rotation(drifted)))


@pytest.mark.parametrize("bad", [np.zeros((3, 3)), np.diag([1.0, 1.0, -1.0]), np.diag([1.0, 1.0, 1e-12]),
                                 np.full((3, 3), np.nan), np.diag([1.0, 1.0, 5.0]), np.eye(2)])
def test_matrices_that_are_not_rotations_are_refused(bad):
    with pytest.raises(InputError):
        envmap.equirect_to_octahedral(_equirect(), 8, bad)


def test_shading_is_continuous_through_gimbal_lock():
    # Euler XYZ at y = pi/2 loses a degree of freedom; the light must not jump as y crosses it
    lights = [envmap.FastRotation(_equirect(), 16).light(sphere.euler_xyz_matrix((0.7, np.pi / 2 + e, -0.4)))
              for e in (-2e-3, -1e-3, 0.0, 1e-3, 2e-3)]
    total = [float(x.sum()) for x in lights]
    assert max(total) - min(total) < 1e-3 * max(total)  # energy kept
    steps = [np.abs(a - b).sum() / np.abs(a).sum() for a, b in zip(lights, lights[1:])]
    assert max(steps) < 0.05
