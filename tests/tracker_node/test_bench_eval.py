"""lumocap bench track and the evaluation script, on tiny cases."""
import numpy as np

from tracker_node import bench
from tracker_node.evaluate import evaluate


def test_bench_rows(monkeypatch):
    monkeypatch.setattr(bench, "SIZES", ((160, 120),))
    rows = bench.run(quick=True)
    assert [r["impl"] for r in rows] == ["numpy", "numba-full", "numba"]
    for r in rows:
        assert r["bench"] == "track" and r["case"] == "160x120" and r["ms"] > 0
    assert rows[2]["baseline_impl"] == "numpy" and rows[2]["speedup"] > 0


def test_evaluate_occlusion(tmp_path):
    row = evaluate("occlusion", 3.0, 320, 240, tmp_path, tmp_path)
    assert row["frames"] == 90 and row["occlusion_s"] == 0.4
    # 320×240: 0.6 s to be within 5 cm again (640×480: 0.07 s, docs/tracker.md)
    assert np.isfinite(row["recovery_s"]) and row["recovery_s"] < 1.0
    assert (tmp_path / "tracker_occlusion.png").stat().st_size > 1000
