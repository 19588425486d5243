"""The command line: python -m nbf_addon."""
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(*args):
    return subprocess.run([sys.executable, "-m", "nbf_addon", *args], cwd=ROOT, capture_output=True, text=True)


@pytest.mark.parametrize("cmd", ["bake", "shade", "demo", "bench", "train", "encode"])
def test_every_command_has_help(cmd):
    r = run(cmd, "--help")
    assert r.returncode == 0 and "usage" in r.stdout


def test_demo_writes_shaded_exr_png_and_summary(tmp_path):
    r = run("demo", "--texture-size", "16", "--direction-res", "8", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["method"] == "REFERENCE" and summary["bake"]["covered_texels"] == 256
    assert (tmp_path / "shaded.exr").stat().st_size > 0 and (tmp_path / "shaded.png").read_bytes()[:4] == b"\x89PNG"


def test_bake_then_shade(tmp_path):
    r = run("bake", "--texture-size", "8", "--direction-res", "8", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    for method in ("REFERENCE", "PCA"):
        r = run("shade", str(tmp_path / "Plane.nbfbake.npz"), "--env", "forest", "--rotation", "0.3", "0.2", "1",
                "--method", method, "--budget", "16", "--out", str(tmp_path))
        assert r.returncode == 0, r.stderr
        assert (tmp_path / "Plane_shaded.exr").exists() and method in r.stdout


@pytest.mark.parametrize("args, message", [
    (["shade", "missing.nbfbake.npz"], "run Bake Transport first"),
    (["demo", "--env", "/nonexistent/env.exr", "--texture-size", "8", "--direction-res", "8"], "not found"),
    (["demo", "--direction-res", "10", "--texture-size", "8"], "multiple of 4"),
    (["bake", "--scene", "elsewhere"], "unknown scene"),
    (["encode"], "not in this version yet"),
    (["train", "--n", "24"], "must be 16, 32, 64 or 128"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, args, message):
    out = {"encode": [], "train": ["--out", str(tmp_path / "m.safetensors")]}.get(args[0], ["--out", str(tmp_path)])
    r = run(*args, *out)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in r.stderr


def test_train_streams_json_progress_and_resumes(tmp_path):
    out = str(tmp_path / "m.safetensors")
    args = ["train", "--n", "16", "--steps", "100", "--batch", "4", "--lights", "4", "--maps", "8", "--json",
            "--out", out]
    r = run(*args)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(line) for line in r.stdout.splitlines()]
    assert [d["step"] for d in lines[:-1]] == [50, 100] and lines[-1]["done"]
    r = run(*args[:4], "200", *args[5:])  # 200 steps: resumes at 100
    lines = [json.loads(line) for line in r.stdout.splitlines()]
    assert r.returncode == 0 and [d["step"] for d in lines[:-1]] == [150, 200]
