"""The benchmark's quick mode produces a complete report (figures are not asserted: speed is not a test)."""
import json

import pytest

from nbf_addon import bench


def test_quick_core_benchmark_writes_report(tmp_path, capsys):
    report = bench.run_core(quick=True)
    # each stage says where the run is, on stderr, as it goes
    err = capsys.readouterr().err.splitlines()
    for name in ("bake", "relight", "methods", "live rotation", "equal error", "camera move"):
        assert f"bench: {name} ..." in err and any(e.startswith(f"bench: {name}: ") and e.endswith(" s") for e in err)
    bench.write(report, str(tmp_path))
    data = json.loads((tmp_path / "report.json").read_text())
    assert {r["scene"] for r in data["bake"]} == {"default", "cluttered"}
    assert {r["threads"] for r in data["bake"]} == {1, 2}
    for r in data["bake"]:
        assert r["rays"] > 0 and r["seconds"] > 0 and r["backend"] == "embreex"
    assert [r["texture_size"] for r in data["relight"]] == [64, 128]
    assert all(r["relight_ms"] > 0 for r in data["relight"])
    md = (tmp_path / "report.md").read_text()
    assert "REFERENCE relight" in md and "cluttered" in md
    keys = {"scene", "env", "method", "floats_per_texel", "relight_ms", "precompute_s", "rel_rmse", "dssim", "flip"}
    assert data["methods"] and all(keys <= set(r) for r in data["methods"])
    assert {r["method"] for r in data["methods"]} == {"REFERENCE", "SH", "HAAR", "HAAR_TPI", "PCA", "SG", "NEURAL"}
    # Haar as a triple product on the glossy rows, where V and the BRDF slice are kept apart
    assert {r["scene"] for r in data["methods"] if r["method"] == "HAAR_TPI"} == {
        r["scene"] for r in data["methods"] if "glossy" in r["scene"]}
    glossy = [r for r in data["equal_error"] if "glossy" in r["scene"]]
    assert glossy and all(r["haar_tpi"] and "speedup_vs_haar_tpi" in r for r in glossy)
    assert "HAAR_TPI floats at that error" in md
    # the latent; glossy texels add their lobe core's 32 visibility bits; both are measured with
    # their sun core (every direction's visibility bit, REFERENCE's storage), with a sun core read
    # off the latent (no more storage) and without one
    bits = {r["floats_per_texel"] for r in data["methods"] if r["method"] == "REFERENCE"}
    assert len(bits) == 1
    bits = bits.pop()
    neural = {(r["floats_per_texel"] - ("glossy" in r["scene"]), "glossy" in r["scene"], r["variant"])
              for r in data["methods"] if r["method"] == "NEURAL"}
    assert neural == {(f, g, v) for g in (False, True)
                      for f, v in ((192 + bits, "sun core"), (192, "sun core decoded"), (192, "no sun core"))}
    assert all(r["variant"] == "" for r in data["methods"] if r["method"] != "NEURAL")
    assert "| NEURAL (sun core decoded) | 193 |" in md
    assert all("neural_shade_ms" in r and r["texture_ms"] > 0 for r in data["live"]) and "NEURAL total ms" in md
    assert {r["env"] for r in data["methods"]} == {"sunrise", "sunset", "night"}
    for name in ("pareto.png", "grid.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"


def test_view_change_pieces_times_each_piece():
    pytest.importorskip("torch")
    pieces = bench.view_change_pieces(16, 8)
    assert set(pieces) == {"ggx_rows_ms", "rows_with_cores_ms", "projection_ms", "mlp_ms", "core_terms_ms"}
    assert all(v > 0 for v in pieces.values())
