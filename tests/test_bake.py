"""The visibility bake: exactness, scale invariance, chunking, the bake file."""
import numpy as np
import pytest

from nbf_addon import scenes, sphere
from nbf_addon.bake import BakeJob, BakeResult
from nbf_addon.errors import Cancelled, InputError
from nbf_addon.raster import TexelSamples


def point_samples(points, normals):
    n = len(points)
    return TexelSamples(size=max(1, int(np.ceil(np.sqrt(n)))), texel_index=np.arange(n), triangle=np.zeros(n, int),
                        barycentric=np.zeros((n, 3)), position=np.asarray(points, float),
                        normal=np.asarray(normals, np.float32), geometric_normal=np.asarray(normals, np.float32),
                        uv=np.zeros((n, 2), np.float32), skipped_faces=0)


def quad(half, z, flip=False):
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]], float)
    tris = v[[[0, 1, 2], [0, 2, 3]]]
    return tris[:, ::-1] if flip else tris


def bake(samples, tris, n, **kw):
    albedo = np.full((len(samples.texel_index), 3), 0.8, np.float32)
    return BakeJob(samples, np.asarray(tris, np.float32), albedo, n, **kw).run()


def test_visibility_under_a_square_roof_is_exact():
    n, a = 32, 0.7
    s = point_samples([[0, 0, 0]], [[0, 0, 1]])
    v = bake(s, quad(a, 1.0), n).visibility()[0].astype(bool)
    d = sphere.texel_directions(n).astype(np.float64)
    above = d[:, 2] > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        inside = (np.abs(d[:, 0] / d[:, 2]) < a) & (np.abs(d[:, 1] / d[:, 2]) < a) & above
        margin = (np.abs(np.abs(d[:, 0] / d[:, 2]) - a) > 1e-3) & (np.abs(np.abs(d[:, 1] / d[:, 2]) - a) > 1e-3)
    expected = above & ~inside
    assert np.array_equal(v[margin], expected[margin])
    assert not v[~above].any()  # below the horizon is stored as occluded


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e4])
def test_an_open_plane_has_no_acne_at_any_scale(scale):
    p = scenes.plane(half=2.0 * scale)
    s = p.rasterize(16)
    r = bake(s, p.triangle_positions, 16)
    above = (s.normal @ sphere.texel_directions(16).T) > 0
    assert np.array_equal(r.visibility().astype(bool), above)


def default_bits(scale, offset=0.0, size=24, n=16):
    receivers, occluders = scenes.default_scene()
    for m in receivers + occluders:
        m.vertices = m.vertices * scale + offset
    s = receivers[0].rasterize(size)
    return bake(s, scenes.all_triangles(receivers + occluders), n).visibility().astype(bool)


@pytest.mark.parametrize("scale, offset", [(1e-3, 0.0), (1e4, 0.0), (1.0, 300.0)])
def test_extreme_scales_and_offsets_bake_the_same_visibility(scale, offset):
    ref = default_bits(1.0)
    other = default_bits(scale, offset)
    assert (ref != other).mean() < 1e-3  # only rays that graze an edge may flip


def test_chunks_and_threads_do_not_change_the_result():
    receivers, occluders = scenes.default_scene()
    s = receivers[0].rasterize(16)
    tris = scenes.all_triangles(receivers + occluders)
    a = bake(s, tris, 16, threads=1, chunk_rays=1 << 22)
    b = bake(s, tris, 16, threads=2, chunk_rays=5000)
    assert np.array_equal(a.visibility_bits, b.visibility_bits)


def test_chunks_bound_the_rays_in_flight():
    p = scenes.plane()
    s = p.rasterize(64)
    chunk_rays = 1 << 20
    job = BakeJob(s, p.triangle_positions, np.zeros((len(s.texel_index), 3)), 64, chunk_rays=chunk_rays)
    # a texel traces at most its above-horizon half (+ the equator row) of the N^2 directions
    assert job.chunk_texels * (64 * 64 // 2 + 64) <= 1.1 * chunk_rays
    assert job.bits.nbytes == len(s.texel_index) * 64 * 64 // 8
    job.close()


def test_transport_is_visibility_times_clamped_cosine_over_pi():
    receivers, occluders = scenes.default_scene()
    s = receivers[0].rasterize(8)
    r = bake(s, scenes.all_triangles(receivers + occluders), 16)
    d = sphere.texel_directions(16)
    expected = r.visibility() * np.maximum(r.normal @ d.T, 0) / np.pi
    assert np.allclose(r.transport(), expected, atol=1e-7)
    assert np.allclose(r.transport(3, 7), expected[3:7], atol=1e-7)


def test_cancel_stops_between_chunks():
    p = scenes.plane()
    s = p.rasterize(32)
    job = BakeJob(s, p.triangle_positions, np.zeros((len(s.texel_index), 3)), 16, chunk_rays=1000)
    calls = []
    with pytest.raises(Cancelled):
        job.run(cancelled=lambda: len(calls) > 2, progress=calls.append)
    assert 0 < job.progress < 1


def test_direction_res_must_be_a_multiple_of_four():
    p = scenes.plane()
    with pytest.raises(InputError, match="multiple of 4"):
        BakeJob(p.rasterize(4), p.triangle_positions, np.zeros((16, 3)), 10)


def test_bake_file_round_trip_and_bad_files(tmp_path):
    receivers, occluders = scenes.default_scene()
    s = receivers[0].rasterize(8)
    r = bake(s, scenes.all_triangles(receivers + occluders), 8, object_name="Plane", content_hash="abc")
    path = str(tmp_path / "Plane.nbfbake.npz")
    r.save(path)
    back = BakeResult.load(path)
    assert back.object_name == "Plane" and back.content_hash == "abc"
    assert np.array_equal(back.visibility_bits, r.visibility_bits) and np.array_equal(back.texel_index, r.texel_index)
    assert [p.name for p in tmp_path.iterdir()] == ["Plane.nbfbake.npz"]  # no temporary left behind
    with pytest.raises(InputError, match="run Bake Transport first"):
        BakeResult.load(str(tmp_path / "missing.npz"))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="bake again"):
        BakeResult.load(str(tmp_path / "bad.npz"))


def test_a_write_that_fails_midway_leaves_the_old_bake_intact(tmp_path, monkeypatch):
    receivers, occluders = scenes.default_scene()
    s = receivers[0].rasterize(8)
    r = bake(s, scenes.all_triangles(receivers + occluders), 8, object_name="Plane", content_hash="old")
    path = str(tmp_path / "Plane.nbfbake.npz")
    r.save(path)
    before = open(path, "rb").read()

    def broken_write(f, array, *a, **k):  # the first array's write finds the disk full
        f.write(b"half an array")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np.lib.format, "write_array", broken_write)
    r.content_hash = "new"
    with pytest.raises(InputError, match=r"the disk is full \(No space left on device\): nothing was replaced; "
                                         "the earlier file is intact"):
        r.save(path)
    assert open(path, "rb").read() == before
    assert [p.name for p in tmp_path.iterdir()] == ["Plane.nbfbake.npz"]  # the temporary file is gone


def test_atomic_writes_get_ordinary_file_permissions(tmp_path):
    import os
    import stat

    from nbf_addon import io

    from safetensors.numpy import save_file

    path = str(tmp_path / "x.json")
    io.atomic_write_json(path, {"a": 1})
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o666 & ~mask
    # a writer that replaces the temporary file (safetensors makes its files 0600) too: the models
    # in a shared cache read like any other file
    model = str(tmp_path / "m.safetensors")
    with io.atomic_path(model) as tmp:
        save_file({"w": np.zeros(3, np.float32)}, tmp)
    assert stat.S_IMODE(os.stat(model).st_mode) == 0o666 & ~mask
