"""Thin geometry, back faces and grazing angles (docs/robustness.md)."""
import numpy as np

from nbf_addon import sphere
from nbf_addon.bake import ray_offset
from nbf_addon.shade import ReferenceShader
from tests.test_bake import bake as _bake, point_samples, quad  # the bake tests' own helpers


def bake(samples, tris, n=16):
    return _bake(samples, tris, n)


def test_a_thin_slab_neither_leaks_nor_shadows_itself():
    # a slab 4 units wide whose faces are three ray offsets apart
    top = quad(2.0, 0.0)
    t = 3 * ray_offset(np.concatenate([top, quad(2.0, -1.0)]).astype(np.float32))
    slab = np.concatenate([top, quad(2.0, -t, flip=True)])
    pts = [[x, y, 0.0] for x in (-1.0, 0.0, 1.0) for y in (-1.0, 0.5)]
    up = bake(point_samples(pts, [[0, 0, 1]] * len(pts)), slab).visibility().astype(bool)
    above = sphere.texel_directions(16)[:, 2] > 0
    assert np.array_equal(up, np.tile(above, (len(pts), 1)))  # the top face sees its whole sky
    # the bottom face, looking down, sees the ground-facing hemisphere: the top face 3 offsets
    # above it never blocks it
    below = [[p[0], p[1], -t] for p in pts]
    down = bake(point_samples(below, [[0, 0, -1]] * len(pts)), slab).visibility().astype(bool)
    assert np.array_equal(down, np.tile(sphere.texel_directions(16)[:, 2] < 0, (len(pts), 1)))


def test_a_small_object_beside_a_large_ground_plane_does_not_leak_light_under_it():
    """A 1 cm box 1 mm above a 200 m ground: the box's bottom face sees only the ground. The rays'
    offset scales with the box, not with the scene (whose 200 m put the origins under the plane)."""
    ground = quad(100.0, 0.0)
    box_bottom = quad(0.005, 0.001, flip=True)
    pts = [[x, y, 0.001] for x in (-0.004, 0.0, 0.004) for y in (-0.004, 0.004)]
    down = bake(point_samples(pts, [[0, 0, -1]] * len(pts)), np.concatenate([ground, box_bottom]))
    assert down.visibility().sum() == 0
    assert down.stats["ray_offset"] < 1e-4  # against the 2.8 cm of the scene's scale


def test_a_thin_occluder_blocks_light_from_either_side():
    pts = [[0.0, 0.0, 0.0]]
    s = point_samples(pts, [[0, 0, 1]])
    front = bake(s, quad(0.5, 1.0)).visibility()
    back = bake(s, quad(0.5, 1.0, flip=True)).visibility()  # the occluder's back face toward the texel
    assert np.array_equal(front, back) and front.sum() < (sphere.texel_directions(16)[:, 2] > 0).sum()


def test_grazing_light_fades_to_zero_and_never_goes_negative():
    n = 64
    s = point_samples([[0.0, 0.0, 0.0]], [[0, 0, 1]])
    r = bake(s, quad(1.0, -5.0), n)  # nothing above: only the cosine matters
    shader = ReferenceShader(r)
    dirs = sphere.texel_directions(n)
    values = []
    for elevation in np.radians([20.0, 10.0, 5.0, 2.0, 1.0, 0.5, 0.0, -0.5, -2.0]):
        light = np.zeros((n * n, 3), np.float32)
        d = np.array([np.cos(elevation), 0.0, np.sin(elevation)])
        light[sphere.direction_to_texel(d[None], n)[0]] = 1e4  # a one-texel sun
        values.append(float(shader.shade(light)[0, 0]))
    assert all(v >= 0.0 for v in values)
    assert values[0] > values[1] > values[2] > 0.0  # falls with the elevation
    assert values[-1] == 0.0  # below the horizon: nothing
    texel_cos = [float(dirs[sphere.direction_to_texel(np.array([[np.cos(e), 0, np.sin(e)]]), n)[0], 2])
                 for e in np.radians([20.0, 10.0, 5.0, 2.0, 1.0, 0.5, 0.0, -0.5, -2.0])]
    omega = sphere.texel_solid_angle(n)
    expected = [0.8 / np.pi * 1e4 * max(c, 0.0) * omega for c in texel_cos]
    assert np.allclose(values, expected, rtol=1e-4, atol=1e-6)  # exactly the clamped cosine of the sun's texel
