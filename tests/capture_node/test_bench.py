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
    d, = [r for r in rows if r["bench"] == "detect-detection"]
    assert d["impl"] == "gauss" and d["markers"] == 25 * 40 and d["noise_frames"] == 10
    assert d["missed"] == 0 and d["detection_rate"] == 1.0 and d["false_pos_per_frame"] == 0
    assert d["unmatched_dots"] == 0
    assert math.isclose(d["rate_lo95"], 0.05 ** (1 / 1000))


def test_rate_lower_bound():
    # none missed: the bound is alpha ** (1 / n) (99.990 % for the full row's 30,000 markers)
    assert math.isclose(bench._rate_lower_bound(30000, 30000), 0.05 ** (1 / 30000))
    assert bench._rate_lower_bound(30000, 30000) > 0.9999
    assert bench._rate_lower_bound(0, 10) == 0.0
    # one miss in 30,000 lowers it below 99.99 %
    lo = bench._rate_lower_bound(29999, 30000)
    assert 0.9998 < lo < 0.9999
