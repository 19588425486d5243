"""NEURAL: the scene model (PCA latent + learned residual), its files and its shading."""
import os

import numpy as np
import pytest

pytest.importorskip("torch")

from nbf_addon import bases, datasets, envmap, linalg, neural, scenes, shade, sphere  # noqa: E402
from nbf_addon.bake import BakeJob  # noqa: E402
from nbf_addon.errors import Cancelled, InputError  # noqa: E402


@pytest.fixture(scope="module")
def bake():
    rec, occ = scenes.default_scene()
    s = rec[0].rasterize(32)
    return BakeJob(s, scenes.all_triangles(rec + occ), np.full((len(s.texel_index), 3), 0.8, np.float32), 32,
                   content_hash="test-bake").run()


@pytest.fixture(scope="module")
def model(bake):
    return neural.fit(bake, config=neural.FitConfig(epochs=30, batch=64, hidden=128, features=32), source_hash="k")


def _light(name, n, seed):
    return envmap.equirect_to_octahedral(datasets._small_equirect(name), n,
                                         datasets.random_rotation(np.random.default_rng(seed)))


def test_fit_learns_a_residual_pca_cannot_hold(model):
    # the linear path alone is PCA (the residual at epoch 0); 30 epochs remove at least 8% of it (12% measured)
    assert model.info["relative_residual"] < 0.92 * model.info["pca_relative_residual"]


def test_neural_shading_beats_pca_at_the_same_budget_on_training_lights(bake, model):
    # the network alone (no sun core), at PCA's storage
    ref, pca, nn = shade.ReferenceShader(bake), bases.PCAShader(bake, 192), neural.NeuralShader(bake, model, sun_core=0)
    assert nn.floats_used == pca.floats_used == 192
    for i, name in enumerate(envmap.TRAINING_HDRIS):
        light = _light(name, 32, i)
        r = ref.shade(light)
        assert shade.relative_rmse(nn.shade(light), r) < shade.relative_rmse(pca.shade(light), r)


def test_fit_is_deterministic_and_resumes_after_cancel(bake, tmp_path):
    cfg = neural.FitConfig(epochs=6, batch=256, hidden=32, features=8, checkpoint_every=10)
    a = neural.fit(bake, config=cfg)
    ck = str(tmp_path / "ck.safetensors")
    calls = {"n": 0}
    batches = -(-min(bake.n_texels, cfg.max_rows) // cfg.batch)
    assert batches >= 3

    def cancel_in_the_fourth_epoch():  # mid-epoch, after two of its batches
        calls["n"] += 1
        return calls["n"] > 3 * batches + 2

    with pytest.raises(Cancelled, match="resumes from"):
        neural.fit(bake, config=cfg, checkpoint=ck, cancelled=cancel_in_the_fourth_epoch)
    seen = []
    b = neural.fit(bake, config=cfg, checkpoint=ck, progress=lambda d: seen.append(d["epoch"]))
    assert seen == [4, 5, 6]  # resumed at the last whole epoch: the two batches are not applied twice
    assert a.hash == b.hash  # the same weights as the uninterrupted run


def test_nan_rows_stop_training_with_a_clear_message(bake):
    class Poisoned:
        direction_res, n_texels = bake.direction_res, bake.n_texels

        def transport(self, a=0, b=None, dtype=np.float32):
            t = bake.transport(a, b).copy()
            t[:, 3] = np.nan
            return t

    with pytest.raises(neural.TrainingDiverged, match="diverged"):
        neural.fit(Poisoned(), config=neural.FitConfig(epochs=2, hidden=16, features=4))


def test_model_file_round_trip_and_corruption(model, tmp_path):
    path = str(tmp_path / "m.safetensors")
    model.save(path)
    back = neural.SceneModel.load(path)
    assert back.hash == model.hash and neural.stored_source_key(path) == "k"
    data = bytearray(open(path, "rb").read())
    data[-100] ^= 0xFF  # flip a weight byte: the stored hash no longer matches
    open(path, "wb").write(bytes(data))
    with pytest.raises(InputError, match="corrupted"):
        neural.SceneModel.load(path)
    open(path, "wb").write(bytes(data[:50]))  # truncated
    with pytest.raises(InputError, match="cannot read neural model"):
        neural.SceneModel.load(path)


def test_latent_texture_round_trip_gives_identical_shading(bake, model, tmp_path):
    path = str(tmp_path / "z.exr")
    direct = neural.NeuralShader(bake, model)
    neural.write_latents(path, bake, direct.latents, model)
    read = neural.NeuralShader(bake, model, neural.read_latents(path, bake, model))
    light = _light("city", 32, 3)
    assert np.array_equal(read.shade(light), direct.shade(light))
    assert neural.stored_latent_key(path) == (model.hash, "k")


def test_latents_from_another_model_version_or_a_broken_file_are_refused(bake, model, tmp_path):
    import OpenEXR

    path = str(tmp_path / "z.exr")
    neural.write_latents(path, bake, neural.encode_source(bake, model), model)
    other = neural.fit(bake, config=neural.FitConfig(epochs=1, hidden=16, features=4, seed=1))
    with pytest.raises(InputError, match="another model"):
        neural.read_latents(path, bake, other)
    with OpenEXR.File(path) as f:
        header, channels = dict(f.header()), {k: v.pixels for k, v in f.channels().items()}
    header["nbf_format_version"] = 99
    with OpenEXR.File(header, channels) as f:
        f.write(path)
    with pytest.raises(InputError, match="latent format 99"):
        neural.read_latents(path, bake, model)
    data = open(path, "rb").read()
    open(path, "wb").write(data[: len(data) // 3])
    with pytest.raises(InputError, match="cannot read"):
        neural.read_latents(path, bake, model)


def test_failed_latent_write_keeps_the_earlier_file(bake, model, tmp_path, monkeypatch):
    path = str(tmp_path / "z.exr")
    z = neural.encode_source(bake, model)
    neural.write_latents(path, bake, z, model)
    before = open(path, "rb").read()
    import OpenEXR

    def fail(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(OpenEXR.File, "write", fail)
    with pytest.raises(InputError, match="earlier file is intact"):
        neural.write_latents(path, bake, z * 2, model)
    assert open(path, "rb").read() == before
    assert [f for f in os.listdir(tmp_path) if f.startswith(".tmp-")] == []


def test_model_of_another_direction_res_is_refused(bake, model):
    rec, occ = scenes.default_scene()
    s = rec[0].rasterize(8)
    other = BakeJob(s, scenes.all_triangles(rec + occ), np.full((len(s.texel_index), 3), 0.8, np.float32), 8).run()
    with pytest.raises(InputError, match="direction_res 32"):
        neural.NeuralShader(other, model)


def test_a_pickle_disguised_as_a_model_is_refused_without_running_it(tmp_path):
    import pickle

    marker = tmp_path / "executed"

    class Payload:  # what a hostile cache made elsewhere could hold
        def __reduce__(self):
            return (open, (str(marker), "w"))

    path = tmp_path / "Plane.diffuse.nbfmodel.safetensors"
    path.write_bytes(pickle.dumps(Payload()))
    with pytest.raises(InputError, match="cannot read neural model"):
        neural.SceneModel.load(str(path))
    assert neural.stored_source_key(str(path)) is None
    assert not marker.exists()  # safetensors parses a header, it never unpickles


def test_an_exploding_loss_stops_and_keeps_the_last_checkpoint(bake, tmp_path):
    ck = str(tmp_path / "ck.safetensors")
    cfg = neural.FitConfig(epochs=5, hidden=32, features=8, checkpoint_every=1, explode_factor=1e-9)
    # with this factor any loss after the first epoch counts as exploding: the mechanism, not the data
    with pytest.raises(neural.TrainingDiverged, match="diverged at epoch 1"):
        neural.fit(bake, config=cfg, checkpoint=ck)
    from safetensors import safe_open

    with safe_open(ck, framework="numpy") as f:
        assert f.metadata()["epoch"] == "1"  # the last good checkpoint, from the epoch before


def test_the_diffuse_fit_sees_only_the_texels_with_an_albedo(bake):
    import dataclasses

    mixed = dataclasses.replace(bake, albedo=bake.albedo.copy())
    glossy_only = np.arange(bake.n_texels) % 3 == 0
    mixed.albedo[glossy_only] = 0.0
    rows = neural.fit_source(mixed, "diffuse")
    assert rows.n_texels == np.count_nonzero(~glossy_only)
    assert np.array_equal(rows.transport(5, 40), bake.transport()[~glossy_only][5:40])
    assert neural.fit_source(bake, "diffuse") is bake  # an all-diffuse bake is fitted whole
    # which texels are diffuse is part of the model's key; their colour is not
    assert neural.transport_key(mixed, "diffuse") != neural.transport_key(bake, "diffuse")
    recoloured = dataclasses.replace(bake, albedo=bake.albedo * 0.5)
    assert neural.transport_key(recoloured, "diffuse") == neural.transport_key(bake, "diffuse")


def test_a_poor_fit_is_reported_and_a_good_one_is_not(model, tmp_path):
    path = str(tmp_path / "m.safetensors")
    model.save(path)
    info = neural.stored_info(path)  # read from the file's metadata, without the weights
    assert info["relative_residual"] == model.info["relative_residual"] < neural.RESIDUAL_WARNING
    assert neural.fit_warning(info, "Plane", "diffuse") is None
    warning = neural.fit_warning(dict(info, relative_residual=0.33), "Ball", "glossy")
    assert warning.startswith("'Ball' glossy") and "33%" in warning and "Haar" in warning
    assert neural.stored_info(str(tmp_path / "missing.safetensors")) == {}


def _glossy_sphere_bake(roughness: float):
    """The sphere at 16^2 texels and directions as a GGX Glossy BSDF (tint 0.9)."""
    rec, occ = scenes.sphere_scene()
    s = rec[0].rasterize(16)
    m = len(s.texel_index)
    return BakeJob(s, scenes.all_triangles(rec + occ), np.zeros((m, 3), np.float32), 16,
                   glossy_tint=np.full((m, 3), 0.9, np.float32), roughness=np.full(m, roughness, np.float32)).run()


def test_a_fit_with_no_texels_is_refused_and_one_of_dark_texels_reports_no_residual():
    """Every texel fully occluded: the functions are 0, and so is what is left of them (a relative
    residual of 0, not 1e32 from dividing by a floor). No texels at all: one line, no traceback."""
    rec, occ = scenes.default_scene()
    s = rec[0].rasterize(8)
    m = len(s.texel_index)
    shut = BakeJob(s, scenes.all_triangles(rec + occ), np.full((m, 3), 0.8, np.float32), 8).run()
    shut.visibility_bits[:] = 0
    model = neural.fit(shut, config=neural.FitConfig(epochs=1, hidden=16, features=4, base=False))
    assert model.info["pca_relative_residual"] == 0.0 and model.info["relative_residual"] == 0.0

    class Empty:
        n_texels, direction_res = 0, 8

    with pytest.raises(InputError, match="no diffuse texels to train on"):
        neural.fit(Empty())


def test_glossy_texels_seen_from_behind_are_skipped_and_shade_black():
    from nbf_addon.glossy import GlossyReferenceShader, GlossyTransport, ggx_slice_cos

    bake = _glossy_sphere_bake(0.4)
    camera = (0.5, -6.0, 4.0)
    exact = GlossyReferenceShader(bake, camera, chunk=8)  # chunks that mix facing and hidden texels
    assert 0.2 < exact.facing.mean() < 0.8  # a closed object: about half faces the camera
    want = ggx_slice_cos(exact.dirs, bake.normal[exact.active], exact.views, exact.roughness[exact.active])
    want *= np.unpackbits(bake.visibility_bits[exact.active], axis=1, count=256)
    rows = exact.rows()
    np.testing.assert_allclose(rows, want, rtol=1e-6, atol=1e-6 * want.max())
    assert np.all(rows[~exact.facing] == 0) and np.all(rows[exact.facing].max(axis=1) > 0)
    source = GlossyTransport(exact, cache=False)
    model = neural.fit(GlossyTransport(exact), "glossy", neural.FitConfig(epochs=2, hidden=16, features=4))
    nn = neural.NeuralShader(source, model)
    assert np.all(nn.coeffs[~exact.facing] == 0) and np.any(nn.coeffs[exact.facing] != 0)
    out = nn.shade(_light("city", 16, 3))
    assert np.all(out[~exact.facing] == 0) and np.all(np.isfinite(out))


def test_a_light_rotated_by_r_shades_as_its_map_and_each_shader_keeps_its_projection(bake, model, monkeypatch):
    from nbf_addon import lightcode

    code = lightcode.LightCode(datasets._small_equirect("city"), bake.direction_res)
    # more bases than a small cache would hold; no sun core, which R's light takes from its splat (below)
    shaders = [neural.NeuralShader(bake, model, sun_core=0) for _ in range(6)]
    calls = []
    real = lightcode.LightCode.projected_mixing
    monkeypatch.setattr(lightcode.LightCode, "projected_mixing", lambda self, b: calls.append(1) or real(self, b))
    for seed in (1, 2):  # two drag steps: the first forms each shader's projection, the second reuses it
        light = code.rotated(datasets.random_rotation(np.random.default_rng(seed)))
        for shader in shaders:
            via_r = shader.shade(light)
            np.testing.assert_allclose(via_r, shader.shade(np.asarray(light)), rtol=1e-4, atol=1e-5 * np.abs(via_r).max())
    assert len(calls) == len(shaders)


def _check_whole_sun_core(source, model, light, ref, n):
    """A sun core of every direction gives the exact integral, in fp32 and fp16, where the network
    alone does not; it costs every direction's visibility bit. Returns (plain, whole)."""
    plain = neural.NeuralShader(source, model, sun_core=0)
    whole = neural.NeuralShader(source, model, sun_core=n * n)  # every direction: the exact integral
    np.testing.assert_allclose(whole.shade(light), ref, rtol=1e-4, atol=1e-5 * np.abs(ref).max())
    assert shade.relative_rmse(plain.shade(light), ref) > 1e-3  # which the network alone is not
    assert whole.floats_used == plain.floats_used + n * n // 32  # every direction's visibility bit
    np.testing.assert_allclose(whole.shade(light, np.float16), ref, rtol=2e-3, atol=1e-4 * np.abs(ref).max())
    return plain, whole


def test_the_sun_core_integrates_its_directions_exactly(bake, model):
    n = bake.direction_res
    light = _light("studio", n, 3)
    ref = shade.ReferenceShader(bake).shade(light)
    plain, _ = _check_whole_sun_core(bake, model, light, ref, n)
    plain.sun_core = n * n  # a shade-time setting: the same terms
    np.testing.assert_allclose(plain.shade(light), ref, rtol=1e-4, atol=1e-5 * np.abs(ref).max())


def test_a_sharp_sun_is_shaded_by_the_sun_core(bake, model):
    n = bake.direction_res
    dirs = sphere.texel_directions(n)
    light = np.full((n * n, 3), 0.05, np.float32)
    sun = int(np.argmax(dirs @ np.array([0.6, 0.3, 0.4]) / np.linalg.norm([0.6, 0.3, 0.4])))
    light[sun] = 3.5e4  # a bundled map's sun, low over the plane: the sphere's long shadow
    ref = shade.ReferenceShader(bake).shade(light)
    assert sun in neural.brightest(light, neural.SUN_CORE)[0] and neural.brightest(light, 1)[0].tolist() == [sun]
    errors = {k: shade.relative_rmse(neural.NeuralShader(bake, model, sun_core=k).shade(light), ref) for k in (0, 1)}
    assert errors[0] > 0.01 and errors[1] < 0.05 * errors[0]
    for k in (0, 1):  # half precision: the sun leaves the network's range
        assert shade.relative_rmse(neural.NeuralShader(bake, model, sun_core=k).shade(light, np.float16), ref) < 2 * errors[0] + 1e-3


def _near_and_far(exact, rng):
    """(near, far) stand-ins for decoded values of V * exact: within half of `exact` of the truth
    wherever exact > 0 (the snap's margin), and past it."""
    err = rng.uniform(-0.49, 0.49, exact.shape).astype(np.float32) * exact
    return err, np.where(rng.random(exact.shape) < 0.5, 0.6, -0.6).astype(np.float32) * exact


def test_a_decoded_sun_core_snaps_to_the_bits_within_half_a_value(bake, model):
    n = bake.direction_res
    light = _light("studio", n, 3)
    dirs, values = neural.brightest(light, 16)
    core = neural.sun_core_for(bake)
    want = core.radiance(dirs, values)
    # T = V max(0, n.w) / pi at those directions, and what the snap reads off decoded values of it
    cos = np.maximum(sphere.texel_directions(n)[dirs] @ bake.normal.T, 0) / np.pi  # (j, m)
    bits = np.unpackbits(bake.visibility_bits, axis=1, count=n * n)[:, dirs].T.astype(np.float32)
    assert 0 < bits.mean() < 1  # shadowed and lit texels both
    near, far = _near_and_far(cos, np.random.default_rng(1))
    np.testing.assert_allclose(core.radiance(dirs, values, decoded=bits * cos + near), want, rtol=1e-5,
                               atol=1e-6 * np.abs(want).max())
    # past half a value every visible direction reads as hidden or every hidden one as visible
    wrong = core.radiance(dirs, values, decoded=bits * cos + np.abs(far) * np.where(bits > 0, -1, 1))
    assert np.abs(wrong).max() > 0.1 * np.abs(want).max() and not np.allclose(wrong, want)
    # the shader's decoded values are its D(z) at those directions, as its relight integrates them
    nn = neural.NeuralShader(bake, model, sun_visibility="DECODED")
    omega = np.float32(sphere.texel_solid_angle(n))
    np.testing.assert_allclose(nn.decoded_at(dirs), (nn.coeffs @ nn.basis[dirs].T).T / omega, rtol=1e-4,
                               atol=1e-5 * np.abs(cos).max())
    assert nn.floats_used == 192 and neural.NeuralShader(bake, model).floats_used == 192 + n * n // 32
    with pytest.raises(InputError, match="sun visibility"):
        neural.NeuralShader(bake, model, sun_visibility="EXACT")
    nn.sun_visibility = "EXACT"  # a shade-time setting: checked at the relight too
    with pytest.raises(InputError, match="sun visibility"):
        nn.shade(light)


def _no_bits(*_):
    raise AssertionError("the sun core read the visibility bits")


def test_a_decoded_sun_core_shades_a_sharp_sun_without_the_bits(bake, model, monkeypatch):
    n = bake.direction_res
    dirs = sphere.texel_directions(n)
    light = np.full((n * n, 3), 0.05, np.float32)
    light[int(np.argmax(dirs @ np.array([0.6, 0.3, 0.4]) / np.linalg.norm([0.6, 0.3, 0.4])))] = 3.5e4
    ref = shade.ReferenceShader(bake).shade(light)
    monkeypatch.setattr(neural.SunCore, "_planes", _no_bits)
    errors = {v: shade.relative_rmse(neural.NeuralShader(bake, model, sun_core=k, sun_visibility=v).shade(light), ref)
              for k, v in ((0, "BITS"), (1, "DECODED"))}
    # 6.2% and 5.5e-7 measured: every texel's decoded value at the sun within half of the exact one
    assert errors["BITS"] > 0.01 and errors["DECODED"] < 0.05 * errors["BITS"]
    half = neural.NeuralShader(bake, model, sun_core=1, sun_visibility="DECODED").shade(light, np.float16)
    assert shade.relative_rmse(half, ref) < 2 * errors["DECODED"] + 1e-3


def _snapped_at_the_sun(nn, light):
    """The shader's sun core with its visibility snapped off decoded values at the sun's directions
    alone (SunCore / SunLobes.radiance with `decoded`), and through its decoded_planes."""
    dirs, values = nn._sun_terms(light)
    return nn._sun.radiance(dirs, values, decoded=nn.decoded_at(dirs)), nn.sun_radiance(dirs, values)


def test_decoded_planes_hold_the_snap_at_every_direction_and_are_shared_by_copies(bake, model, monkeypatch):
    import copy

    monkeypatch.setattr(neural.SunCore, "_planes", _no_bits)
    nn = neural.NeuralShader(bake, model, sun_visibility="DECODED")
    n = bake.direction_res
    assert not nn._derived  # built at the first relight that needs them
    for k, light in enumerate((_light("studio", n, 3), _light("forest", n, 5))):
        direct, planes = _snapped_at_the_sun(nn, light)
        assert np.abs(direct).max() > 0
        np.testing.assert_array_equal(planes, direct)
    # every direction's bits: the snap of the decoded value against T's cosine term
    want = neural.snapped(nn.decoded_at(np.arange(n * n)) * np.float32(np.pi),
                          sphere.texel_directions(n) @ bake.normal.T.astype(np.float32))
    got = np.unpackbits(nn.decoded_planes(), axis=1, count=bake.n_texels).astype(bool)
    assert np.array_equal(got, want) and 0 < got.mean() < 1
    # a copy with other terms works its own out
    replaced = copy.copy(nn)
    replaced.dense = copy.copy(nn.dense)
    assert replaced.decoded_planes() is not nn.decoded_planes()
    other = copy.copy(nn)  # as a shade copies the cached terms: the planes are not built again
    monkeypatch.setattr(nn._sun, "snapped_planes", _no_bits)
    assert other.decoded_planes() is nn.decoded_planes()
    monkeypatch.setattr(other, "decoded_at", _no_bits)  # once built, a relight reads them alone
    other.shade(_light("city", n, 1))
    monkeypatch.undo()
    # lazy_planes False (a viewport's UI thread): until someone builds them, the decoded values
    # at the sun alone, the same radiance
    fresh = neural.NeuralShader(bake, model, sun_visibility="DECODED")
    fresh.lazy_planes = False
    light = _light("studio", n, 3)
    assert fresh.planes_wanted() and not neural.NeuralShader(bake, model).planes_wanted()
    np.testing.assert_array_equal(fresh.shade(light), nn.shade(light))
    assert fresh.planes_wanted()  # still not built
    fresh.decoded_planes()
    assert not fresh.planes_wanted()
    np.testing.assert_array_equal(fresh.shade(light), nn.shade(light))


def test_glossy_decoded_planes_give_the_direct_snap(sharp_glossy, monkeypatch):
    from nbf_addon.glossy import GlossyTransport, SunLobes

    source = GlossyTransport(sharp_glossy)
    model = neural.fit(source, "glossy", neural.FitConfig(epochs=2, hidden=16, features=4, glossy_core=8))
    nn = neural.NeuralShader(source, model, sun_visibility="DECODED")
    assert nn._sun.seen is not None  # texels seen from behind: the facing ones' bits at their places
    monkeypatch.setattr(SunLobes, "_planes", _no_bits)
    for light in (_light("studio", sharp_glossy.n, 4), _light("city", sharp_glossy.n, 2)):
        direct, planes = _snapped_at_the_sun(nn, light)
        assert np.abs(direct).max() > 0
        np.testing.assert_allclose(planes, direct, rtol=1e-6, atol=1e-7 * np.abs(direct).max())
    bits = np.unpackbits(nn.decoded_planes(), axis=1, count=source.n_texels).astype(bool)
    assert bits.any() and not bits[:, ~sharp_glossy.facing].any()
    # at every direction: the snap of the decoded value against GGX's rho cos there, 0 below the horizon
    lobes, every = nn._sun, np.arange(sharp_glossy.n ** 2)
    d64 = lobes._dirs64[every]
    cos_i, rho = lobes._rho(0, len(lobes.seen), d64, d64.astype(np.float32))
    want = neural.snapped(nn.decoded_at(every)[:, lobes.seen], np.where(cos_i > 0, rho, np.float32(0)))
    assert np.array_equal(bits[:, lobes.seen], want) and 0 < want.mean() < 1


def test_brightest_takes_the_lit_texels_and_r_lights_their_splat():
    from nbf_addon import lightcode

    light = np.zeros((64, 3), np.float32)
    light[[3, 9, 40]] = [[1, 1, 1], [5, 5, 5], [2, 0, 0]]
    dirs, values = neural.brightest(light, 2)
    assert dirs.tolist() == [3, 9]  # luminances 5 and 1 beat the red texel's 0.43
    assert np.array_equal(values, light[dirs])
    assert neural.brightest(light, 10)[0].tolist() == [3, 9, 40]  # no unlit texels
    code = lightcode.LightCode(datasets._small_equirect("studio"), 16)
    rotated = code.rotated(np.eye(3))
    lit = set(np.nonzero(rotated.sun @ envmap.LUMINANCE)[0].tolist())
    d, v = neural.brightest(rotated, 4)
    assert 0 < len(d) and set(d.tolist()) <= lit and np.array_equal(v, rotated.sun[d])


def test_a_mixed_objects_sun_core_reads_its_diffuse_texels():
    import dataclasses

    rec, occ = scenes.default_scene()
    s = rec[0].rasterize(16)
    bake = BakeJob(s, scenes.all_triangles(rec + occ), np.full((len(s.texel_index), 3), 0.8, np.float32), 16).run()
    mixed = dataclasses.replace(bake, albedo=bake.albedo.copy())
    mixed.albedo[::3] = 0.0
    rows = neural.fit_source(mixed, "diffuse")
    model = neural.fit(rows, config=neural.FitConfig(epochs=1, hidden=16, features=4))
    light = _light("city", 16, 5)
    want = rows.albedo * (rows.transport() @ (light * np.float32(sphere.texel_solid_angle(16))))
    got = neural.NeuralShader(rows, model, sun_core=256).shade(light)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5 * np.abs(want).max())


def test_masked_latents_solve_the_least_squares_off_the_core(monkeypatch):
    rng = np.random.default_rng(3)
    basis = np.linalg.qr(rng.standard_normal((64, 16)))[0].astype(np.float32)
    rows = rng.standard_normal((10, 64)).astype(np.float32)
    core = np.stack([rng.choice(64, 5, replace=False) for _ in range(10)]).astype(np.int32)
    z = neural.masked_latents(rows, basis, core, ridge=0.0)
    for t, c, got in zip(rows, core, z):
        keep = np.setdiff1d(np.arange(64), c)
        want = np.linalg.lstsq(basis[keep].astype(np.float64), t[keep].astype(np.float64), rcond=None)[0]
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    # above PROJECTOR_MAX directions A A^T is gathered instead of read from U U^T: the same latents
    monkeypatch.setattr(neural, "PROJECTOR_MAX", 0)
    np.testing.assert_allclose(neural.masked_latents(rows, basis, core, ridge=0.0), z, rtol=1e-5, atol=1e-6)
    # without a core it is the projection
    np.testing.assert_allclose(neural.masked_latents(rows, basis, core[:, :0]), rows @ basis / (1 + 1e-4), rtol=1e-5)
    # a row of zeros (a texel seen from behind) has the latent 0, and the others are as they were
    rows[3] = 0.0
    with_zero = neural.masked_latents(rows, basis, core, ridge=0.0)
    assert not with_zero[3].any()
    np.testing.assert_allclose(np.delete(with_zero, 3, axis=0), np.delete(z, 3, axis=0), rtol=1e-5, atol=1e-6)


def test_masked_latents_invert_a_shared_core_once_and_give_the_same_latents():
    rng = np.random.default_rng(4)
    basis = np.linalg.qr(rng.standard_normal((64, 16)))[0].astype(np.float32)
    rows = rng.standard_normal((12, 64)).astype(np.float32)
    sets = np.stack([rng.choice(64, 5, replace=False) for _ in range(3)])
    # four rows a set, each row listing its set in its own order: 3 sets for 12 rows, so each
    # set's matrix is inverted once
    core = np.stack([rng.permutation(sets[i // 4]) for i in range(12)])
    found, which = neural._distinct_rows(np.sort(core, axis=1))
    assert len(found) == 3 and np.array_equal(found[which], np.sort(core, axis=1))
    z = neural.masked_latents(rows, basis, core, ridge=0.0)
    for t, c, got in zip(rows, core, z):
        keep = np.setdiff1d(np.arange(64), c)
        want = np.linalg.lstsq(basis[keep].astype(np.float64), t[keep].astype(np.float64), rcond=None)[0]
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    # 48 rows over the same 3 sets, 16 a set: each set's rows are fitted together, in products
    many = np.repeat(core, 4, axis=0)[rng.permutation(48)]
    more = rng.standard_normal((48, 64)).astype(np.float32)
    for t, c, got in zip(more, many, neural.masked_latents(more, basis, many, ridge=0.0)):
        keep = np.setdiff1d(np.arange(64), c)
        want = np.linalg.lstsq(basis[keep].astype(np.float64), t[keep].astype(np.float64), rcond=None)[0]
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


@pytest.fixture(scope="module")
def sharp_glossy():
    from nbf_addon.glossy import GlossyReferenceShader

    return GlossyReferenceShader(_glossy_sphere_bake(0.3), (0.5, -6.0, 4.0), chunk=8)


def test_a_glossy_lobe_core_is_exact_on_its_directions(sharp_glossy, tmp_path, monkeypatch):
    from nbf_addon.glossy import GlossyReferenceShader, GlossyTransport, ggx_slice_cos

    exact = sharp_glossy
    rows = exact.rows()
    core, values = exact.core(0, None, 8)
    # V rho cos at the core, as the rows hold it; the largest of the row among them
    np.testing.assert_allclose(values, np.take_along_axis(rows, core, axis=1), atol=1e-3 * rows.max())
    facing = exact.facing
    assert np.all(values[~facing] == 0)
    # worked out with the rows, from the same GGX values: the same directions, and exactly the rows'
    with_rows = GlossyReferenceShader(exact.bake, exact.camera_position, chunk=8)
    streamed = with_rows.rows(0, None, core=8)
    core2, values2 = with_rows.core(0, None, 8)
    np.testing.assert_array_equal(core2, core)
    np.testing.assert_array_equal(values2, np.take_along_axis(streamed, core2, axis=1))
    np.testing.assert_allclose(values2, values, atol=1e-5 * values.max())
    # the core is the top of the unshadowed lobe: only its visibility is data
    lobe = ggx_slice_cos(exact.dirs, exact.bake.normal[exact.active], exact.views, exact.roughness[exact.active])[facing]
    top = -np.sort(-lobe, axis=1)[:, :8]
    assert np.sum(np.take_along_axis(lobe, core[facing], axis=1) ** 2) >= 0.999 * np.sum(top ** 2)
    model = neural.fit(GlossyTransport(exact), "glossy", neural.FitConfig(epochs=2, hidden=16, features=4, glossy_core=8))
    assert model.core == 8 and model.info["core"] == 8
    with pytest.raises(InputError, match="core"):
        model.latents(rows)
    model.save(str(tmp_path / "g.safetensors"))
    loaded = neural.SceneModel.load(str(tmp_path / "g.safetensors"))
    assert loaded.core == 8 and loaded.hash == model.hash
    # the lobe core alone: no sun core, which would integrate a light of one texel exactly by itself
    nn = neural.NeuralShader(GlossyTransport(exact, cache=False), loaded, sun_core=0)
    assert nn.floats_used == 193  # the latent and 8 visibility bits
    omega = 4 * np.pi / 256
    for x in np.nonzero(facing)[0][::7]:
        d = nn.core[x, 0]  # a light at one core direction: the texel shades exactly
        light = np.zeros((256, 3), np.float32)
        light[d] = 1.0
        np.testing.assert_allclose(nn.shade(light)[x], 0.9 * omega * values[x, 0], rtol=1e-4, atol=1e-7)
    # the texels that share a core's directions are fitted and weighted together, in products, or
    # one at a time: the same latents and core weights either way
    shaders = []
    for rows_a_set in (1, 10 ** 9):
        monkeypatch.setattr(neural, "SHARED_SET_ROWS", rows_a_set)
        shaders.append(neural.NeuralShader(GlossyTransport(exact, cache=False), loaded))
    np.testing.assert_allclose(shaders[0].latents, shaders[1].latents, rtol=1e-4, atol=1e-5 * np.abs(shaders[1].latents).max())
    np.testing.assert_allclose(shaders[0].core_weights, shaders[1].core_weights, rtol=1e-4,
                               atol=1e-5 * np.abs(shaders[1].core_weights).max())
    # and a relight sums the cores a set at a time or a texel at a time to the same radiance
    assert shaders[0]._core_groups is not None and shaders[1]._core_groups is None
    light = np.random.default_rng(3).random((256, 3)).astype(np.float32)
    sums = [sh.core_radiance(light) for sh in shaders]
    assert np.abs(sums[1]).max() > 0 and not sums[1][~facing].any()
    np.testing.assert_allclose(sums[0], sums[1], rtol=1e-4, atol=1e-5 * np.abs(sums[1]).max())
    # with the cached terms in 16-bit fixed point (large scenes: linalg.QUANTISE_BYTES) the core
    # weights are worked out against the terms as the relight reads them: still exact there, and
    # the texture as the float32 terms shade it
    monkeypatch.setattr(linalg, "QUANTISE_BYTES", 0)
    fixed = neural.NeuralShader(GlossyTransport(exact, cache=False), loaded, sun_core=0)
    assert fixed.dense.quantised and not nn.dense.quantised
    for x in np.nonzero(facing)[0][::7]:
        light = np.zeros((256, 3), np.float32)
        light[fixed.core[x, 0]] = 1.0
        np.testing.assert_allclose(fixed.shade(light)[x], 0.9 * omega * values[x, 0], rtol=1e-4, atol=1e-7)
    light = np.random.default_rng(4).random((256, 3)).astype(np.float32)
    want = nn.shade(light)
    assert np.sqrt(np.mean((fixed.shade(light) - want) ** 2) / np.mean(want ** 2)) < 1e-4
    # without the core the decoder alone is off there (the test can fail)
    off = neural.SceneModel(**{**loaded.__dict__, "core": 0})
    plain = neural.NeuralShader(GlossyTransport(exact, cache=False), off, neural.encode_source(GlossyTransport(exact), loaded),
                                sun_core=0)
    x = np.nonzero(facing)[0][0]
    light = np.zeros((256, 3), np.float32)
    light[nn.core[x, 0]] = 1.0
    assert abs(plain.shade(light)[x, 0] - 0.9 * omega * values[x, 0]) > 1e-3 * 0.9 * omega * values[x, 0]


def test_a_glossy_sun_core_integrates_its_directions_exactly(sharp_glossy):
    from nbf_addon.glossy import GlossyReferenceShader, GlossyTransport, SunLobes

    exact = sharp_glossy
    n = exact.n
    source = GlossyTransport(exact)
    model = neural.fit(source, "glossy", neural.FitConfig(epochs=2, hidden=16, features=4, glossy_core=8))
    light = _light("studio", n, 3)
    ref = exact.shade(light)[exact.active]
    # the exact TPI: the lobe cores read the light less the sun core's, or it would count twice
    _, whole = _check_whole_sun_core(source, model, light, ref, n)
    assert not whole.shade(light)[~exact.facing].any()  # seen from behind: black
    # a sharp sun low over the sphere: one direction of the core takes nearly all the error away
    dirs = sphere.texel_directions(n)
    sharp = np.full((n * n, 3), 0.05, np.float32)
    sharp[int(np.argmax(dirs @ (np.array([0.2, -0.6, 0.5]) / np.linalg.norm([0.2, -0.6, 0.5]))))] = 3.5e4
    ref = exact.shade(sharp)[exact.active]
    errors = {k: shade.relative_rmse(neural.NeuralShader(source, model, sun_core=k).shade(sharp), ref) for k in (0, 1)}
    assert errors[0] > 1e-3 and errors[1] < 0.01 * errors[0]  # 0.40% and 1.1e-7 measured
    # the transposed bits are the bake's, kept for every camera of it; split over blocks and cores
    # or not, the same radiance
    other = SunLobes(GlossyReferenceShader(exact.bake, (3.0, 2.0, 5.0)))
    assert other._planes() is whole._sun._planes()
    sun = neural.brightest(light, 16)
    np.testing.assert_allclose(whole._sun.radiance(*sun, block=8), whole._sun.radiance(*sun), rtol=1e-5, atol=1e-7)


def test_a_glossy_decoded_sun_core_snaps_to_the_bits_and_is_exact_on_the_lobe_cores(sharp_glossy, monkeypatch):
    from nbf_addon.glossy import GlossyTransport, SunLobes, ggx_slice_cos

    exact = sharp_glossy
    n = exact.n
    lobes = SunLobes(exact)
    assert lobes.seen is not None  # some texels seen from behind: the facing ones compacted
    dirs, values = neural.brightest(_light("studio", n, 4), 16)
    want = lobes.radiance(dirs, values)
    rows = exact.rows()[:, dirs].T  # (j, m): V rho cos
    lobe = ggx_slice_cos(exact.dirs[dirs], exact.bake.normal[exact.active], exact.views,
                         exact.roughness[exact.active]).T  # rho cos, 0 below the horizon
    assert (rows > 0).any() and ((rows == 0) & (lobe > 0)).any()  # lit and shadowed entries
    near, far = _near_and_far(lobe, np.random.default_rng(2))
    monkeypatch.setattr(SunLobes, "_planes", _no_bits)  # from here on, never read
    for block in (8, None):
        np.testing.assert_allclose(lobes.radiance(dirs, values, block=block, decoded=rows + near), want, rtol=1e-4,
                                   atol=1e-5 * np.abs(want).max())
    hidden = np.where(rows > 0, 0.0, lobe).astype(np.float32)  # every lit entry read as shadowed, and back
    assert not np.allclose(lobes.radiance(dirs, values, decoded=hidden + 0.4 * far), want, atol=1e-3 * np.abs(want).max())
    # a texel's decoded value is exact at its lobe core's directions
    source = GlossyTransport(exact)
    model = neural.fit(source, "glossy", neural.FitConfig(epochs=2, hidden=16, features=4, glossy_core=8))
    nn = neural.NeuralShader(source, model, sun_visibility="DECODED")
    at = np.unique(nn.core[exact.facing][:, :4])[:16]  # directions in some facing texel's core
    got = nn.decoded_at(at)
    full = exact.rows()[:, at].T
    texel, slot = np.nonzero(np.isin(nn.core[:, :, None], at).any(axis=2) & exact.facing[:, None])
    hit = np.searchsorted(at, nn.core[texel, slot])
    np.testing.assert_allclose(got[hit, texel], full[hit, texel], rtol=1e-3, atol=1e-4 * full.max())
    assert nn.floats_used == 193
    light = _light("studio", n, 4)
    ref = exact.shade(light)[exact.active]
    for precision in (np.float32, np.float16):  # the relight itself reads no bits either
        assert shade.relative_rmse(nn.shade(light, precision), ref) < 0.05


def test_lobe_core_sets_batched_by_size_give_each_texels_own_sum():
    rng = np.random.default_rng(5)
    k, n_dirs, sizes = 4, 64, [1, 3, 5, 2, 8, 3, 1]
    sets = np.stack([rng.choice(n_dirs, k, replace=False) for _ in sizes])
    which = rng.permutation(np.repeat(np.arange(len(sizes)), sizes))  # each seen texel's set
    m = len(which) + 3
    seen = np.sort(rng.permutation(m)[:len(which)])  # three texels seen from behind
    weights = np.zeros((m, k), np.float32)
    weights[seen] = rng.standard_normal((len(which), k))
    shader = object.__new__(neural.NeuralShader)
    shader._group_core(weights, seen, sets, neural._set_order(sets, which))
    batches = shader._core_groups[0]
    assert sorted(w.shape[1] for _, w, _ in batches) == [1, 2, 4, 8]  # padded to powers of two
    light = rng.random((n_dirs, 3)).astype(np.float32)
    core = np.zeros((m, k), np.intp)
    core[seen] = sets[which]
    want = np.einsum("tk,tkc->tc", weights.astype(np.float64), light[core])
    got = shader.core_radiance(light)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert not got[np.setdiff1d(np.arange(m), seen)].any()


def test_the_glossy_sun_core_over_blocks_and_through_r(bake, sharp_glossy):
    import dataclasses

    from nbf_addon import lightcode
    from nbf_addon.glossy import GlossyReferenceShader, GlossyTransport, SunLobes

    # the plane, every texel facing the camera: its bits read a block's bytes directly
    m = bake.n_texels
    shiny = dataclasses.replace(bake, albedo=np.zeros((m, 3), np.float32), glossy_tint=np.full((m, 3), 0.9, np.float32),
                                roughness=np.full(m, 0.3, np.float32))
    exact = GlossyReferenceShader(shiny, (0.5, -6.0, 4.0))
    assert exact.facing.all()
    lobes = SunLobes(exact)
    assert not lobes._flat.any()  # one normal and one roughness: n.w and Lambda(n.w) a direction
    n = shiny.direction_res
    dirs, values = neural.brightest(_light("studio", n, 4), 16)
    want = exact.rows()[:, dirs] @ (values * np.float32(sphere.texel_solid_angle(n)))
    for block in (8, 64, None):  # many blocks (and parts) or one
        np.testing.assert_allclose(lobes.radiance(dirs, values, block=block), want, rtol=1e-5, atol=1e-6 * np.abs(want).max())
    # two roughnesses, each on a run of texels: blocks within a run, and blocks across both
    cut = m // 3 // 8 * 8  # on a block edge at block=8: the blocks beside it lie in one run each
    rough = np.where(np.arange(m) < cut, np.float32(0.3), np.float32(0.6))
    two = GlossyReferenceShader(dataclasses.replace(shiny, roughness=rough), (0.5, -6.0, 4.0))
    lobes = SunLobes(two)
    assert np.array_equal(lobes._flat, np.arange(m) >= cut)
    want = two.rows()[:, dirs] @ (values * np.float32(sphere.texel_solid_angle(n)))
    for block in (8, 64, None):
        np.testing.assert_allclose(lobes.radiance(dirs, values, block=block), want, rtol=1e-5, atol=1e-6 * np.abs(want).max())
    with pytest.raises(ValueError, match="multiple of 8"):
        lobes.radiance(dirs, values, block=12)
    # a light rotated by R: the sun core integrates R's exact sun splat, the network and the lobe
    # cores the rest of the decoded map, which then holds each direction once
    glossy = sharp_glossy
    source = GlossyTransport(glossy)
    model = neural.fit(source, "glossy", neural.FitConfig(epochs=2, hidden=16, features=4, glossy_core=8))
    code = lightcode.LightCode(datasets._small_equirect("studio"), glossy.n)
    errors = {}
    for seed in (1, 2, 3):
        light = code.rotated(datasets.random_rotation(np.random.default_rng(seed)))
        ref = glossy.shade(np.asarray(light))[glossy.active]
        for k in (0, 16):
            errors.setdefault(k, []).append(shade.relative_rmse(neural.NeuralShader(source, model, sun_core=k).shade(light), ref))
    # measured 0.14-0.40% without the core and 0.002-0.02% with it; counting the sun twice (in the
    # lobe cores too) gives 64-73%
    assert all(with_sun < 0.25 * without for with_sun, without in zip(errors[16], errors[0]))


def test_a_light_with_nan_is_refused_in_every_precision(bake, model):
    """fp32 would shade it NaN and half precision drop the network's part without a word."""
    shader = neural.NeuralShader(bake, model)
    light = np.ones((bake.direction_res ** 2, 3), np.float32)
    light[5, 1] = np.nan
    for precision in (np.float32, np.float16, "bfloat16"):
        with pytest.raises(InputError, match="NaN or infinite radiance"):
            shader.shade(light, precision)


@pytest.mark.parametrize("peak", [1e38, 3e38])
def test_a_light_near_float32_s_limit_relights_finite_and_exactly_scaled(bake, model, peak):
    """NEURAL relights a light of 1e38 or 3e38 as the same light scaled down by 2^100, scaled back
    up (a power of two is exact), where its sums overflowed before (docs/robustness.md)."""
    n = bake.direction_res
    light = _light("city", n, 5)
    light = (light / light.max() * np.float32(peak)).astype(np.float32)
    light = np.maximum(light, np.float32(peak / 2))  # bright everywhere: its sums reach past float32
    for sun_core in (0, neural.SUN_CORE):
        shader = neural.NeuralShader(bake, model, sun_core=sun_core)
        with np.errstate(all="ignore"):
            out = shader.shade(light)
        assert np.isfinite(out).all()
        dim = shader.shade(np.ldexp(light, -100))
        np.testing.assert_allclose(out, np.ldexp(dim, 100), rtol=1e-5, atol=1e-6 * float(np.abs(out).max()))
