"""Property tests of the spherical conventions (nbf_addon.sphere)."""
import numpy as np
from hypothesis import given, settings, strategies as st

from nbf_addon import envmap, sphere

unit = st.floats(0.0, 1.0, allow_nan=False)
angles = st.floats(-2 * np.pi, 2 * np.pi, allow_nan=False)


def random_dirs(seed, n=2000):
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@given(st.integers(0, 2**32 - 1))
def test_sphere_square_round_trip(seed):
    d = random_dirs(seed)
    u, v = sphere.equal_area_sphere_to_square(d)
    assert np.all((u >= 0) & (u <= 1) & (v >= 0) & (v <= 1))
    assert np.abs(sphere.equal_area_square_to_sphere(u, v) - d).max() < 1e-5


@given(st.lists(st.tuples(unit, unit), min_size=1, max_size=50))
def test_square_sphere_round_trip_and_unit_length(points):
    u, v = np.array(points).T
    d = sphere.equal_area_square_to_sphere(u, v)
    assert np.allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)
    d2 = sphere.equal_area_square_to_sphere(*sphere.equal_area_sphere_to_square(d))
    assert np.abs(d2 - d).max() < 1e-5


def _spherical_triangle_area(a, b, c):
    # Van Oosterom & Strackee 1983: tan(E/2) = |a.(b x c)| / (1 + a.b + b.c + c.a)
    num = np.abs(np.einsum("...i,...i->...", a, np.cross(b, c)))
    den = 1 + np.einsum("...i,...i->...", a, b) + np.einsum("...i,...i->...", b, c) + np.einsum("...i,...i->...", c, a)
    return 2 * np.arctan2(num, den)


def texel_solid_angles(n, sub=8):
    """Each texel's solid angle, by cutting it into sub x sub quads of two spherical triangles."""
    g = np.arange(n * sub + 1) / (n * sub)
    u, v = np.meshgrid(g, g)
    p = sphere.equal_area_square_to_sphere(u, v)
    a, b, c, d = p[:-1, :-1], p[:-1, 1:], p[1:, 1:], p[1:, :-1]
    area = _spherical_triangle_area(a, b, c) + _spherical_triangle_area(a, c, d)
    return area.reshape(n, sub, n, sub).sum(axis=(1, 3))


@settings(max_examples=8, deadline=None)
@given(st.sampled_from([4, 8, 16, 32, 64]))
def test_every_texel_has_equal_solid_angle(n):
    omega = texel_solid_angles(n)
    assert np.abs(omega / sphere.texel_solid_angle(n) - 1).max() < 0.005
    assert abs(omega.sum() - 4 * np.pi) < 1e-6


@given(st.sampled_from([8, 16, 32, 64, 128]), st.floats(1e-3, 1e3))
def test_constant_map_integrates_to_4pi(n, value):
    light = np.full((n * n, 3), value, dtype=np.float32)
    assert np.allclose(envmap.octahedral_integral(light, n), 4 * np.pi * value, rtol=1e-6)


def test_texel_directions_match_direction_to_texel():
    for n in (4, 16, 64):
        d = sphere.texel_directions(n)
        assert np.array_equal(sphere.direction_to_texel(d, n), np.arange(n * n))


@settings(max_examples=20)
@given(st.sampled_from([8, 16, 32]), st.integers(-3, -1) | st.integers(0, 2), st.data())
def test_wrap_across_seam_reaches_the_neighbour_on_the_sphere(n, offset, data):
    """A texel one step outside the square, wrapped, is a neighbour on the sphere of the edge texel."""
    row = data.draw(st.integers(0, n - 1))
    step = np.sqrt(sphere.texel_solid_angle(n))  # ~angular texel width
    dirs = sphere.texel_directions(n)
    for col, edge in (((-1, row), (0, row)), ((n, row), (n - 1, row)), ((row, -1), (row, 0)), ((row, n), (row, n - 1))):
        wc, wr = sphere.wrap_equal_area_square(np.array([col[0]]), np.array([col[1]]), n)
        assert 0 <= wc[0] < n and 0 <= wr[0] < n
        a = dirs[wr[0] * n + wc[0]]
        b = dirs[edge[1] * n + edge[0]]
        assert np.arccos(np.clip(a @ b, -1, 1)) < 2.5 * step


@given(angles, angles, angles)
def test_euler_xyz_is_a_rotation(x, y, z):
    r = sphere.euler_xyz_matrix((x, y, z))
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(r), 1.0)


def test_euler_xyz_order_rotates_x_first():
    # a quarter turn about X then a quarter turn about Z sends +Y to +Z (X first) and +Z to -X... check one
    r = sphere.euler_xyz_matrix((np.pi / 2, 0, np.pi / 2))
    assert np.allclose(r @ [0, 1, 0], [0, 0, 1], atol=1e-12)  # Rx: y -> z; Rz leaves z
    assert np.allclose(r @ [0, 0, 1], [1, 0, 0], atol=1e-12)  # Rx: z -> -y; Rz: -y -> x


@given(st.integers(0, 2**32 - 1))
def test_equirect_round_trip(seed):
    d = random_dirs(seed)
    u, v = sphere.direction_to_equirect(d)
    assert np.abs(sphere.equirect_to_direction(u, v) - d).max() < 1e-9


def test_equirect_convention_of_contract():
    # +X at u = 0.5, +Y at u = 0.25, top (+Z) at v = 1
    u, v = sphere.direction_to_equirect(np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]))
    assert np.allclose(u[:2], [0.5, 0.25]) and np.isclose(v[2], 1.0)


def smooth_light(q):
    """A smooth, asymmetric spherical function to resample."""
    return 1.0 + 0.8 * q[..., 0] + 0.5 * q[..., 1] * q[..., 2] + 0.3 * np.exp(4 * (q[..., 2] - 1))


@settings(max_examples=10, deadline=None)
@given(angles, angles, angles)
def test_rotating_the_map_equals_rotating_the_lookup(x, y, z):
    """Rotation R applied to the map: the resampled texel at world d holds the map's value at R d."""
    h, w, n = 256, 512, 16
    rows, cols = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    q = sphere.equirect_to_direction(cols, 1.0 - rows)  # row 0 at the top
    equirect = np.repeat(smooth_light(q)[..., None], 3, axis=2).astype(np.float32)
    r = sphere.euler_xyz_matrix((x, y, z))
    light = envmap.equirect_to_octahedral(equirect, n, r)[:, 0]
    # expected: the mean of the light at R d over each texel (equal-area sub-samples of the texel)
    sub = 8
    g = (np.arange(n * sub) + 0.5) / (n * sub)
    u, v = np.meshgrid(g, g)
    d = sphere.equal_area_square_to_sphere(u, v)
    expected = smooth_light(d @ r.T).reshape(n, sub, n, sub).mean(axis=(1, 3)).ravel()
    assert np.abs(light - expected).max() < 0.02 * np.abs(expected).max()
    # and energy is preserved under any rotation
    assert np.isclose(envmap.octahedral_integral(light[:, None], n)[0],
                      envmap.equirect_integral(equirect)[0], rtol=1e-5)
