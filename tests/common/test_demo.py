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


@pytest.mark.timeout(60)
def test_status_listening_waits_for_a_node_heard_after_the_window(endpoint):
    """A node first heard after ``seconds`` (a slow start on a loaded machine) is still waited
    for, up to ``grace_s``, and then gets ``run_s`` of listening; one never heard does not
    keep the demo listening beyond ``seconds + grace_s``."""
    import threading
    import time

    from common.demo import _collect_status
    from common.messages import encode
    from common.transport import Publisher

    ep = endpoint()
    pub = Publisher(ep)
    stop = threading.Event()

    def late_node():
        time.sleep(1.5)  # after the 0.5 s window
        seq = 0
        while not stop.is_set():
            pub.send("status/capture-cam1",
                     encode("status", "capture-cam1", seq, time.time_ns(), role="capture",
                            state="ok", rate_hz=60.0, latency_p50_ms=0.5, latency_p99_ms=1.0,
                            dropped=0, rejected=0, errors=0, version="test"))
            seq += 1
            time.sleep(0.05)

    th = threading.Thread(target=late_node, daemon=True)
    th.start()
    try:
        t0 = time.monotonic()
        nodes = _collect_status([ep], 0.5, expect=("capture-cam1",), run_s=0.5, grace_s=20.0)
        took = time.monotonic() - t0
        assert "capture-cam1" in nodes and nodes["capture-cam1"]["heartbeats"] >= 3
        assert took < 15  # it stopped run_s after hearing the node, not at the grace limit
        t0 = time.monotonic()
        nodes = _collect_status([ep], 0.3, expect=("capture-cam1", "never-started"),
                                run_s=0.2, grace_s=1.0)
        assert "capture-cam1" in nodes and "never-started" not in nodes
        assert 1.2 <= time.monotonic() - t0 < 10
    finally:
        stop.set()
        th.join(5)
        pub.close()
