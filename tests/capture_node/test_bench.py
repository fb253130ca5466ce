"""`lumocap bench detect` rows (quick mode): the columns SPEC §2 asks for, sane values."""
import math

from capture_node import bench


def test_bench_detect_quick_rows(monkeypatch):
    monkeypatch.setattr(bench, "SIZES", ((320, 240),))
    monkeypatch.setattr(bench, "POOL_BYTES", 1 << 20)
    monkeypatch.setattr(bench, "DRAM_SIZES", ((320, 240),))
    monkeypatch.setattr(bench, "DRAM_POOL_BYTES", 2 << 20)
    rows = bench.run(quick=True)
    speed = [r for r in rows if r["bench"] == "detect"]
    acc = {r["impl"]: r for r in rows if r["bench"] == "detect-accuracy"}
    assert {r["case"] for r in speed} >= {"320x240 n=18", "320x240 n=40",
                                          "4-camera tick 640x480 n=18"}
    for r in speed:
        for k in ("ms", "baseline_impl", "baseline_ms", "speedup", "floor_ms"):
            assert k in r
        assert r["ms"] > 0 and math.isclose(r["speedup"], r["baseline_ms"] / r["ms"])
        # the DRAM case (a pool bigger than the L3) beside the L3 columns, for its sizes only
        if r["case"].startswith("320x240"):
            assert r["dram_ms"] > 0 and r["dram_floor_ms"] > 0
            assert math.isclose(r["dram_floor_x"], r["dram_ms"] / r["dram_floor_ms"])
            assert math.isclose(r["dram_floor_x_min"], r["dram_ms_min"] / r["dram_floor_ms_min"])
        else:
            assert "dram_ms" not in r
    assert set(acc) == {"paraboloid", "logparabola", "gauss2d", "gauss", "precise"}
    g = acc["gauss"]
    assert g["detection_rate"] == 1.0 and g["false_pos_per_frame"] == 0
    assert g["rms_over_crb"] < 1.3 and g["sawtooth_px"] < 0.005
    assert acc["paraboloid"]["sawtooth_px"] > g["sawtooth_px"]
