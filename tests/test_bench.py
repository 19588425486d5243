"""The benchmark's quick mode produces a complete report (figures are not asserted: speed is not a test)."""
import json

from nbf_addon import bench


def test_quick_core_benchmark_writes_report(tmp_path):
    report = bench.run_core(quick=True)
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
