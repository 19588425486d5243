"""Environment import: energy preservation, bad texels, EXR IO."""
import os
import sys

import numpy as np
import pytest

from nbf_addon import envmap, io, sphere
from nbf_addon.errors import InputError


def sun_equirect(h=512, w=1024, sun_dir=(0.3, -0.5, 0.8), width_deg=1.5, value=4e4, sky=0.5):
    rows, cols = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    q = sphere.equirect_to_direction(cols, 1.0 - rows)
    s = np.asarray(sun_dir, float) / np.linalg.norm(sun_dir)
    disc = q @ s > np.cos(np.radians(width_deg / 2))
    img = np.full((h, w, 3), sky, dtype=np.float32)
    img[disc] = value
    return img, disc


@pytest.mark.parametrize("n", [16, 32, 64, 128])
@pytest.mark.parametrize("rotation", [(0, 0, 0), (0.7, -1.1, 2.5)])
def test_a_small_bright_sun_keeps_its_integral(n, rotation):
    img, disc = sun_equirect()
    light = envmap.equirect_to_octahedral(img, n, sphere.euler_xyz_matrix(rotation))
    assert np.allclose(envmap.octahedral_integral(light, n), envmap.equirect_integral(img), rtol=1e-5)
    # the sun's energy stays in a few texels around its (rotated) direction, not smeared
    s = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    d_world = sphere.euler_xyz_matrix(rotation).T @ s
    near = sphere.texel_directions(n) @ d_world > np.cos(np.radians(1.5) + 2 * np.sqrt(sphere.texel_solid_angle(n)))
    sun_energy = 4e4 * 2 * np.pi * (1 - np.cos(np.radians(0.75)))
    near_energy = (light[near, 0] - 0.5).sum() * sphere.texel_solid_angle(n)
    assert near_energy == pytest.approx(sun_energy, rel=0.1)


@pytest.mark.parametrize("height, width, n", [(8, 16, 32), (32, 64, 64), (128, 256, 128), (64, 8, 32), (8, 8, 64),
                                             (2, 2, 32)])
def test_a_uniform_map_smaller_than_the_octahedral_map_resamples_to_no_holes(height, width, n):
    """Pixels larger than a texel: every texel still catches sub-pixels, within 15% of uniform
    (before, an 8 x 16 map left a tenth of a 32^2 map black). Maps that are not 2:1 too, whose
    pixels are wider than they are high (before, a 64 x 8 map left texels black)."""
    out = envmap.equirect_to_octahedral(np.ones((height, width, 3), np.float32), n)
    assert 0.85 < out.min() and out.max() < 1.15
    assert abs(out.mean() - 1.0) < 1e-3  # the integral is kept, as before


@pytest.mark.parametrize("height, width, n", [(1024, 8, 256), (8, 1024, 256), (64, 8, 32), (512, 1024, 256)])
def test_supersampling_is_bounded_for_maps_far_from_2_to_1(height, width, n):
    """Each axis counts its own pixel side: a map far narrower or wider than 2:1 is not oversampled
    along its short side (one number for both axes gave a 1024 x 8 map 1.7e9 sub-pixels at 256^2),
    and a 2:1 map's is what it was."""
    down, across = envmap.default_supersample(height, n, width)
    assert height * width * down * across <= 400 * n * n
    texel = np.sqrt(sphere.texel_solid_angle(n))  # still 8 or more sub-pixels across a texel, each way
    assert down * height * texel / np.pi >= min(8, 2 * height * texel / np.pi) - 1e-9
    assert across * width * texel / (2 * np.pi) >= min(8, 2 * width * texel / (2 * np.pi)) - 1e-9
    if width == 2 * height:
        assert down == across


def test_sanitize_zeroes_and_counts_nan_inf_and_negative():
    img = np.ones((8, 16, 3), np.float32)
    img[0, 0, 0] = np.nan
    img[1, 1, :] = np.inf
    img[2, 2, 1] = -np.inf
    img[3, 3, 2] = -0.5
    out = envmap.sanitize(img)
    assert out.nonfinite == 3 and out.negative == 1
    assert np.isfinite(out.radiance).all() and (out.radiance >= 0).all()
    assert out.radiance[5, 5, 0] == 1.0
    light = envmap.equirect_to_octahedral(out.radiance, 8)
    assert np.isfinite(light).all()


def test_sanitize_rejects_a_non_image():
    with pytest.raises(InputError, match="H x W x 3"):
        envmap.sanitize(np.ones((4, 4)))
    with pytest.raises(InputError, match="empty image"):
        envmap.sanitize(np.ones((0, 4, 3)))


@pytest.mark.parametrize("shape", [(1, 1), (1, 64), (32, 1)])
def test_a_map_one_texel_high_or_wide_is_read_as_blender_samples_it(shape):
    """A 1 x 1 colour is a constant environment, not "must be an H x W x 3 image"."""
    a = np.random.default_rng(0).uniform(0.5, 2.0, shape + (4,)).astype(np.float32)
    clean = envmap.sanitize(a).radiance
    want = a[..., :3]  # the same values, repeated along the short axis
    want = np.repeat(want, 2, axis=0) if shape[0] == 1 else want
    want = np.repeat(want, 2, axis=1) if shape[1] == 1 else want
    np.testing.assert_array_equal(clean, want)
    light = envmap.equirect_to_octahedral(clean, 8)
    assert np.isfinite(light).all()
    a[0, 0, 0] = np.nan  # one bad texel of the file is one, not one a repeat
    assert envmap.sanitize(a).nonfinite == 1
    np.testing.assert_allclose(envmap.octahedral_integral(light, 8), envmap.equirect_integral(clean), rtol=1e-5)


def test_grey_and_layered_exr_environments_are_read(tmp_path):
    import OpenEXR

    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    y = np.random.default_rng(1).uniform(0, 3, (4, 8)).astype(np.float32)
    with OpenEXR.File(hdr, {"Y": y}) as f:  # luminance only: grey
        f.write(str(tmp_path / "grey.exr"))
    np.testing.assert_array_equal(envmap.read_exr(str(tmp_path / "grey.exr")), np.repeat(y[..., None], 3, axis=2))
    layer = {f"diffuse.{c}": np.full((4, 8), v, np.float32) for c, v in zip("RGB", (1.0, 2.0, 3.0))}
    with OpenEXR.File(hdr, layer) as f:  # one layer of colour
        f.write(str(tmp_path / "layer.exr"))
    assert (envmap.read_exr(str(tmp_path / "layer.exr")) == [1.0, 2.0, 3.0]).all()
    chroma = {"Y": y, "RY": np.ones((4, 8), np.float32), "BY": np.ones((4, 8), np.float32)}
    with OpenEXR.File(hdr, chroma) as f:  # colour as luminance and chroma: not read as grey
        f.write(str(tmp_path / "chroma.exr"))
    with pytest.raises(InputError, match=r"luminance and chroma \(Y, RY, BY\): save it as RGB"):
        envmap.read_exr(str(tmp_path / "chroma.exr"))
    two = {f"{name}.{c}": np.ones((4, 8), np.float32) for name in ("a", "b") for c in "RGB"}
    with OpenEXR.File(hdr, two) as f:  # two: which one is the sky is not ours to guess
        f.write(str(tmp_path / "two.exr"))
    with pytest.raises(InputError, match="no RGB channels but layers a, b: keep one of them"):
        envmap.read_exr(str(tmp_path / "two.exr"))


def test_exr_round_trip(tmp_path):
    img, _ = sun_equirect(h=32, w=64, value=3.5e4)
    path = str(tmp_path / "env.exr")
    io.write_exr(path, img)
    back = envmap.read_exr(path)
    assert back.shape == img.shape and np.array_equal(back, img)


def test_truncated_exr_is_a_clear_error(tmp_path):
    img, _ = sun_equirect(h=32, w=64)
    path = tmp_path / "env.exr"
    io.write_exr(str(path), img)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(InputError, match="cannot read env.exr"):
        envmap.read_exr(str(path))


def test_missing_exr_is_a_clear_error(tmp_path):
    with pytest.raises(InputError, match="not found"):
        envmap.read_exr(str(tmp_path / "nope.exr"))


def test_bundled_hdris_are_found_and_resample_finite():
    path = envmap.bundled_hdri("courtyard")
    light = envmap.equirect_to_octahedral(envmap.sanitize(envmap.read_exr(path)).radiance, 32)
    assert light.shape == (1024, 3) and np.isfinite(light).all() and light.max() > 1


@pytest.mark.parametrize("n", [32, 64])
def test_fast_rotation_keeps_the_energy_and_shades_close_to_the_exact_resample(n):
    from nbf_addon import datasets, scenes, shade
    from nbf_addon.bake import BakeJob

    img, _ = sun_equirect(h=256, w=512, value=3.5e4)
    fast = envmap.FastRotation(img, n)
    receivers, occluders = scenes.default_scene()
    s = receivers[0].rasterize(16)
    ref = shade.ReferenceShader(BakeJob(s, scenes.all_triangles(receivers + occluders),
                                        np.full((len(s.texel_index), 3), 0.8, np.float32), n).run())
    rng = np.random.default_rng(3)
    for _ in range(4):
        r = datasets.random_rotation(rng)
        exact = envmap.equirect_to_octahedral(img, n, r)
        approx = fast.light(r)
        assert np.allclose(envmap.octahedral_integral(approx, n), envmap.octahedral_integral(exact, n), rtol=0.01)
        assert shade.relative_rmse(ref.shade(approx), ref.shade(exact)) < 0.1


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_FSIZE as Linux applies it")
def test_an_exr_write_cut_short_by_the_disk_is_an_error_and_keeps_the_old_file(tmp_path):
    """OpenEXR reports no error where its last flush fails: the file is read back before it may
    replace the old one. A file size limit cuts the write short here, as a full disk would."""
    import subprocess
    import textwrap

    script = textwrap.dedent(f"""
        import resource, signal, sys
        import numpy as np
        from nbf_addon import io
        from nbf_addon.errors import InputError
        path = {str(tmp_path / "t.exr")!r}
        img = np.zeros((256, 256, 4), np.float32)
        img[:8, :8] = 1
        io.write_exr(path, img)
        good = open(path, "rb").read()
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (len(good) - 20, resource.RLIM_INFINITY))
        img[:8, :8] = np.random.default_rng(0).random((8, 8, 4))  # compresses less: a larger file
        try:
            io.write_exr(path, img)
        except InputError as e:
            print("refused:", e)
        print("intact" if open(path, "rb").read() == good else "replaced")
    """)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    r = subprocess.run([sys.executable, "-c", script], cwd=root, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == ["refused: cannot write t.exr: it did not read back whole (a full disk?); "
                                     "the earlier file is intact", "intact"], r.stdout
    assert [p.name for p in tmp_path.iterdir()] == ["t.exr"]  # no temporary file left


def test_a_whole_exr_reads_as_whole_and_a_cut_one_does_not(tmp_path):
    """io.exr_whole reads a scanline file's offset table, without decoding it."""
    path = str(tmp_path / "w.exr")
    for shape, half in (((16, 16, 3), False), ((100, 37, 4), True), ((1, 1, 3), False)):
        io.write_exr(path, np.random.default_rng(0).random(shape).astype(np.float32), half=half)
        assert io.exr_whole(path), shape
    data = open(path, "rb").read()
    for cut in (1, 9, len(data) // 2, len(data) - 4):
        open(path, "wb").write(data[:-cut])
        assert not io.exr_whole(path), cut


def test_quiet_output_from_two_threads_leaves_the_output_as_it_was():
    """A live-pass worker and the UI thread may read EXRs together: their silencing must not cross
    (the thread leaving last would put back the other's silenced stdout and descriptor 2)."""
    import threading
    import time

    stdout, fd2 = sys.stdout, os.fstat(2)
    inside, go, first_out = threading.Event(), threading.Event(), threading.Event()

    def first():
        with io.quiet_output():
            inside.set()
            go.wait(5)
        first_out.set()

    def second():
        with io.quiet_output():
            first_out.wait(5)  # leaves after the first

    a = threading.Thread(target=first)
    a.start()
    inside.wait(5)
    b = threading.Thread(target=second)
    b.start()  # would enter while the first is inside
    time.sleep(0.1)
    go.set()
    a.join(5)
    b.join(5)
    after = os.fstat(2)
    assert sys.stdout is stdout and (after.st_dev, after.st_ino) == (fd2.st_dev, fd2.st_ino)
