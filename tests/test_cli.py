"""The command line: python -m nbf_addon."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(*args):
    return subprocess.run([sys.executable, "-m", "nbf_addon", *args], cwd=ROOT, capture_output=True, text=True)


@pytest.mark.parametrize("cmd", ["bake", "shade", "demo", "bench", "train", "pretrain", "pretrain-rotation", "encode"])
def test_every_command_has_help(cmd):
    r = run(cmd, "--help")
    assert r.returncode == 0 and "usage" in r.stdout


def test_demo_writes_shaded_exr_png_and_summary(tmp_path):
    r = run("demo", "--texture-size", "16", "--direction-res", "16", "--epochs", "3", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["method"] == "NEURAL" and summary["bake"]["covered_texels"] == 256
    assert summary["steps"] == ["bake", "train", "encode", "shade"]
    assert summary["errors"]["rel_rmse_neural_vs_reference"] < 0.05
    assert (tmp_path / "Plane.latents.exr").exists() and (tmp_path / "model.safetensors").exists()
    assert (tmp_path / "shaded.exr").stat().st_size > 0 and (tmp_path / "shaded.png").read_bytes()[:4] == b"\x89PNG"
    assert "train" not in summary["skipped"]
    r = run("demo", "--texture-size", "16", "--direction-res", "16", "--epochs", "3", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr  # again: the unchanged model is reused, and the summary says so
    assert "reused" in json.loads((tmp_path / "summary.json").read_text())["skipped"]["train"]


def test_bake_then_shade(tmp_path):
    r = run("bake", "--texture-size", "8", "--direction-res", "8", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    for method in ("REFERENCE", "PCA"):
        r = run("shade", str(tmp_path / "Plane.nbfbake.npz"), "--env", "forest", "--rotation", "0.3", "0.2", "1",
                "--method", method, "--budget", "16", "--out", str(tmp_path))
        assert r.returncode == 0, r.stderr
        assert (tmp_path / "Plane_shaded.exr").exists() and method in r.stdout
        # a budget passed to every method in a loop: REFERENCE has none, and says it ignores it
        assert ("ignores it" in r.stderr) == (method == "REFERENCE"), r.stderr


@pytest.mark.parametrize("args, message", [
    (["shade", "missing.nbfbake.npz"], "run Bake Transport first"),
    (["demo", "--env", "/nonexistent/env.exr", "--texture-size", "8", "--direction-res", "8"], "not found"),
    (["demo", "--direction-res", "10", "--texture-size", "8"], "multiple of 4"),
    (["bake", "--scene", "elsewhere"], "unknown scene"),
    (["encode", "missing.nbfbake.npz", "--model", "missing.safetensors"], "run Bake Transport first"),
    (["train", "missing.nbfbake.npz"], "run Bake Transport first"),
    (["shade", "BAKE", "--method", "NEURAL"], "needs --model"),
    (["shade", "BAKE", "--method", "NEURAL", "--model", "BAKE"], "cannot read neural model"),
    (["train", "BAKE", "--kind", "glossy"], "has no glossy texels"),
    (["train", "BAKE", "--kind", "glossy", "--glossy-core", "-1"], "--glossy-core -1: use 0 to 256"),
    (["pretrain", "--n", "24"], "must be 16, 32, 64 or 128"),
    (["pretrain-rotation", "--steps", "0"], "at least one step"),
    (["shade", "BAKE", "--light-rotation", "network"], "use it with --method NEURAL"),
    (["shade", "BAKE", "--env", "sky.hdr"], "only OpenEXR environments"),
    (["shade", "BAKE", "--env", "/etc/hostname"], "not an OpenEXR file (.exr)"),
    (["bake", "--texture-size", "0"], "--texture-size 0: use 8 to 4096"),
    (["bake", "--texture-size", "8", "--direction-res", "4"], "--direction-res 4: use a multiple of 4 from 8 to 256"),
    (["bake", "--threads", "0"], "--threads 0: use 1 or more"),
    (["demo", "--epochs", "0"], "--epochs 0: use 1 to 10000"),
    (["demo", "--rotation", "nan", "0", "0"], "--rotation nan 0.0 0.0: give three finite angles"),
    (["train", "BAKE", "--epochs", "-3"], "--epochs -3: use 1 to 10000"),
    (["train", "BAKE", "--config", "[1]"], "a JSON object of FitConfig fields, not list"),
    (["train", "BAKE", "--config", '{"epochs": "x"}'], '--config: epochs "x" should be a whole number, like 120'),
    (["train", "BAKE", "--config", '{"epoch": 3}'], "--config: no fit setting named epoch"),
    (["train", "BAKE", "--config", '{"batch": 0}'], "--config: batch 0: use 1 or more"),
    (["train", "BAKE", "--camera", "0", "-5", "3"], "--camera sets the view of glossy texels"),
    (["pretrain", "--maps", "0"], "--maps 0: use 1 or more"),
    (["pretrain", "--steps", "0", "--batch", "0"], "--steps 0, --batch 0: use 1 or more"),
    (["shade", "BAKE", "--method", "PCA", "--sun-core", "3"], "--sun-core sets NEURAL's shading"),
    (["shade", "BAKE", "--method", "SG", "--model", "m.safetensors", "--latents", "z.exr"],
     "--model, --latents set NEURAL's shading"),
    (["shade", "BAKE", "--method", "PCA", "--budget", "5000"], "--budget 5000: use 1 to 4096"),
    (["shade", "BAKE", "--rotation", "inf", "0", "0"], "--rotation inf 0.0 0.0: give three finite angles"),
    # before any work: the bake is not read
    (["shade", "missing.nbfbake.npz", "--method", "SH", "--light-rotation", "network"], "use it with --method NEURAL"),
    (["pretrain-transport", "--epochs", "20000"], "--epochs 20000: use 1 to 10000"),
    (["pretrain-transport", "--epochs", "1"], "is a folder: give a file name (.safetensors)"),
    # usage mistakes are bad input too: one line, not argparse's usage block
    (["shade", "BAKE", "--bogus"], "nbf: unrecognized arguments: --bogus"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
    (["encode", "BAKE"], "nbf: encode: the following arguments are required: --model"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, args, message):
    if "BAKE" in args:
        assert run("bake", "--texture-size", "8", "--direction-res", "8", "--out", str(tmp_path)).returncode == 0
        args = [str(tmp_path / "Plane.nbfbake.npz") if a == "BAKE" else a for a in args]
    if args[0] == "train" and "--kind" in args:
        args = args + ["--camera", "0", "-5", "3"]
    out = {"encode": ["--out", str(tmp_path / "z.exr")], "pretrain": ["--out", str(tmp_path / "m.safetensors")],
           "pretrain-rotation": ["--out", str(tmp_path / "r.safetensors")],
           "train": ["--out", str(tmp_path / "m.safetensors")]}.get(args[0], ["--out", str(tmp_path)])
    r = run(*args, *out)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in r.stderr


def test_haar_on_a_bake_it_cannot_take_is_refused_before_the_environment_is_read(tmp_path):
    assert run("bake", "--texture-size", "8", "--direction-res", "12", "--out", str(tmp_path)).returncode == 0
    r = run("shade", str(tmp_path / "Plane.nbfbake.npz"), "--method", "HAAR_TPI", "--env", str(tmp_path / "no.exr"),
            "--out", str(tmp_path))
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "need a power-of-two direction_res" in lines[0], r.stderr
    assert "the bake has 12" in lines[0] and not list(tmp_path.glob("*_shaded.*"))


def test_a_truncated_environment_prints_one_line_and_nothing_on_stdout(tmp_path):
    """OpenEXR's binding prints a warning to stdout as it fails on a truncated file."""
    from nbf_addon import io

    io.write_exr(str(tmp_path / "sky.exr"), np.ones((64, 128, 4), np.float32))
    data = (tmp_path / "sky.exr").read_bytes()
    (tmp_path / "cut.exr").write_bytes(data[:len(data) * 2 // 3])
    assert run("bake", "--texture-size", "8", "--direction-res", "8", "--out", str(tmp_path)).returncode == 0
    r = run("shade", str(tmp_path / "Plane.nbfbake.npz"), "--env", str(tmp_path / "cut.exr"), "--out", str(tmp_path))
    assert r.returncode == 2 and r.stdout == "", r.stdout
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "cut.exr" in lines[0], r.stderr


def test_pretrain_rotation_leaves_a_training_hdri_out_to_validate_on(tmp_path):
    out = str(tmp_path / "r.safetensors")
    r = run("pretrain-rotation", "--steps", "1", "--json", "--validate-on", "forest", "--out", out)
    assert r.returncode == 0, r.stderr
    done = json.loads(r.stdout.splitlines()[-1])
    assert done["done"] and done["steps"] == 1 and np.isfinite(done["held_out_start"])
    from nbf_addon import lightcode

    info = lightcode.RotationModel.load(out).info
    assert info["validation_hdris"] == ["forest"] and "forest" not in info["hdris"] and len(info["hdris"]) == 4


def test_pretrain_streams_json_progress_and_resumes(tmp_path):
    out = str(tmp_path / "m.safetensors")
    args = ["pretrain", "--n", "16", "--steps", "100", "--batch", "4", "--lights", "4", "--maps", "8", "--json",
            "--out", out]
    r = run(*args)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(line) for line in r.stdout.splitlines()]
    assert [d["step"] for d in lines[:-1]] == [50, 100] and lines[-1]["done"]
    r = run(*args[:4], "200", *args[5:])  # 200 steps: resumes at 100
    lines = [json.loads(line) for line in r.stdout.splitlines()]
    assert r.returncode == 0 and [d["step"] for d in lines[:-1]] == [150, 200]


def test_train_encode_shade_neural(tmp_path):
    assert run("bake", "--texture-size", "16", "--direction-res", "16", "--out", str(tmp_path)).returncode == 0
    bake, model, latents = str(tmp_path / "Plane.nbfbake.npz"), str(tmp_path / "m.safetensors"), str(tmp_path / "z.exr")
    r = run("train", bake, "--epochs", "4", "--json", "--out", model)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(line) for line in r.stdout.splitlines()]
    assert [d["epoch"] for d in lines[:-1]] == [1, 2, 3, 4] and lines[-1]["done"]
    assert not os.path.exists(model + ".checkpoint")
    r = run("train", bake, "--epochs", "4", "--json", "--out", model)  # unchanged: nothing is trained
    assert r.returncode == 0 and json.loads(r.stdout.splitlines()[0])["skipped"]
    r = run("encode", bake, "--model", model, "--out", latents)
    assert r.returncode == 0, r.stderr
    r = run("shade", bake, "--method", "NEURAL", "--model", model, "--latents", latents, "--rotation", "0.3", "-1.1",
            "2.0", "--out", str(tmp_path))
    assert r.returncode == 0 and "NEURAL" in r.stdout, r.stderr
    from nbf_addon import envmap

    exact = envmap.read_exr(str(tmp_path / "Plane_shaded.exr"))
    r = run("shade", bake, "--method", "NEURAL", "--model", model, "--latents", latents, "--light-rotation",
            "network", "--rotation", "0.3", "-1.1", "2.0", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    via_r = envmap.read_exr(str(tmp_path / "Plane_shaded.exr"))
    assert not np.array_equal(via_r, exact)  # the light latent through R: another light, near the exact one
    assert np.sqrt(np.mean((via_r - exact) ** 2) / np.mean(exact ** 2)) < 0.05
    r = run("shade", bake, "--method", "NEURAL", "--model", model, "--latents", latents, "--sun-visibility",
            "decoded", "--rotation", "0.3", "-1.1", "2.0", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr  # the sun's visibility read off the latent: near the bits' result
    decoded = envmap.read_exr(str(tmp_path / "Plane_shaded.exr"))
    assert np.sqrt(np.mean((decoded - exact) ** 2) / np.mean(exact ** 2)) < 0.05
    r = run("shade", bake, "--method", "REFERENCE", "--rotation", "0.3", "-1.1", "2.0", "--out", str(tmp_path))
    reference = envmap.read_exr(str(tmp_path / "Plane_shaded.exr"))
    r = run("shade", bake, "--method", "NEURAL", "--model", model, "--latents", latents, "--sun-core", "256",
            "--rotation", "0.3", "-1.1", "2.0", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr  # every one of the 16^2 directions exact: REFERENCE's texture
    np.testing.assert_allclose(envmap.read_exr(str(tmp_path / "Plane_shaded.exr")), reference, rtol=1e-3, atol=1e-5)
    r = run("shade", bake, "--method", "NEURAL", "--model", model, "--sun-core", "-1", "--out", str(tmp_path))
    assert r.returncode == 2 and "--sun-core -1" in r.stderr


def test_train_refuses_a_checkpoint_that_is_another_file_before_any_work(tmp_path):
    """The fit writes its checkpoint and deletes it once the model is saved: a --checkpoint naming
    the bake, the model, a file of the user's or a folder would lose that file."""
    assert run("bake", "--texture-size", "8", "--direction-res", "8", "--out", str(tmp_path)).returncode == 0
    bake, model = tmp_path / "Plane.nbfbake.npz", tmp_path / "m.safetensors"
    mine = tmp_path / "notes.txt"
    mine.write_text("mine")
    (tmp_path / "folder").mkdir()
    baked = bake.read_bytes()
    for checkpoint, message in ((bake, "is the bake"), (model, "is --out"), (mine, "is not a training checkpoint"),
                                (tmp_path / "folder", "is a folder")):
        r = run("train", str(bake), "--epochs", "1", "--out", str(model), "--checkpoint", str(checkpoint))
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and message in lines[0], r.stderr
    assert bake.read_bytes() == baked and mine.read_text() == "mine" and not model.exists()
    # a checkpoint of its own, left by a cancelled run, is resumed and then removed
    checkpoint = tmp_path / "fit.ckpt"
    r = run("train", str(bake), "--epochs", "2", "--out", str(model), "--checkpoint", str(checkpoint),
            "--cancel-file", str(mine))  # cancelled at once: the cancel file exists
    assert checkpoint.exists(), r.stderr
    r = run("train", str(bake), "--epochs", "2", "--out", str(model), "--checkpoint", str(checkpoint))
    assert r.returncode == 0 and model.exists() and not checkpoint.exists(), r.stderr
    # the default, MODEL.checkpoint, is the run's own name: a broken file there is started afresh
    model.unlink()
    (tmp_path / "m.safetensors.checkpoint").write_text("truncated")
    r = run("train", str(bake), "--epochs", "1", "--out", str(model))
    assert r.returncode == 0 and model.exists() and not (tmp_path / "m.safetensors.checkpoint").exists(), r.stderr


def test_shade_writes_its_exr_and_png_together_or_neither(tmp_path, monkeypatch):
    assert run("bake", "--texture-size", "8", "--direction-res", "8", "--out", str(tmp_path)).returncode == 0
    bake = str(tmp_path / "Plane.nbfbake.npz")
    (tmp_path / "Plane_shaded.png").mkdir()  # a folder in the way of one of them: refused before the shade
    r = run("shade", bake, "--out", str(tmp_path))
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Plane_shaded.png is a folder" in lines[0], r.stderr
    assert not (tmp_path / "Plane_shaded.exr").exists()
    (tmp_path / "Plane_shaded.png").rmdir()
    assert run("shade", bake, "--out", str(tmp_path)).returncode == 0
    before = {p.name: p.read_bytes() for p in tmp_path.glob("Plane_shaded.*")}
    assert sorted(before) == ["Plane_shaded.exr", "Plane_shaded.png"]
    # the second of the two failing to write: the first keeps its earlier file too
    from nbf_addon import __main__ as cli, io
    from nbf_addon.bake import BakeResult
    from nbf_addon.errors import InputError

    import builtins

    real_open = builtins.open

    def full_disk(file, mode="r", *args, **kwargs):  # the PNG's temporary file cannot be written
        if str(file).endswith(".png") and "w" in mode:
            raise OSError(28, "No space left on device")
        return real_open(file, mode, *args, **kwargs)

    loaded = BakeResult.load(bake)
    monkeypatch.setattr(builtins, "open", full_disk)
    with pytest.raises(InputError, match=r"cannot write Plane_shaded.png: the disk is full \(No space left"):
        cli.write_outputs(str(tmp_path), "Plane_shaded", loaded, np.ones((loaded.n_texels, 3), np.float32))
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in tmp_path.glob("Plane_shaded.*")} == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


@pytest.mark.parametrize("name", ["../escaped", "Rock/Top", "a\\b", "L" * 255, "a/" + "é" * 126])
def test_shade_writes_inside_out_whatever_the_object_s_name_holds(tmp_path, name):
    """Blender allows '/' and '\\' in object names, and a bake keeps the object's name."""
    from nbf_addon.bake import BakeResult

    assert run("bake", "--texture-size", "8", "--direction-res", "8", "--out", str(tmp_path)).returncode == 0
    bake = BakeResult.load(str(tmp_path / "Plane.nbfbake.npz"))
    bake.object_name = name
    bake.save(str(tmp_path / "named.nbfbake.npz"))
    out = tmp_path / "deep" / "out"
    r = run("shade", str(tmp_path / "named.nbfbake.npz"), "--out", str(out))
    assert r.returncode == 0, r.stderr
    written = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*_shaded.*"))
    assert len(written) == 2 and all(w.startswith("deep/out/") and w.count("/") == 2 for w in written), written


def test_neural_files_that_do_not_belong_are_refused_by_the_command_line(tmp_path):
    assert run("bake", "--texture-size", "16", "--direction-res", "16", "--out", str(tmp_path)).returncode == 0
    bake = str(tmp_path / "Plane.nbfbake.npz")
    m1, m2, z = str(tmp_path / "m1.safetensors"), str(tmp_path / "m2.safetensors"), str(tmp_path / "z.exr")
    assert run("train", bake, "--epochs", "2", "--out", m1).returncode == 0
    assert run("train", bake, "--epochs", "3", "--out", m2).returncode == 0
    assert run("encode", bake, "--model", m1, "--out", z).returncode == 0
    cases = [(["--model", m2, "--latents", z], "encoded by another model")]
    truncated = str(tmp_path / "t.exr")
    with open(z, "rb") as f, open(truncated, "wb") as g:
        g.write(f.read()[:200])
    cases.append((["--model", m1, "--latents", truncated], "cannot read"))
    other = tmp_path / "other"
    assert run("bake", "--texture-size", "16", "--direction-res", "16", "--threads", "1", "--out", str(other)).returncode == 0
    r = run("shade", str(other / "Plane.nbfbake.npz"), "--method", "NEURAL", "--model", m1, "--out", str(tmp_path))
    # the same scene baked again is the same transport: the model still fits it
    assert r.returncode == 0, r.stderr
    r = run("bake", "--texture-size", "24", "--direction-res", "16", "--out", str(other))
    r = run("shade", str(other / "Plane.nbfbake.npz"), "--method", "NEURAL", "--model", m1, "--out", str(tmp_path))
    assert r.returncode == 2 and "trained on another bake" in r.stderr, r.stderr
    # nor does encode write latents of a bake the model was not fitted to (another texture size,
    # another direction resolution)
    assert run("bake", "--texture-size", "16", "--direction-res", "8", "--out", str(tmp_path / "n8")).returncode == 0
    for other_bake in (str(other / "Plane.nbfbake.npz"), str(tmp_path / "n8" / "Plane.nbfbake.npz")):
        r = run("encode", other_bake, "--model", m1, "--out", str(tmp_path / "other.exr"))
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and "trained on another bake" in lines[0], r.stderr
        assert not os.path.exists(tmp_path / "other.exr")
    for args, message in cases:
        r = run("shade", bake, "--method", "NEURAL", *args, "--out", str(tmp_path))
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and message in lines[0], r.stderr


def test_an_unwritable_output_folder_is_a_one_line_error(tmp_path):
    blocker = tmp_path / "a-file"  # a file where a folder should be: unwritable even for root
    blocker.write_text("")
    r = run("bake", "--texture-size", "8", "--direction-res", "8", "--out", str(blocker / "sub"))
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "cannot write" in lines[0], r.stderr


@pytest.mark.parametrize("args", [
    ["train", "BAKE", "--epochs", "1", "--out", "BLOCKED/m.safetensors"],
    ["pretrain", "--steps", "1", "--out", "BLOCKED/m.safetensors"],
    ["pretrain-rotation", "--steps", "1", "--out", "BLOCKED/r.safetensors"],
    ["shade", "BAKE", "--out", "BLOCKED"],
    ["encode", "BAKE", "--model", "missing.safetensors", "--out", "BLOCKED/z.exr"],
    ["bench", "--quick", "--out", "BLOCKED"],
])
def test_every_command_checks_its_output_before_any_work(tmp_path, args):
    """A folder that cannot be made fails at once, with nothing trained, baked or benchmarked."""
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    if "BAKE" in args:
        assert run("bake", "--texture-size", "8", "--direction-res", "8", "--out", str(tmp_path)).returncode == 0
    args = [str(tmp_path / "Plane.nbfbake.npz") if a == "BAKE" else a.replace("BLOCKED", str(blocker / "sub"))
            for a in args]
    r = run(*args)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and f"cannot write to {blocker / 'sub'}" in lines[0], r.stderr
    assert not any(p.suffix in (".safetensors", ".exr", ".json") for p in tmp_path.rglob("*")), list(tmp_path.rglob("*"))


@pytest.mark.parametrize("out, message", [("z.png", "this writes .exr files"), ("DIR/", "is a folder")])
def test_encode_refuses_an_output_that_is_not_an_exr_file(tmp_path, out, message):
    assert run("bake", "--texture-size", "8", "--direction-res", "8", "--out", str(tmp_path)).returncode == 0
    r = run("encode", str(tmp_path / "Plane.nbfbake.npz"), "--model", "missing.safetensors",
            "--out", out.replace("DIR", str(tmp_path)) if "DIR" in out else str(tmp_path / out))
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and message in lines[0], r.stderr


def test_a_truncated_environment_exr_is_a_one_line_error(tmp_path):
    from nbf_addon import envmap

    assert run("bake", "--texture-size", "8", "--direction-res", "8", "--out", str(tmp_path)).returncode == 0
    broken = tmp_path / "sky.exr"
    broken.write_bytes(open(envmap.bundled_hdri("forest"), "rb").read()[:4096])
    r = run("shade", str(tmp_path / "Plane.nbfbake.npz"), "--env", str(broken), "--out", str(tmp_path))
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "cannot read sky.exr as OpenEXR" in lines[0], r.stderr


def test_shade_traces_a_sun_and_cells_sends_it_through_the_map(tmp_path):
    """At 8^2 directions a cell is 25 degrees wide: the traced sun shades as a 32^2 bake does, the
    cells do not."""
    from nbf_addon import envmap, io, scenes

    sky = scenes.sun_sky(256)
    env = str(tmp_path / "sun.exr")
    io.write_exr(env, np.concatenate([sky, np.ones(sky.shape[:2] + (1,), np.float32)], axis=2))
    shaded = {}
    for n in (8, 32):
        out = tmp_path / str(n)
        assert run("bake", "--texture-size", "16", "--direction-res", str(n), "--out", str(out)).returncode == 0
        for mode in ("traced", "cells"):
            r = run("shade", str(out / "Plane.nbfbake.npz"), "--env", env, "--sun-shadows", mode,
                    "--out", str(out / mode))
            assert r.returncode == 0, r.stderr
            assert ("sun traced: 1 compact light" in r.stdout) == (mode == "traced")
            shaded[n, mode] = envmap.read_exr(str(out / mode / "Plane_shaded.exr"))

    def rel(a, b):
        return float(np.sqrt(np.mean((a - b) ** 2) / np.mean(b ** 2)))

    truth = shaded[32, "traced"]
    assert rel(shaded[8, "traced"], truth) < 0.5 * rel(shaded[8, "cells"], truth)
    # the rest of the sky through 8^2 cells: within 5% in the mean (4% in blue measured)
    assert np.allclose(shaded[8, "traced"].mean(axis=(0, 1)), truth.mean(axis=(0, 1)), rtol=0.05)
