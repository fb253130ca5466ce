"""`lumocap demo` end to end: every node as its own process, then the offline stages."""
import json

import pytest


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_demo_runs_every_stage_and_writes_the_report(node_kernels, run_cli, tmp_path):
    out = tmp_path / "demo"
    cp = run_cli("demo", "--seconds", 5, "--wand-seconds", 10, "--out", out,
                 "--json", tmp_path / "summary.json", timeout=540, check=False)
    assert (out / "report.json").exists(), cp.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    for stage in ("calibration", "capture", "reconstruction", "tracking", "synthesis", "mapping"):
        assert stage in report, stage
    failed = {k: report[k].get("error") for k in ("calibration", "capture", "reconstruction",
                                                 "tracking") if report[k].get("ok") is not True}
    assert not failed, f"stages failed: {failed}\n{cp.stdout[-2000:]}"
    assert cp.returncode == 0, cp.stderr[-3000:]
    # live: every capture node, the reconstruct node and the tracker reported status
    nodes = report["nodes"]
    for n in ("capture-cam1", "capture-cam2", "capture-cam3", "capture-cam4", "reconstruct",
              "tracker", "recorder"):
        assert n in nodes, sorted(nodes)
        for key in ("rate_hz", "latency_p50_ms", "latency_p99_ms", "dropped", "rejected", "errors"):
            assert key in nodes[n]
    streams = report["capture"]["recorded_streams"]
    assert streams.get("markers/demo", 0) > 0 and streams.get("arm/arm", 0) > 0
    # calibration against the true rig: well under a centimetre and a tenth of a degree
    vs = report["calibration"]["vs_truth"]
    assert len(vs) == 4
    assert max(v["center_err_mm"] for v in vs.values()) < 10
    assert max(v["orientation_err_deg"] for v in vs.values()) < 0.1
    truth = report["reconstruction"]["truth"]
    assert truth["rms_m"] < 0.005
    assert (out / "report.html").read_text().startswith("<!doctype html>")
    assert json.loads((tmp_path / "summary.json").read_text())["demo"]["seconds"] == 5
