"""SH, Haar and PCA bases: exactness at full budget, orthonormality, storage accounting."""
import numpy as np
import pytest

from nbf_addon import bases, envmap, scenes, sphere
from nbf_addon.bake import BakeJob
from nbf_addon.shade import ReferenceShader, relative_rmse


@pytest.fixture(scope="module")
def scene_bake():
    receivers, occluders = scenes.default_scene()
    s = receivers[0].rasterize(16)
    return BakeJob(s, scenes.all_triangles(receivers + occluders), np.full((len(s.texel_index), 3), 0.8, np.float32),
                   16).run()


@pytest.fixture(scope="module")
def light():
    img = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri("forest"))).radiance
    return envmap.equirect_to_octahedral(img, 16, sphere.euler_xyz_matrix((0.3, 1.0, -0.4)))


def test_real_sh_is_orthonormal_on_the_octahedral_map():
    y = bases.real_sh(6, sphere.texel_directions(64))
    gram = y.T @ y * sphere.texel_solid_angle(64)
    assert np.abs(gram - np.eye(49)).max() < 0.02


def test_real_sh_known_values():
    d = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    y = bases.real_sh(1, d)
    c0, c1 = 0.5 / np.sqrt(np.pi), np.sqrt(3 / (4 * np.pi))
    assert np.allclose(y[:, 0], c0)
    # l = 1: index 1 is m = -1 (y), 2 is m = 0 (z), 3 is m = 1 (x), up to the Condon-Shortley sign
    assert np.allclose(np.abs(y[0, 2]), c1) and np.allclose(np.abs(y[1, 3]), c1) and np.allclose(np.abs(y[2, 1]), c1)


@pytest.mark.parametrize("order", [0, 2, 5])
def test_sh_reproduces_band_limited_light_exactly(scene_bake, order):
    """A light inside the SH band is shaded like REFERENCE, up to the quadrature of the map."""
    y = bases.real_sh(order, sphere.texel_directions(16))
    c = np.random.default_rng(order).normal(size=((order + 1) ** 2, 3))
    light = (y @ c).astype(np.float32)
    sh = bases.SHShader(scene_bake, (order + 1) ** 2)
    ref = ReferenceShader(scene_bake).shade(light)
    assert relative_rmse(sh.shade(light), ref) < 0.05


def test_sh_stops_at_the_order_its_directions_resolve():
    """At 8^2 directions a budget of 192 (order 12) would fit the texels, not the sphere (87% error
    before the cap); capped at order direction_res - 2 it is no worse than the order below."""
    receivers, occluders = scenes.default_scene()
    s = receivers[0].rasterize(8)
    bake = BakeJob(s, scenes.all_triangles(receivers + occluders), np.full((len(s.texel_index), 3), 0.8, np.float32),
                   8).run()
    img = envmap.sanitize(envmap.read_exr(envmap.bundled_hdri("forest"))).radiance
    light = envmap.equirect_to_octahedral(img, 8, sphere.euler_xyz_matrix((0.3, 1.0, -0.4)))
    ref = ReferenceShader(bake).shade(light)
    capped = bases.SHShader(bake, 192)
    assert capped.order == 6 and capped.floats_used == 49
    below = relative_rmse(bases.SHShader(bake, 36).shade(light), ref)
    assert relative_rmse(capped.shade(light), ref) < min(0.1, 1.1 * below)


def test_haar_is_orthonormal_and_inverts():
    m = np.random.default_rng(0).normal(size=(3, 16, 16))
    c = bases.haar2d(m)
    assert np.allclose(bases.ihaar2d(c), m)
    assert np.allclose((c ** 2).sum(axis=(1, 2)), (m ** 2).sum(axis=(1, 2)))


@pytest.mark.parametrize("method", ["HAAR", "PCA"])
def test_full_budget_equals_reference(scene_bake, light, method):
    shader = bases.make_shader(method, scene_bake, 2 * 256)
    assert relative_rmse(shader.shade(light), ReferenceShader(scene_bake).shade(light)) < 1e-4


@pytest.mark.parametrize("method", ["SH", "HAAR", "PCA", "SG"])
def test_error_falls_with_budget(scene_bake, light, method):
    ref = ReferenceShader(scene_bake).shade(light)
    errors = [relative_rmse(bases.make_shader(method, scene_bake, f).shade(light), ref) for f in (16, 48, 192)]
    assert errors[0] > errors[1] > errors[2]


def test_storage_is_counted_as_the_paper_counts(scene_bake):
    assert bases.SHShader(scene_bake, 192).floats_used == 169  # order 12: 13^2 <= 192 < 14^2
    assert bases.HaarShader(scene_bake, 192).floats_used == 192  # 96 kept coefficients, value + index
    assert bases.PCAShader(scene_bake, 192).floats_used == 192
    assert bases.SGShader(scene_bake, 192).floats_used == 192  # 48 lobes of 4 floats


def test_unknown_method_is_a_clear_error(scene_bake):
    with pytest.raises(Exception, match="unknown method 'WAVELET'"):
        bases.make_shader("WAVELET", scene_bake)


def test_sg_reproduces_a_transport_made_of_its_own_lobes(scene_bake, light):
    """Transport rows that are single dictionary lobes are fitted exactly with one lobe each."""
    atoms = bases.SGShader._dictionary(16)
    rng = np.random.default_rng(0)
    pick = rng.integers(len(atoms), size=scene_bake.n_texels)
    rows = (rng.uniform(0.5, 3.0, (scene_bake.n_texels, 1)) * atoms[pick]).astype(np.float32)

    class Synthetic:
        direction_res = 16
        n_texels = scene_bake.n_texels
        albedo = scene_bake.albedo

        def transport(self, a=0, b=None):
            return rows[a:b]

    sg = bases.SGShader(Synthetic(), 4)  # one lobe
    assert sg.sparse.rows is None and np.array_equal(sg.sparse.index[:, 0], pick)
    ref = scene_bake.albedo * (rows @ light * np.float32(4 * np.pi / 256))
    assert relative_rmse(sg.shade(light), ref) < 1e-3


def test_bases_compress_glossy_transport_too(scene_bake, light):
    from nbf_addon.glossy import GlossyReferenceShader, GlossyTransport

    tint = np.zeros((scene_bake.n_texels, 3), np.float32)
    tint[::2] = (0.9, 0.7, 0.5)
    exact = GlossyReferenceShader(scene_bake, (0.5, -6.0, 4.0), roughness=np.full(scene_bake.n_texels, 0.4),
                                  tint=tint)
    source = GlossyTransport(exact)
    assert source.n_texels == (scene_bake.n_texels + 1) // 2
    ref = exact.shade(light)
    full = source.scatter(bases.PCAShader(source, 256).shade(light))
    assert relative_rmse(full, ref) < 1e-4
    assert np.all(full[1::2] == 0)
    errors = [relative_rmse(source.scatter(bases.make_shader(m, source, 48).shade(light)), ref)
              for m in ("SH", "HAAR", "PCA")]
    assert all(0 < e < 1.5 for e in errors)


def test_randomized_pca_matches_the_exact_basis():
    receivers, occluders = scenes.default_scene()
    s = receivers[0].rasterize(16)
    b = BakeJob(s, scenes.all_triangles(receivers + occluders), np.full((len(s.texel_index), 3), 0.8, np.float32),
                16).run()
    pca = bases.PCAShader(b, 32)
    exact = pca._exact(b)[:, :32]
    approx = pca._randomized(b, 32)
    # the same subspace: projecting one basis on the other keeps (almost) all of it
    assert np.linalg.norm(exact.T @ approx) ** 2 > 0.99 * 32


def _truncated(f: np.ndarray, n: int, k: int) -> np.ndarray:
    """Rows of f (m, n^2) kept to their k largest Haar coefficients (ties, which binary visibility
    has many of, broken as the shader breaks them), back on the map."""
    c = bases._largest(bases.haar2d(f.reshape(-1, n, n)).reshape(len(f), -1), k)
    assert ((c != 0).sum(axis=1) <= k).all()
    return bases.ihaar2d(c.reshape(-1, n, n)).reshape(len(f), -1)


def test_haar_triple_product_is_the_integral_of_the_truncated_product(scene_bake, light):
    """HAAR_TPI (Ng et al. 2004) keeps V and the BRDF slice apart, k coefficients each: its relight
    is sum_p L_p V_k rho_k over the map, exact with every coefficient kept, for diffuse texels
    (rho = max(0, n.w) / pi) and for glossy ones (GGX toward the camera)."""
    from nbf_addon.glossy import GlossyReferenceShader, GlossyTransport, ggx_slice_cos

    n = scene_bake.direction_res
    ref = ReferenceShader(scene_bake).shade(light)
    full = bases.make_shader("HAAR_TPI", scene_bake, 4 * n * n)
    assert full.floats_used == 4 * n * n and relative_rmse(full.shade(light), ref) < 1e-5
    tpi = bases.HaarTPIShader(scene_bake, 192, chunk=37)  # several chunks, the last one short
    assert tpi.floats_used == 192 and tpi.k == 48  # 48 coefficients of V and 48 of rho, value + index
    v = np.unpackbits(scene_bake.visibility_bits, axis=1, count=n * n).astype(np.float64)
    rho = np.maximum(scene_bake.normal.astype(np.float64) @ sphere.texel_directions(n).T, 0) / np.pi
    want = scene_bake.albedo * ((_truncated(v, n, 48) * _truncated(rho, n, 48)) @ light
                                * sphere.texel_solid_angle(n)).astype(np.float32)
    np.testing.assert_allclose(tpi.shade(light), want, rtol=1e-4, atol=1e-5 * np.abs(want).max())
    assert relative_rmse(tpi.shade(light), ref) > 0.01  # truncated apart: not the product's own Haar
    product = bases.haar2d((_truncated(v, n, 48) * _truncated(rho, n, 48)).reshape(-1, n, n)).reshape(len(v), -1)
    mag = np.abs(product)
    assert np.array_equal(tpi.terms, (mag > 1e-9 * mag.max(axis=1, keepdims=True)).sum(axis=1))
    assert np.array_equal(bases.HaarTPIShader(scene_bake, 192).shade(light), tpi.shade(light))  # chunks alike
    # glossy texels: the BRDF slice toward the camera
    # a tint on every third texel, each with its own roughness: the glossy texels are a subset
    tint = np.zeros((scene_bake.n_texels, 3), np.float32)
    tint[::3] = 0.9
    roughness = np.random.default_rng(5).uniform(0.3, 0.8, scene_bake.n_texels)
    exact = GlossyReferenceShader(scene_bake, (0.5, -6.0, 4.0), roughness=roughness, tint=tint)
    source = GlossyTransport(exact)
    gref = exact.shade(light)
    assert source.n_texels == len(range(0, scene_bake.n_texels, 3)) and np.abs(gref).max() > 0
    whole = bases.HaarTPIShader(source, 4 * n * n)
    assert relative_rmse(source.scatter(whole.shade(light)), gref) < 1e-5
    glossy = bases.HaarTPIShader(source, 96, chunk=11)
    g = ggx_slice_cos(exact.dirs, scene_bake.normal[exact.active], exact.views, exact.roughness[exact.active])
    v = np.unpackbits(scene_bake.visibility_bits[exact.active], axis=1, count=n * n).astype(np.float64)
    want = source.albedo * ((_truncated(v, n, 24) * _truncated(g.astype(np.float64), n, 24)) @ light
                            * sphere.texel_solid_angle(n)).astype(np.float32)
    np.testing.assert_allclose(glossy.shade(light), want, rtol=1e-4, atol=1e-5 * np.abs(want).max())
    assert 0 < glossy.terms.max() < n * n  # sparse


def test_haar_truncation_keeps_the_largest_magnitudes():
    h = np.random.default_rng(2).normal(size=(5, 64))  # no ties
    kept = bases._largest(h, 7)
    for row, out in zip(h, kept):
        top = np.argsort(-np.abs(row))[:7]
        assert set(np.nonzero(out)[0]) == set(top) and np.array_equal(out[top], row[top])
    assert np.array_equal(bases._largest(h, 64), h)
