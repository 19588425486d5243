"""Faults a hostile tester tries (issue 33): extreme light, damaged files, shared caches, failed
writes. Each test fails without its fix; docs/robustness.md lists the cases."""
import os

import numpy as np
import pytest

from nbf_addon import bases, scenes
from nbf_addon.bake import BakeJob
from nbf_addon.errors import InputError
from nbf_addon.shade import ReferenceShader

from test_blender import pixels, setup_scene


@pytest.fixture(scope="module")
def small_bake():
    rec, occ = scenes.default_scene()
    s = rec[0].rasterize(8)
    return BakeJob(s, scenes.all_triangles(rec + occ), np.full((len(s.texel_index), 3), 0.8, np.float32), 8,
                   content_hash="faults").run()


def _bright_light(peak):
    """An 8^2 light with some structure whose brightest texel is `peak`."""
    rng = np.random.default_rng(3)
    light = rng.uniform(0.25, 1.0, (64, 3)).astype(np.float32)
    return light / light.max() * np.float32(peak)


# ---------------------------------------------------------------- 5. never non-finite pixels
@pytest.mark.parametrize("method", sorted(bases.METHODS))
@pytest.mark.parametrize("peak", [1e38, 3e38])
def test_an_environment_near_float32_s_limit_shades_finite_with_every_compressed_method(small_bake, method, peak):
    light = _bright_light(peak)
    shader = bases.make_shader(method, small_bake, 48)
    with np.errstate(all="ignore"):
        out = shader.shade(light)
    assert np.all(np.isfinite(out))
    # the same shade as of the light scaled down by 2^100, scaled back up
    dim = shader.shade(np.ldexp(light, -100))
    np.testing.assert_allclose(out, np.ldexp(dim, 100), rtol=1e-5, atol=1e-6 * float(np.abs(out).max()))


def test_a_glossy_compressed_shade_near_float32_s_limit_is_finite(small_bake):
    from nbf_addon.glossy import GlossyReferenceShader, GlossyTransport

    exact = GlossyReferenceShader(small_bake, (0.5, -6.0, 4.0), roughness=np.full(small_bake.n_texels, 0.4),
                                  tint=np.full((small_bake.n_texels, 3), 0.9, np.float32))
    source = GlossyTransport(exact)
    for method in sorted(bases.METHODS):
        with np.errstate(all="ignore"):
            out = source.scatter(bases.make_shader(method, source, 48).shade(_bright_light(1e38)))
        assert np.all(np.isfinite(out)), method


def test_a_radiance_past_float32_is_refused_by_name():
    good = np.ones((4, 3), np.float32)
    bases.check_finite(good, "Rock")  # nothing to say
    for bad in (np.inf, np.nan):
        r = good.copy()
        r[2, 1] = bad
        with pytest.raises(InputError, match="'Rock'.*not finite"):
            bases.check_finite(r, "Rock")


def test_an_environment_of_1e38_shades_finite_pixels_in_blender(blender):
    bpy = blender
    setup_scene(bpy, env=None)
    env = bpy.data.images.new("blinding", 16, 8, float_buffer=True)
    env.pixels.foreach_set(np.full(16 * 8 * 4, 1e38, np.float32))
    sc = bpy.context.scene
    sc.nbf.env_image = env
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    for method in ("REFERENCE", "SH", "PCA", "SG"):
        sc.nbf.method = method
        assert bpy.ops.nbf.shade() == {'FINISHED'}
        out = pixels(bpy, "NBF_Plane")
        assert np.isfinite(out).all() and out[:, :3].max() > 1e36, method


def test_a_non_finite_shade_is_refused_and_keeps_the_texture_in_shade_and_the_live_pass(blender, monkeypatch):
    bpy = blender
    import conftest

    ext = conftest.extension_module()
    setup_scene(bpy)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'} and bpy.ops.nbf.shade() == {'FINISHED'}
    before = pixels(bpy, "NBF_Plane").copy()
    real = ext.nbf_addon.shade.ReferenceShader.shade

    def poisoned(self, light):
        out = real(self, light)
        out[0, 0] = np.nan
        return out

    monkeypatch.setattr(ext.nbf_addon.shade.ReferenceShader, "shade", poisoned)
    with pytest.raises(RuntimeError, match="'Plane'.*not finite"):
        bpy.ops.nbf.shade()
    assert np.array_equal(pixels(bpy, "NBF_Plane"), before)
    bpy.context.scene.nbf.rotation = (0.0, 0.0, 2.5)  # the live pass: skipped, said, texture kept
    assert np.array_equal(pixels(bpy, "NBF_Plane"), before)
    assert "not finite" in bpy.context.scene.nbf.last_report


def test_the_command_line_refuses_a_non_finite_shade(small_bake, monkeypatch):
    from nbf_addon import __main__ as cli

    light_peak = np.float32(3e38)
    monkeypatch.setattr(ReferenceShader, "shade", lambda self, light: np.full((small_bake.n_texels, 3), np.inf,
                                                                              np.float32))
    with pytest.raises(InputError, match="not finite"):
        cli.shade_bake(small_bake, np.full((8, 16, 3), light_peak, np.float32), (0.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def tiny_model(small_bake):
    pytest.importorskip("torch")
    from nbf_addon import neural

    return neural.fit(small_bake, config=neural.FitConfig(epochs=1, hidden=16, features=4), source_hash="k")


@pytest.mark.parametrize("bad", [np.nan, np.inf, 1e30])
def test_a_latent_texture_holding_nan_inf_or_1e30_is_refused_naming_the_file(small_bake, tiny_model, tmp_path, bad):
    from nbf_addon import neural

    path = str(tmp_path / "Plane.latents.exr")
    z = neural.encode_source(small_bake, tiny_model)
    neural.write_latents(path, small_bake, z, tiny_model)
    neural.read_latents(path, small_bake, tiny_model)  # the good file reads
    z = z.copy()
    z[3, 7] = bad
    neural.write_latents(path, small_bake, z, tiny_model)
    with pytest.raises(InputError, match=r"Plane\.latents\.exr .*encode again"):
        neural.read_latents(path, small_bake, tiny_model)
    assert os.path.isfile(path)


# ---------------------------------------------------------------- 1. no session shades another's bake
_OTHER_SESSION = r"""
import os, sys
sys.path[:0] = [{tests!r}, {root!r}]
import conftest, bpy
conftest.extension_module()
bpy.ops.wm.read_factory_settings(use_empty=True)
from test_blender import setup_scene
recv, _ = setup_scene(bpy, size=32, scale=1.7)  # the same object name, other geometry, another size
bpy.context.scene.nbf.cache_dir = "//nbf_cache/"  # the default: a temporary folder while unsaved
assert bpy.ops.nbf.bake_transport() == {{'FINISHED'}}
print("BAKE=" + bpy.path.abspath(recv[0].nbf.bake_file))
"""


def _run_other_session():
    import subprocess
    import sys

    tests = os.path.dirname(os.path.abspath(__file__))
    code = _OTHER_SESSION.format(tests=tests, root=os.path.dirname(tests))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return next(line[5:] for line in done.stdout.splitlines() if line.startswith("BAKE="))


def test_two_unsaved_files_do_not_share_a_cache_folder(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    bpy.context.scene.nbf.cache_dir = "//nbf_cache/"
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'} and bpy.ops.nbf.shade() == {'FINISHED'}
    mine = bpy.path.abspath(recv[0].nbf.bake_file)
    before = pixels(bpy, "NBF_Plane").copy()
    theirs = _run_other_session()  # another Blender, another unsaved file, the same object name
    assert bpy.ops.nbf.shade() == {'FINISHED'}  # this session's own bake, not the other's
    assert "another bake" not in bpy.context.scene.nbf.last_notes
    assert tuple(bpy.data.images["NBF_Plane"].size) == (16, 16)
    assert np.array_equal(pixels(bpy, "NBF_Plane"), before)
    assert os.path.dirname(theirs) != os.path.dirname(mine) and os.path.isfile(mine)
    assert not os.path.exists(os.path.dirname(theirs))  # that session's folder went with it


def test_the_temporary_folders_of_sessions_that_ended_are_removed_at_the_next_start(blender):
    import conftest
    import subprocess
    import sys

    common = conftest.extension_module().operators.common
    root = os.path.dirname(common.session_folder())
    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()
    gone = os.path.join(root, f"session-{ended.pid}-0123abcd")
    os.makedirs(os.path.join(gone, "nbf_cache"))
    open(os.path.join(gone, "nbf_cache", "Plane.nbfbake.npz"), "wb").close()
    kept = common.session_folder()
    os.makedirs(kept, exist_ok=True)
    common.remove_ended_sessions()
    assert not os.path.exists(gone) and os.path.isdir(kept)


def test_a_bake_that_belongs_to_another_bake_is_an_error_in_shade(blender):
    bpy = blender
    setup_scene(bpy)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'} and bpy.ops.nbf.shade() == {'FINISHED'}
    before = pixels(bpy, "NBF_Plane").copy()
    bpy.data.objects["Plane"].nbf.content_hash = "an earlier bake"  # an undone re-bake: the link, not the file
    with pytest.raises(RuntimeError, match="'Plane': its bake file belongs to another bake.*Bake Transport"):
        bpy.ops.nbf.shade()
    assert np.array_equal(pixels(bpy, "NBF_Plane"), before)


# ---------------------------------------------------------------- 3. the step an error names repairs the file
def _damage_inside(path, member=None):
    """Flip bytes inside the file's data, its header left intact: in a bake (an .npz) inside
    `member`'s array, elsewhere near the end of the file."""
    data = bytearray(open(path, "rb").read())
    if member is not None:
        import zipfile

        with zipfile.ZipFile(path) as z:
            info = z.getinfo(member)
        at = info.header_offset + 30 + len(info.filename) + len(info.extra) + 200
    else:
        at = len(data) - 100
    data[at] ^= 0xFF
    data[at + 1] ^= 0x55
    with open(path, "wb") as f:
        f.write(bytes(data))


def test_a_bake_damaged_inside_is_baked_again_by_the_step_its_error_names(blender):
    bpy = blender
    recv, _ = setup_scene(bpy)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'} and bpy.ops.nbf.shade() == {'FINISHED'}
    before = pixels(bpy, "NBF_Plane").copy()
    path = bpy.path.abspath(recv[0].nbf.bake_file)
    _damage_inside(path, "visibility_bits.npy")
    with pytest.raises(RuntimeError, match="cannot read bake .*bake again"):
        bpy.ops.nbf.shade()
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}  # the step the error names
    assert "unchanged" not in bpy.context.scene.nbf.last_report
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert np.array_equal(pixels(bpy, "NBF_Plane"), before)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}  # whole again: unchanged
    assert "unchanged" in bpy.context.scene.nbf.last_report


def test_a_model_or_latent_file_damaged_inside_is_rebuilt_by_the_step_its_error_names(blender):
    pytest.importorskip("torch")
    bpy = blender
    from test_blender import _neural_setup

    recv, _ = _neural_setup(bpy)
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    plane = recv[0]
    model = bpy.path.abspath(plane.nbf.model_file)
    _damage_inside(model)
    with pytest.raises(RuntimeError, match="corrupted.*train again"):
        bpy.ops.nbf.shade()
    assert bpy.ops.nbf.train() == {'FINISHED'}
    assert "unchanged" not in bpy.context.scene.nbf.last_report
    assert bpy.ops.nbf.encode() == {'FINISHED'}
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    _damage_inside(bpy.path.abspath(plane.nbf.latent_file))
    with pytest.raises(RuntimeError, match="encode again"):
        bpy.ops.nbf.shade()
    assert bpy.ops.nbf.encode() == {'FINISHED'}
    assert "unchanged" not in bpy.context.scene.nbf.last_report
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    # and Bake Neural Basis, which runs all the steps, repairs either too
    _damage_inside(model)
    assert bpy.ops.nbf.bake_neural_basis() == {'FINISHED'}
    assert bpy.ops.nbf.shade() == {'FINISHED'}


def test_the_command_line_trains_again_over_a_model_damaged_inside(small_bake, tmp_path):
    pytest.importorskip("torch")
    from nbf_addon import __main__ as cli, neural

    out = str(tmp_path / "model.safetensors")
    config = neural.FitConfig(epochs=1, hidden=16, features=4)
    first = cli._fit(small_bake, "diffuse", None, config, out)
    _damage_inside(out)
    again = cli._fit(small_bake, "diffuse", None, config, out)
    assert neural.SceneModel.load(out).hash == again.hash == first.hash


# ---------------------------------------------------------------- 4. a checkpoint that cannot resume
_CK_CONFIG = dict(epochs=4, batch=16, hidden=16, features=4, checkpoint_every=10, base=False)


def _checkpoint_of_a_cancelled_run(bake, path, source_hash="k"):
    """A checkpoint of a run cancelled after its second epoch."""
    from nbf_addon import neural
    from nbf_addon.errors import Cancelled

    config = neural.FitConfig(**_CK_CONFIG)
    batches = -(-min(bake.n_texels, config.max_rows) // config.batch)
    calls = {"n": 0}

    def cancel_in_the_third_epoch():
        calls["n"] += 1
        return calls["n"] > 2 * batches

    with pytest.raises(Cancelled):
        neural.fit(bake, config=config, checkpoint=path, cancelled=cancel_in_the_third_epoch, source_hash=source_hash)
    assert os.path.isfile(path)


def _rewrite_checkpoint(path, change):
    from safetensors import safe_open
    from safetensors.numpy import save_file

    with safe_open(path, framework="numpy") as f:
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    change(tensors)
    save_file(tensors, path, metadata=meta)


@pytest.mark.parametrize("damage", ["nan", "exploding"])
def test_a_checkpoint_that_is_not_finite_or_diverges_on_resume_is_discarded_and_said(small_bake, tmp_path,
                                                                                     damage, capsys):
    pytest.importorskip("torch")
    from nbf_addon import __main__ as cli, neural

    config = neural.FitConfig(**_CK_CONFIG)
    fresh = neural.fit(small_bake, config=config, source_hash="k")
    out = str(tmp_path / "m.safetensors")
    ck = out + ".checkpoint"
    _checkpoint_of_a_cancelled_run(small_bake, ck)

    def poison(t):
        if damage == "nan":
            t["param0"][0, 0] = np.nan
        else:  # finite, but the loss explodes at the first batch of the resumed run
            for k in [k for k in t if k.startswith("param")]:
                t[k] = (t[k] * np.float32(1e6)).astype(t[k].dtype)

    _rewrite_checkpoint(ck, poison)
    model = neural.fit(small_bake, config=config, checkpoint=ck, source_hash="k")
    assert model.hash == fresh.hash  # trained afresh: what an uninterrupted run gives
    note = neural.checkpoint_note(model.info, "Plane", "diffuse")
    assert note and "discarded" in note and ("not finite" in note if damage == "nan" else "diverged" in note)
    # the command line (the training worker) says so too
    os.unlink(ck)  # the finished run's last checkpoint
    _checkpoint_of_a_cancelled_run(small_bake, ck, neural.source_key(small_bake, "diffuse", None, config))
    _rewrite_checkpoint(ck, poison)
    capsys.readouterr()
    assert cli._fit(small_bake, "diffuse", None, config, out, checkpoint=ck).hash == fresh.hash
    assert "discarded" in capsys.readouterr().err


# ---------------------------------------------------------------- 2. a failed save changes nothing
def _temporaries(folder):
    return sorted(f for f in os.listdir(folder) if f.endswith(".tmp") or f.startswith(".tmp-")) \
        if os.path.isdir(folder) else []


def test_a_failed_save_changes_nothing(blender, tmp_path):
    bpy = blender
    recv, _ = setup_scene(bpy)
    bpy.context.scene.nbf.cache_dir = "//nbf_cache/"  # the default: a temporary folder while unsaved
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'} and bpy.ops.nbf.shade() == {'FINISHED'}
    plane = recv[0]
    temp_bake = plane.nbf.bake_file
    project = tmp_path / "project"
    os.makedirs(project / "scene.blend@")  # where Blender writes the file first: the save fails
    with pytest.raises(RuntimeError):
        bpy.ops.wm.save_as_mainfile(filepath=str(project / "scene.blend"))
    assert not bpy.data.filepath
    assert plane.nbf.bake_file == temp_bake  # the link is as it was
    assert bpy.ops.nbf.shade() == {'FINISHED'}
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'} and "unchanged" in bpy.context.scene.nbf.last_report
    cache = project / "nbf_cache"
    assert _temporaries(cache) == [] and (not cache.exists() or os.listdir(cache) == [])
    os.rmdir(project / "scene.blend@")  # the next save succeeds and brings the files
    bpy.ops.wm.save_as_mainfile(filepath=str(project / "scene.blend"))
    assert plane.nbf.bake_file == "//nbf_cache/Plane.nbfbake.npz" and (cache / "Plane.nbfbake.npz").is_file()
    assert _temporaries(cache) == []


def test_a_copy_that_fails_during_a_save_leaves_no_temporary_and_keeps_the_link(blender, tmp_path, monkeypatch):
    import conftest

    bpy = blender
    common = conftest.extension_module().operators.common
    recv, _ = setup_scene(bpy)
    bpy.context.scene.nbf.cache_dir = "//nbf_cache/"
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    temp_bake = recv[0].nbf.bake_file

    def full_disk(src, dst, *a, **k):
        with open(dst, "wb") as f:
            f.write(b"half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(common.shutil, "copy2", full_disk)
    project = tmp_path / "project"
    os.makedirs(project)
    bpy.ops.wm.save_as_mainfile(filepath=str(project / "scene.blend"))  # the .blend itself is written
    assert _temporaries(project / "nbf_cache") == []
    assert recv[0].nbf.bake_file == temp_bake and os.path.isfile(temp_bake)
    assert bpy.ops.nbf.shade() == {'FINISHED'}


def test_temporary_files_of_a_killed_writer_are_removed_by_the_next_run(small_bake, tmp_path):
    pytest.importorskip("torch")
    import subprocess
    import sys

    from nbf_addon import __main__ as cli, neural

    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()
    killed = tmp_path / f".tmp-{ended.pid}-k2j4h1.checkpoint"  # a worker killed while it wrote
    killed.write_bytes(b"half a checkpoint")
    running = tmp_path / f".tmp-{os.getpid()}-a8d9s0.safetensors"  # a write that runs now
    running.write_bytes(b"being written")
    cli._fit(small_bake, "diffuse", None, neural.FitConfig(epochs=1, hidden=16, features=4),
             str(tmp_path / "m.safetensors"))
    assert not killed.exists() and running.exists()


# ---------------------------------------------------------------- 6. clear messages
def test_a_full_disk_while_training_says_so_and_replaces_nothing(small_bake, tiny_model, tmp_path, monkeypatch):
    import safetensors.numpy
    import safetensors.torch
    from safetensors import SafetensorError

    from nbf_addon import neural

    path = str(tmp_path / "m.safetensors")
    tiny_model.save(path)
    before = open(path, "rb").read()

    def full_disk(tensors, filename, metadata=None):
        with open(filename, "wb") as f:
            f.write(b"half")
        raise SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)")

    monkeypatch.setattr(safetensors.numpy, "save_file", full_disk)
    monkeypatch.setattr(safetensors.torch, "save_file", full_disk)
    with pytest.raises(InputError, match=r"cannot write m\.safetensors: the disk is full.*nothing was replaced"):
        tiny_model.save(path)
    assert open(path, "rb").read() == before
    with pytest.raises(InputError, match=r"cannot write m\.safetensors\.checkpoint: the disk is full"):
        neural.fit(small_bake, config=neural.FitConfig(epochs=1, hidden=16, features=4), checkpoint=path + ".checkpoint")
    assert sorted(os.listdir(tmp_path)) == ["m.safetensors"]


def test_a_failed_bake_write_is_one_line_with_no_traceback_after_it(small_bake, tmp_path, monkeypatch):
    import gc
    import sys

    path = str(tmp_path / "Plane.nbfbake.npz")
    small_bake.save(path)
    before = open(path, "rb").read()
    real = np.lib.format.write_array

    def full_disk(fp, array, *a, **k):
        if array.size > 100:  # the large arrays: the disk fills up
            fp.write(b"\0" * 64)
            raise OSError(28, "No space left on device")
        return real(fp, array, *a, **k)

    unraisable = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    monkeypatch.setattr(np.lib.format, "write_array", full_disk)
    with pytest.raises(InputError, match=r"cannot write Plane\.nbfbake\.npz: the disk is full"):
        small_bake.save(path)
    gc.collect()
    assert unraisable == []  # before: ZipFile.__del__'s traceback on stderr
    assert open(path, "rb").read() == before and os.listdir(tmp_path) == ["Plane.nbfbake.npz"]


def test_a_read_only_file_system_is_said_as_such(tmp_path, monkeypatch):
    import errno
    import tempfile

    from nbf_addon import __main__ as cli, io

    def read_only(*a, **k):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(os, "access", lambda *a, **k: False)  # what os.access says there
    monkeypatch.setattr(tempfile, "mkstemp", read_only)
    with pytest.raises(InputError, match="read-only file system"):
        cli._output_folder(str(tmp_path))
    with pytest.raises(InputError, match="read-only file system"):
        with io.atomic_path(str(tmp_path / "x.exr")):
            pass


def test_a_killed_training_worker_says_it_was_killed_and_keeps_its_checkpoint(blender, tmp_path):
    pytest.importorskip("torch")
    import time

    import conftest

    from nbf_addon import neural

    bpy = blender
    recv, _ = setup_scene(bpy, size=16, n=16)
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    ops = conftest.extension_module().operators
    out = str(tmp_path / "m.safetensors")
    worker = ops.neural.Worker(bpy.path.abspath(recv[0].nbf.bake_file), "diffuse", None, out,
                               neural.FitConfig(epochs=400, checkpoint_every=1))
    end = time.monotonic() + 120
    while not os.path.isfile(out + ".checkpoint"):  # its first checkpoint is written
        assert time.monotonic() < end and worker.running, worker.stderr
        time.sleep(0.05)
    worker.proc.kill()  # SIGKILL: what the system's out-of-memory killer sends
    with pytest.raises(ops.neural.InputError, match="was killed.*checkpoint is kept"):
        worker.finished()
    assert os.path.isfile(out + ".checkpoint")


def test_settings_past_their_bounds_are_refused_with_a_word_not_clamped(blender):
    bpy = blender
    setup_scene(bpy)
    sc = bpy.context.scene
    assert bpy.ops.nbf.bake_transport() == {'FINISHED'}
    sc.nbf.texture_size = 5000
    assert sc.nbf.texture_size == 5000  # kept as typed, so that it can be refused by name
    with pytest.raises(RuntimeError, match="Texture Size 5000: use 8 to 4096"):
        bpy.ops.nbf.bake_transport()
    sc.nbf.texture_size = 16
    sc.nbf.direction_res = 512
    with pytest.raises(RuntimeError, match="Direction Resolution 512: use a multiple of 4 from 8 to 256"):
        bpy.ops.nbf.bake_transport()
    sc.nbf.direction_res = 8
    sc.nbf.method = 'PCA'
    sc.nbf.budget = 5000
    with pytest.raises(RuntimeError, match="Budget 5000: use 1 to 4096"):
        bpy.ops.nbf.shade()
    sc.nbf.budget = 48
    sc.nbf.train_epochs = 0
    with pytest.raises(RuntimeError, match="Training Epochs 0: use 1 to 10000"):
        bpy.ops.nbf.train()
    sc.nbf.train_epochs = 3
    sc.nbf.glossy_core = 300
    with pytest.raises(RuntimeError, match="Lobe Core 300: use 0 to 256"):
        bpy.ops.nbf.train()
    sc.nbf.method = 'NEURAL'
    sc.nbf.sun_core = 300
    with pytest.raises(RuntimeError, match="Sun Core 300: use 0 to 256"):
        bpy.ops.nbf.shade()
