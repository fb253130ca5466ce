"""`python -m capture_node.soak`: a short run of one node, its summary, the deployed mode."""
import json

from capture_node import soak


def test_node_args_deployed_mode_by_default():
    assert soak.node_args(True, []) == ["--realtime", str(soak.DEPLOY_RT)]
    assert soak.node_args(False, ["--nice", "5"]) == ["--nice", "5"]
    # --node-arg comes after, so a later --realtime=N wins in the node's parser
    assert soak.node_args(True, ["--realtime=30"])[-1] == "--realtime=30"


def test_short_soak_summary(tmp_path, capsys):
    out = tmp_path / "soak.json"
    assert soak.main(["--nodes", "1", "--fps", "60", "--seconds", "1.5", "--markers", "6",
                      "--width", "320", "--height", "240", "--json", str(out)]) == 0
    s = json.loads(out.read_text())
    assert s["realtime"] is True and s["node_args"][:2] == ["--realtime", "10"]
    r, = s["rows"]
    assert r["exit"] == 0 and r["bad_messages"] == 0 and r["seq_gaps"] == 0
    assert r["messages"] >= 60  # 1.5 s at 60 Hz
    assert 50 < r["rate_hz"] < 70
    # the node's own latency log was read: capture->publish percentiles and the split
    assert 0 < r["publish_latency_p50_ms"] <= r["publish_latency_p99_ms"]
    assert r["path_cpu_p50_us"] > 0
    assert (tmp_path / "soak.png").exists()
    assert "capture->publish" in capsys.readouterr().out
