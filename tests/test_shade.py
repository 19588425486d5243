"""Reference shading: the exact discrete integral."""
import numpy as np
import pytest

from nbf_addon import envmap, scenes, sphere
from nbf_addon.bake import BakeJob
from nbf_addon.errors import InputError
from nbf_addon.shade import ReferenceShader, relative_rmse, to_texture


@pytest.fixture(scope="module")
def scene_bake():
    receivers, occluders = scenes.default_scene()
    s = receivers[0].rasterize(16)
    albedo = np.random.default_rng(1).uniform(0.2, 0.9, (len(s.texel_index), 3)).astype(np.float32)
    return BakeJob(s, scenes.all_triangles(receivers + occluders), albedo, 16).run()


def test_reference_equals_the_sum_written_out(scene_bake):
    light = np.random.default_rng(2).uniform(0, 5, (256, 3)).astype(np.float32)
    out = ReferenceShader(scene_bake).shade(light)
    d = sphere.texel_directions(16).astype(np.float64)
    vis = scene_bake.visibility().astype(np.float64)
    for i in (0, 37, 200):
        cos = np.maximum(d @ scene_bake.normal[i].astype(np.float64), 0)
        expected = scene_bake.albedo[i] / np.pi * ((vis[i] * cos) @ light.astype(np.float64)) * (4 * np.pi / 256)
        assert np.allclose(out[i], expected, rtol=1e-5)


def test_chunked_path_equals_matrix_path(scene_bake):
    light = np.random.default_rng(3).uniform(0, 5, (256, 3)).astype(np.float32)
    a = ReferenceShader(scene_bake).shade(light)
    b = ReferenceShader(scene_bake, max_entries=4096)
    assert b.matrix is None
    assert np.allclose(a, b.shade(light), rtol=1e-5)


def test_open_plane_under_unit_light_returns_its_albedo():
    p = scenes.plane()
    s = p.rasterize(4)
    r = BakeJob(s, p.triangle_positions, np.full((16, 3), 0.6, np.float32), 32).run()
    out = ReferenceShader(r).shade(np.ones((1024, 3), np.float32))
    assert np.allclose(out, 0.6, rtol=0.01)  # (a/pi) * integral of cos over the hemisphere = a


def test_wrong_light_resolution_is_a_clear_error(scene_bake):
    with pytest.raises(InputError, match="direction_res 16"):
        ReferenceShader(scene_bake).shade(np.ones((64, 3)))


def test_texture_layout_and_alpha(scene_bake):
    rad = np.ones((scene_bake.n_texels, 3), np.float32)
    tex = to_texture(scene_bake, rad)
    assert tex.shape == (16, 16, 4)
    assert np.array_equal(tex[..., 3].ravel() > 0, np.isin(np.arange(256), scene_bake.texel_index))


def test_bright_sun_shading_stays_finite_and_linear(scene_bake):
    sky = np.full((32, 64, 3), 0.1, np.float32)
    sky[5, 10] = 3.5e4
    light = envmap.equirect_to_octahedral(sky, 16)
    sh = ReferenceShader(scene_bake)
    out = sh.shade(light)
    assert np.isfinite(out).all()
    assert relative_rmse(sh.shade(2 * light), 2 * out) < 1e-6


def test_uv_borders_are_dilated_without_touching_covered_texels_or_alpha():
    uv = np.array([[[0.2, 0.2], [0.8, 0.2], [0.2, 0.8]]])
    pos = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], float)
    nrm = np.zeros((1, 3, 3))
    nrm[..., 2] = 1
    from nbf_addon.raster import rasterize

    s = rasterize(uv, pos, nrm, 16)
    r = BakeJob(s, pos.astype(np.float32), np.full((len(s.texel_index), 3), 0.5, np.float32), 8).run()
    rad = np.random.default_rng(0).uniform(1, 2, (r.n_texels, 3)).astype(np.float32)
    plain = to_texture(r, rad, margin=0)
    tex = to_texture(r, rad, margin=2)
    covered = plain[..., 3] > 0
    assert np.array_equal(tex[covered], plain[covered]) and np.array_equal(tex[..., 3], plain[..., 3])
    def grow(mask, steps):
        for _ in range(steps):
            pad = np.pad(mask, 1)
            mask = np.any([pad[dy:dy + 16, dx:dx + 16] for dy in range(3) for dx in range(3)], axis=0)
        return mask

    ring = grow(covered, 2) & ~covered  # uncovered texels within 2 of a covered one
    assert ring.sum() > 0
    assert np.all(tex[ring, :3] >= 1) and np.all(tex[ring, :3] <= 2)  # means of neighbours in [1, 2]
    assert np.all(tex[~grow(covered, 2), :3] == 0)
    # the first ring: each texel is the mean of its covered 8-neighbours
    first = grow(covered, 1) & ~covered
    for y, x in zip(*np.nonzero(first)):
        near = [(y + dy, x + dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)
                if (dy or dx) and 0 <= y + dy < 16 and 0 <= x + dx < 16 and covered[y + dy, x + dx]]
        np.testing.assert_allclose(tex[y, x, :3], np.mean([plain[p][:3] for p in near], axis=0), rtol=1e-6)
    # the rings are kept on the bake: a second texture of other radiance uses them rightly
    assert any(isinstance(k, tuple) and k[0] == "dilation" for k in r.memo)
    again = to_texture(r, rad * 2, margin=2)
    assert np.array_equal(again[..., :3], tex[..., :3] * 2) and np.array_equal(again[..., 3], tex[..., 3])


def _ggx_rho_cos_written_out(w, n, wo, roughness):
    """GGX rho(w, wo) (n.w) as the textbook writes it, one direction at a time in float64: the half
    vector normalised, D, and the height-correlated Smith G2 over 4 (n.w)(n.wo)."""
    a2 = max(roughness, 1e-3) ** 4
    ci, co = float(n @ w), float(n @ wo)
    if ci <= 0 or co <= 0:
        return 0.0
    h = (w + wo) / np.linalg.norm(w + wo)
    d = a2 / (np.pi * ((n @ h) ** 2 * (a2 - 1) + 1) ** 2)

    def lam(c):
        return 0.5 * (-1 + np.sqrt(1 + a2 * (1 - c * c) / (c * c)))
    return d / (1 + lam(ci) + lam(co)) / (4 * ci * co) * ci


def test_ggx_slice_equals_the_textbook_formula_to_float32_precision():
    from nbf_addon.glossy import ggx_slice_cos, roughness_floor

    rng = np.random.default_rng(7)
    d = sphere.texel_directions(32).astype(np.float64)
    m = 40
    n = rng.normal(size=(m, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    wo = rng.normal(size=(m, 3))
    wo[:5] = n[:5] * 0.01 + np.cross(n[:5], [0.0, 0.0, 1.0])  # grazing views
    wo[5:20] = n[5:20] * rng.uniform(1e-4, 1e-2, (15, 1)) + np.cross(n[5:20], rng.normal(size=(15, 3)))
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    r = rng.uniform(roughness_floor(128), 1.0, m)
    got = ggx_slice_cos(d.astype(np.float32), n, wo, r)  # float32 directions, as the shaders pass them
    assert got.dtype == np.float32 and np.isfinite(got).all()
    for i in range(m):
        want = np.array([_ggx_rho_cos_written_out(w, n[i], wo[i], r[i]) for w in d])
        assert np.array_equal(got[i] > 0, want > 0)
        assert np.max(np.abs(got[i] - want)) <= 1e-3 * want.max()
    # never above the lobe's peak: D <= 1 / (pi alpha^2) and G2 <= 1, also when light and view graze
    peak = 1.0 / (4 * np.pi * r ** 4 * np.maximum(np.einsum("mc,mc->m", n, wo), 1e-6))
    assert np.all(got <= peak[:, None] * (1 + 1e-4))
    # a view exactly opposite a direction (w + wo = 0, n.h = 0/0) is 0 there, not NaN
    up = np.array([[0.0, 0.0, 1.0]])
    opposite = ggx_slice_cos(d, up, -d[d[:, 2] < 0][:1], np.array([0.5]))
    assert np.isfinite(opposite).all() and opposite.max() > 0
    # a camera at the texel itself (a zero view vector): nothing is seen, and nothing is NaN
    with np.errstate(all="raise"):
        at = ggx_slice_cos(d, up, np.zeros((1, 3)), np.array([0.5]))
    assert np.all(at == 0)


def test_the_largest_lobe_values_are_argpartitions_and_ties_go_to_the_nearer_candidate():
    from nbf_addon import glossy

    rng = np.random.default_rng(8)
    rho = rng.random((5000, 256)).astype(np.float32)  # more rows than a chunk
    rho[:, 200:] = 0.0
    rho[3, :] = 0.0  # a texel at grazing light: every candidate ties
    rho[4, 10:] = -0.0  # -0 is 0
    rho[5] = 0.0
    rho[5, [7, 9]] = [2.0, 1.0]
    top = glossy._largest(rho, 32)
    assert top.shape == (5000, 32) and top.dtype == np.intp
    want = np.argpartition(-rho, 31, axis=1)[:, :32]
    ok = np.ones(5000, bool)
    ok[[3, 4, 5]] = False
    assert np.array_equal(np.sort(top[ok], axis=1), np.sort(want[ok], axis=1))  # no ties: the same sets
    values = np.take_along_axis(rho, top, axis=1)
    assert (np.diff(values, axis=1) <= 0).all()  # descending
    assert np.array_equal(top[3], np.arange(32))  # ties to the lower column
    assert np.array_equal(np.sort(top[4]), np.arange(32))
    assert list(top[5, :2]) == [7, 9] and np.array_equal(top[5, 2:], [c for c in range(34) if c not in (7, 9)][:30])


@pytest.mark.parametrize("scene", ["default", "sphere"])
def test_glossy_rows_over_the_live_directions_equal_ggx_everywhere(scene):
    """GlossyReferenceShader.rows evaluates GGX only above some texel's horizon in each chunk: the
    rows equal GGX over every direction times V, on the plane (every chunk one hemisphere) and on
    the sphere (chunks of spread normals, some seen from behind), with the lobe cores the same."""
    from nbf_addon import glossy

    receivers, occluders = scenes.default_scene() if scene == "default" else scenes.sphere_scene()
    s = receivers[0].rasterize(24)
    m = len(s.texel_index)
    bake = BakeJob(s, scenes.all_triangles(receivers + occluders), np.zeros((m, 3), np.float32), 16,
                   glossy_tint=np.full((m, 3), 0.9, np.float32), roughness=np.full(m, 0.3, np.float32)).run()
    camera = (0.5, -6.0, 4.0)
    g = glossy.GlossyReferenceShader(bake, camera, chunk=8)
    live = g._live(0, len(g.active)).sum(axis=1)
    assert np.any(live <= glossy.LIVE_SHARE * 256)  # the path under test is taken
    if scene == "default":
        assert np.all(live < 0.6 * 256)  # one normal: a hemisphere and the margin
    else:
        assert np.any(live > glossy.LIVE_SHARE * 256) and 0.2 < g.facing.mean() < 0.8
    want = glossy.ggx_slice_cos(g.dirs, bake.normal[g.active], g.views, g.roughness[g.active])
    want *= np.unpackbits(bake.visibility_bits[g.active], axis=1, count=256)
    rows = g.rows(core=8)
    # the same float32 operations on each entry, though over arrays of other shapes, where numpy's
    # vector loops may round the last bit otherwise on another CPU: a skipped live direction would
    # be off by its whole value
    np.testing.assert_allclose(rows, want, rtol=1e-5, atol=1e-7)
    # the cores worked out from those rows equal the cores worked out from GGX at the candidates
    core, values = g.core(size=8)
    again = glossy.GlossyReferenceShader(bake, camera).core(size=8)
    np.testing.assert_array_equal(core, again[0])
    np.testing.assert_allclose(values, again[1], rtol=1e-5, atol=1e-6 * values.max())


def test_relative_error_against_a_black_reference_and_its_json(tmp_path):
    """A black environment or a receiver in full shadow: black against black is no error, and a
    summary holding an infinite error stays strict JSON (null), which any parser reads."""
    import json

    from nbf_addon import io

    black = np.zeros((4, 3), np.float32)
    assert relative_rmse(black, black) == 0.0
    assert relative_rmse(black + 1, black) == float("inf")
    path = str(tmp_path / "summary.json")
    io.atomic_write_json(path, {"errors": {"a": float("inf"), "b": [float("nan"), 0.5]}, "n": 3})

    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")

    with open(path) as f:
        assert json.load(f, parse_constant=refuse) == {"errors": {"a": None, "b": [None, 0.5]}, "n": 3}
