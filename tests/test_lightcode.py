"""The light latent and the rotation network R (lightcode): the split, the RBF code, R and its file."""
import os

import numpy as np
import pytest

from nbf_addon import datasets, envmap, lightcode, linalg, sphere
from nbf_addon.errors import InputError


def _sky_from_latent(z, n):
    return lightcode.decoder_matrix(n).astype(np.float64) @ z


def test_split_keeps_the_map_and_bounds_the_sky():
    img = np.full((32, 64, 3), 0.5, np.float32)
    img[10, 20] = 3.5e4  # a sun
    sky, sun = lightcode.split(img)
    np.testing.assert_allclose(sky + sun, img, rtol=1e-6)
    assert sun[10, 20].sum() > 0.98 * 3 * 3.5e4 and np.count_nonzero(sun.sum(axis=2)) == 1
    lum = sky @ lightcode.LUMINANCE
    assert lum.max() < 0.02 * 3.5e4
    # the sun's pixel is clamped to the threshold, and every other sky pixel is below it
    assert lum[10, 20] == pytest.approx(lum.max(), rel=1e-5) and np.delete(lum.ravel(), 10 * 64 + 20).max() < lum.max()
    uniform = np.full((16, 32, 3), 2.0, np.float32)
    assert not lightcode.split(uniform)[1].any()  # nothing stands out: no sun
    assert not lightcode.split(np.zeros((8, 16, 3), np.float32))[1].any()  # a black map is all sky, and finite


def test_a_point_light_on_a_dark_sky_leaves_the_sky_smooth():
    """One 1e6 pixel over a 1e-3 sky: the pixel's whole excess over the sky goes to the sun, so the
    sky's fit has no spike to ring around (before, the light went negative by up to 11 and
    shadowed texels were lit 100x too bright)."""
    eq = np.full((32, 64, 3), 1e-3, np.float32)
    eq[6, 20] = 1e6
    sky, sun = lightcode.split(eq)
    assert np.array_equal(sky + sun, eq) and sky.max() < 1e-2
    rotation = sphere.euler_xyz_matrix((0.3, 0.2, 1.0))
    light = lightcode.LightCode(eq, 16).light(rotation)
    exact = envmap.equirect_to_octahedral(eq, 16, rotation)
    assert light.min() > 0.5e-3 and np.abs(light - exact).sum() < 1e-4 * np.abs(exact).sum()


@pytest.mark.parametrize("lamps", [1, 10])
def test_a_point_light_on_a_black_world_is_all_sun(lamps):
    """Nothing but a lamp: the sky's share is 0, and the light stays the sun's (before, the sky's
    fit took the lamp, and the light rang negative by 15% of its peak)."""
    eq = np.zeros((64, 128, 3), np.float32)
    eq[20, 40:40 + lamps] = 1e6
    sky, sun = lightcode.split(eq)
    assert np.array_equal(sky + sun, eq) and sun.sum() > 0.99 * eq.sum()
    light = lightcode.LightCode(eq, 16).light(sphere.euler_xyz_matrix((0.3, 0.2, 1.0)))
    assert light.min() >= 0.0


def test_encoder_recovers_a_latent_its_decoder_made():
    z = np.random.default_rng(1).normal(size=(lightcode.CENTRES, 3))
    np.testing.assert_allclose(lightcode.encode(_sky_from_latent(z, 64), 64), z, atol=1e-6 * np.abs(z).max())
    np.testing.assert_allclose(lightcode.encoder_matrix(64) @ _sky_from_latent(z, 64), z, atol=1e-6 * np.abs(z).max())
    # below FIT_RES a texel is the field's mean over it: 2 x 2 texels of 64^2 make one of 32^2
    assert lightcode.FIT_RES == 64
    fine = _sky_from_latent(z, 64).reshape(32, 2, 32, 2, 3).mean(axis=(1, 3)).reshape(32 * 32, 3)
    np.testing.assert_allclose(_sky_from_latent(z, 32), fine, atol=1e-6 * np.abs(fine).max())  # float32 K


def test_rotation_network_is_the_identity_at_no_rotation_and_follows_a_rotated_field():
    model = lightcode.base_model()
    n = 64
    z = np.random.default_rng(2).normal(size=(lightcode.CENTRES, 2))
    field = _sky_from_latent(z, n)
    same = _sky_from_latent(model.rotate(z, lightcode.rotation_6d(np.eye(3))), n)
    assert np.linalg.norm(same - field) < 0.005 * np.linalg.norm(field)  # 0.14% measured (1536 centres)
    # a field of the decoder's own under a rotation: decoding R(z) is close to the field evaluated
    # at the rotated directions (the re-projection on fixed centres loses a little)
    r = datasets.random_rotation(np.random.default_rng(3))
    d = sphere.texel_directions(n).astype(np.float64)
    exact = lightcode.kernel((d @ r.T) @ lightcode.centres().T) @ z  # field(R d)
    via_r = _sky_from_latent(model.rotate(z, lightcode.rotation_6d(r)), n)
    assert np.linalg.norm(via_r - exact) < 0.06 * np.linalg.norm(exact)  # 3.1% measured (a rough random field)
    assert np.linalg.norm(field - exact) > 0.5 * np.linalg.norm(exact)  # the rotation is not trivial


def test_tabulated_kernel_matrix_is_f_of_every_pair_and_zero_beyond_the_cutoff():
    model = lightcode.RotationModel.initial()
    r = datasets.random_rotation(np.random.default_rng(9))
    a = lightcode.angles(r)[::8]  # every 8th row: f's MLP over all pairs would take most of the test's time
    # R's initial kernel, the nearest of its table's entries: 1.5e-4 (half a step of its slope; 2.8e-4 a step off)
    assert np.abs(model.kernel_matrix(r)[::8] - model.f(a))[a < lightcode.CUTOFF - 0.01].max() < 2e-4
    w, b = model.layers[-1]
    model.layers[-1] = (np.random.default_rng(8).normal(scale=0.2, size=w.shape).astype(np.float32), b)  # g != 0
    model._table = None
    exact = model.f(a)
    table = model.kernel_matrix(r)[::8]
    inside = a < lightcode.CUTOFF - 0.01  # pairs within a table step of the cutoff may round either way
    assert inside.mean() > 0.05 and (~inside).mean() > 0.5
    assert np.abs(table - exact)[inside].max() < 3e-3 * np.abs(exact).max()  # g's slope at 0 angle: 2e-3
    assert not table[a > lightcode.CUTOFF + 0.01].any()
    # the blocked product over each cell's neighbours is the same as the whole matrix's, at any rotation
    z = np.random.default_rng(10).normal(size=(lightcode.CENTRES, 3))
    res, index, _ = lightcode.neighbours()
    for q in (r, np.eye(3), datasets.random_rotation(np.random.default_rng(11))):
        matrix = model.kernel_matrix(q)
        full = matrix @ z.astype(np.float32)
        blocked = model.kernel_product(q, model.blocks(z))
        # the two round a few cosines to the neighbouring table entry (1.6e-4 measured)
        assert np.abs(blocked - full).max() < 1e-3 * np.abs(full).max()
        # every pair within the cutoff is among the candidates of the cell its rotated centre is in
        cells = sphere.direction_to_texel(lightcode.centres() @ q.T, res)
        for i in range(0, lightcode.CENTRES, 7):
            assert set(np.nonzero(matrix[i])[0]) <= set(index[cells[i]])


def test_rotation_6d_round_trips_and_is_continuous_across_pi():
    r = datasets.random_rotation(np.random.default_rng(4))
    np.testing.assert_allclose(lightcode.matrix_from_6d(lightcode.rotation_6d(r)), r, atol=1e-12)
    model = lightcode.base_model()
    z = np.random.default_rng(5).normal(size=(lightcode.CENTRES, 1))
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])

    def about(angle):  # Rodrigues
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k

    eps = 1e-4
    a, b = lightcode.rotation_6d(about(np.pi - eps)), lightcode.rotation_6d(about(-np.pi + eps))
    assert np.linalg.norm(a - b) < 4 * eps  # +pi and -pi are one rotation, and the 6D input says so
    out_a, out_b = _sky_from_latent(model.rotate(z, a), 32), _sky_from_latent(model.rotate(z, b), 32)
    assert np.linalg.norm(out_a - out_b) < 1e-2 * np.linalg.norm(out_a)


def test_light_code_matches_the_exact_resample_and_keeps_the_sun():
    img = datasets._small_equirect("city")  # a training HDRI with a 3e4 sun
    n = 32
    code = lightcode.LightCode(img, n)
    omega = sphere.texel_solid_angle(n)
    d = sphere.texel_directions(n).astype(np.float64)
    for seed in (6, 7):
        r = datasets.random_rotation(np.random.default_rng(seed))
        exact = envmap.equirect_to_octahedral(img, n, r)
        light = code.light(r)
        assert light.dtype == np.float32 and light.shape == (n * n, 3) and np.isfinite(light).all()
        np.testing.assert_allclose(light.sum(axis=0) * omega, exact.sum(axis=0) * omega, rtol=0.005)  # 0.03% measured (1536 centres)
        # the sun lands in the texel the exact resample puts it in: its sub-pixels are the resample's
        assert np.argmax(light[:, 1]) == np.argmax(exact[:, 1])
        sun = lightcode.split(img)[1]
        np.testing.assert_allclose(code.rotated(r).sun, envmap.equirect_to_octahedral(sun, n, r), rtol=1e-6, atol=0)
        # irradiance of cosine lobes around the sphere (diffuse shading without shadows)
        normals = datasets.random_unit(np.random.default_rng(seed), 64)
        cos = np.maximum(0.0, normals @ d.T) * omega
        e_exact, e_code = cos @ exact, cos @ light
        assert np.linalg.norm(e_code - e_exact) < 0.005 * np.linalg.norm(e_exact)  # 0.02% and 0.02% measured (1536 centres)


def test_rotations_in_two_threads_at_once_give_what_one_at_a_time_gives():
    """The live pass and the settled pass may rotate one light code at once: R's buffers are kept
    a thread, and the sun's splat runs on a helper thread beside R."""
    import concurrent.futures

    code = lightcode.LightCode(datasets._small_equirect("city"), 16)
    rotations = [datasets.random_rotation(np.random.default_rng(s)) for s in range(8)]
    alone = [(code.rotated(r).fz.copy(), code.rotated(r).sun.copy()) for r in rotations]
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        for _ in range(5):
            both = list(pool.map(lambda r: code.rotated(r), rotations))
            for light, (fz, sun) in zip(both, alone):
                np.testing.assert_array_equal(light.fz, fz)
                np.testing.assert_array_equal(light.sun, sun)


def test_the_helper_thread_stops_and_a_later_rotation_starts_another():
    code = lightcode.LightCode(datasets._small_equirect("city"), 16)
    r = datasets.random_rotation(np.random.default_rng(13))
    first = code.rotated(r)
    threads = list(linalg.helper()._threads)  # the objects: the extension's copy names its thread alike
    assert threads and all(t.is_alive() for t in threads)
    linalg.stop_helper()
    assert not any(t.is_alive() for t in threads) and linalg.helper.cache_info().currsize == 0
    linalg.stop_helper()  # twice is harmless
    again = code.rotated(r)
    np.testing.assert_array_equal(again.sun, first.sun)
    np.testing.assert_array_equal(again.fz, first.fz)
    # a rotation that meets a helper stopped under it (another thread unregistering) splats itself
    stopped = linalg.helper()
    stopped.shutdown(wait=True)
    late = code.rotated(r)
    np.testing.assert_array_equal(late.sun, first.sun)
    linalg.stop_helper()


def test_the_rotated_map_encoded_directly_is_what_r_is_measured_against():
    """lightcode.encoded_rotated: the rotated sky fitted into R's light latent without R, plus the
    exact sun. The shipped R at no rotation gives nearly the same light; at a rotation both are
    near the exact map, and the sun is the exact resample's."""
    img = datasets._small_equirect("city")
    n = 32
    same = lightcode.encoded_rotated(img, n, np.eye(3))
    assert same.dtype == np.float32 and same.shape == (n * n, 3)
    code = lightcode.LightCode(img, n)
    assert np.linalg.norm(code.light(np.eye(3)) - same) < 0.002 * np.linalg.norm(same)  # 0.014% measured
    r = datasets.random_rotation(np.random.default_rng(12))
    exact = envmap.equirect_to_octahedral(img, n, r)
    direct = lightcode.encoded_rotated(img, n, r)
    sun = envmap.equirect_to_octahedral(lightcode.split(img)[1], n, r)
    sky = direct - sun  # what the latent holds of the rotated sky, against the sky resampled exactly
    assert np.linalg.norm(sky - (exact - sun)) < 0.06 * np.linalg.norm(exact - sun)  # 3.0% measured: the blur
    assert np.linalg.norm(code.light(r) - direct) < 0.02 * np.linalg.norm(direct)  # 0.39% measured: R's own
    np.testing.assert_allclose(direct.sum(axis=0), exact.sum(axis=0), rtol=1e-4)  # the sun's energy and the sky's


def test_a_rotated_light_projects_as_its_map_does():
    code = lightcode.LightCode(datasets._small_equirect("city"), 32)
    light = code.rotated(datasets.random_rotation(np.random.default_rng(12)))
    full = np.asarray(light)
    assert full.shape == (32 * 32, 3) and full.dtype == np.float32 and full.flags.c_contiguous
    np.testing.assert_array_equal(full, code.light(datasets.random_rotation(np.random.default_rng(12))))
    basis_t = np.random.default_rng(13).normal(size=(40, 32 * 32)).astype(np.float32)
    cache = {}
    for _ in range(2):  # the second time from the caller's cache
        np.testing.assert_allclose(light.project(basis_t, cache), basis_t @ full, rtol=1e-4,
                                   atol=1e-4 * np.abs(basis_t @ full).max())
    assert len(cache) == 1
    np.testing.assert_allclose(light.project(basis_t), basis_t @ full, rtol=1e-4, atol=1e-4 * np.abs(basis_t @ full).max())
    assert not full.flags.writeable and np.array(light).flags.writeable  # np.array copies the shared map
    with pytest.raises(InputError, match="cannot project"):
        light.project(basis_t[:, :100])


def test_light_code_of_a_black_or_extreme_environment_stays_finite():
    n = 16
    r = datasets.random_rotation(np.random.default_rng(8))
    assert not lightcode.LightCode(np.zeros((16, 32, 3), np.float32), n).light(r).any()
    img = np.full((32, 64, 3), 1e-3, np.float32)
    img[5, 7] = 1e6  # a sun far above the bundled maps' 3.5e4, on a sky at their darkest
    light = lightcode.LightCode(img, n).light(r)
    exact = envmap.equirect_to_octahedral(img, n, r)
    assert np.isfinite(light).all()
    np.testing.assert_allclose(light.sum(axis=0), exact.sum(axis=0), rtol=0.005)
    assert np.argmax(light[:, 0]) == np.argmax(exact[:, 0])


def test_rotation_file_round_trip_and_clear_errors(tmp_path):
    model = lightcode.base_model()
    path = str(tmp_path / "r.safetensors")
    model.save(path)
    back = lightcode.RotationModel.load(path)
    assert back.hash == model.hash
    with pytest.raises(InputError, match="no rotation network"):
        lightcode.RotationModel.load(str(tmp_path / "missing.safetensors"))
    from safetensors.numpy import save_file

    bad = str(tmp_path / "bad.safetensors")
    save_file({"mixing": np.zeros((2, 2), np.float32)}, bad, metadata={"format": "something-else"})
    with pytest.raises(InputError, match="not a rotation network"):
        lightcode.RotationModel.load(bad)
    tampered = lightcode.RotationModel(model.layers, model.mixing * 1.01, model.info)
    tampered_path = str(tmp_path / "t.safetensors")
    tampered.save(tampered_path)
    with open(tampered_path, "rb") as f:
        blob = f.read()
    blob = blob.replace(tampered.hash.encode(), model.hash.encode())  # the weights no longer match the hash
    with open(tampered_path, "wb") as f:
        f.write(blob)
    with pytest.raises(InputError, match="corrupted"):
        lightcode.RotationModel.load(tampered_path)


def test_shipped_rotation_network_is_small_and_says_how_it_was_trained():
    assert os.path.getsize(lightcode.BASE_PATH) <= 20 * 2 ** 20
    info = lightcode.base_model().info
    # what its skies were made of, and those it was validated on: training HDRIs, never the evaluation ones
    assert set(info["hdris"]) | set(info.get("validation_hdris") or ()) == set(envmap.TRAINING_HDRIS)
    assert info["trained_steps"] >= 1 and info["held_out_kept"] <= info["held_out_start"]


def test_rotation_training_is_seeded_keeps_its_best_and_cancels():
    pytest.importorskip("torch")
    from nbf_addon import train_rotation
    from nbf_addon.errors import Cancelled

    with pytest.raises(InputError, match="evaluation only"):
        train_rotation.Skies(16, names=("city", "sunset"))
    skies = train_rotation.Skies(16, names=("city", "studio"))
    small = dict(n=16, lr=1e-3, epoch_steps=2, rotations=2, held_out_rotations=2)
    a = train_rotation.fit(steps=4, skies=skies, **small)
    b = train_rotation.fit(steps=4, skies=skies, **small)
    assert a.hash == b.hash  # the same seed gives the same weights
    assert a.info["hdris"] == ["city", "studio"]
    assert a.info["held_out_kept"] <= a.info["held_out_start"]
    held = train_rotation.held_out_error(a, 16, skies=skies, rotations=2)
    assert a.info["held_out_kept"] == pytest.approx(held, rel=1e-5)
    with pytest.raises(Cancelled):
        train_rotation.fit(steps=4, n=16, skies=skies, cancelled=lambda: True)
    # validated on a sky it never trains on: the weights kept are the best there
    city, studio = train_rotation.Skies(16, names=("city",)), train_rotation.Skies(16, names=("studio",))
    c = train_rotation.fit(steps=4, skies=city, validation=studio, **small)
    assert c.info["hdris"] == ["city"] and c.info["validation_hdris"] == ["studio"]
    on_studio = train_rotation.held_out_error(c, 16, skies=studio, rotations=2)
    assert c.info["held_out_kept"] == pytest.approx(on_studio, rel=1e-5)
    assert c.info["held_out_kept"] != pytest.approx(train_rotation.held_out_error(c, 16, skies=city, rotations=2), rel=1e-3)


def test_rotation_training_learns_a_distorted_kernel_back():
    pytest.importorskip("torch")
    from nbf_addon import train_rotation

    skies = train_rotation.Skies(16, names=("courtyard",))
    start = lightcode.RotationModel.initial()
    w, b = start.layers[-1]
    start.layers[-1] = (w, b + 0.3)  # the kernel 30% too strong everywhere
    distorted = train_rotation.held_out_error(start, 16, skies=skies)
    # 0.113 against 0.026 measured (the held-out error relative to encoding the rotated sky)
    assert distorted > 2.5 * train_rotation.held_out_error(lightcode.RotationModel.initial(), 16, skies=skies)
    trained = train_rotation.fit(steps=20, n=16, lr=2e-2, epoch_steps=5, rotations=2, per_rotation=4, skies=skies,
                                 train_mixing=False, start=start)
    assert trained.info["held_out_kept"] < distorted / 2.5  # 0.027 after 20 steps: 4.2x lower
