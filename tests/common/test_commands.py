"""lumocap record / replay / status / bench as real processes on real sockets."""
from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.commands import parse_speed, session_config, topic_endpoint
from common.config import load_config
from common.errors import InputError
from common.messages import encode
from common.sessions import SessionReader, SessionWriter
from common.transport import Heartbeat, Publisher, Subscriber

DATA = Path(__file__).resolve().parents[1] / "data"
WALK4 = DATA / "walk4_dots"  # recorded by `lumocap record` from synthetic publishers
SIM_WALK4 = DATA / "sim_walk4"  # `lumocap simulate --motion builtin:walk --seconds 2`
SESSIONS = [WALK4, SIM_WALK4]


def heartbeat_once(sub, timeout_s=30.0):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if sub.recv(100) is not None:
            return True
    return False


def start_recorder(spawn_cli, cfg_path, out):
    cfg = load_config(cfg_path)
    st = Subscriber(cfg.studio.recorder_publish, ("status/recorder",))
    proc = spawn_cli("record", "--config", cfg_path, "--out", out, "--json", Path(out).with_suffix(".json"))
    ok = heartbeat_once(st)
    st.close()
    assert ok and proc.poll() is None, "the recorder did not start"
    return proc


def stop(proc, timeout=20):
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    return out, err


@pytest.mark.parametrize("session", SESSIONS, ids=lambda p: p.name)
def test_committed_session_is_valid(session):
    r = SessionReader(session)
    assert sorted(r.topics) == ["dots/cam1", "dots/cam2", "dots/cam3", "dots/cam4"]
    for t in r.topics:
        msgs = list(r.messages(t, "dots"))
        assert len(msgs) == 120 and r.rejected[t] == 0 and r.truncated[t] == 0
        assert [m["seq"] for m in msgs] == list(range(120))
        assert all(m["cam"] == t.split("/")[1] and m["dots"].shape[1] == 3 for m in msgs)
        assert sum(len(m["dots"]) for m in msgs) > 600
    assert session_config(r, None).camera("cam2").publish.startswith("tcp://")


def test_simulated_session_carries_ground_truth():
    gt = SIM_WALK4 / "ground_truth"
    assert (gt / "markers.c3d").is_file() and (gt / "calibration.toml").is_file()


@pytest.mark.parametrize("session", SESSIONS, ids=lambda p: p.name)
def test_replay_into_record_reproduces_the_committed_session(session, tmp_path, make_studio,
                                                             spawn_cli, run_cli):
    """tests/data session -> `lumocap replay` -> `lumocap record` -> the same messages."""
    cfg_path = make_studio(cameras=("cam1", "cam2", "cam3", "cam4"))
    out = tmp_path / "S"
    rec = start_recorder(spawn_cli, cfg_path, out)
    cp = run_cli("replay", "--session", session, "--config", cfg_path, "--speed", "max",
                 "--json", tmp_path / "replay.json", timeout=60)
    summary = json.loads((tmp_path / "replay.json").read_text())
    assert summary["sent"] == 480 and summary["subscribers_joined"] is True
    assert "replayed 480 messages" in cp.stdout
    time.sleep(0.5)
    stop(rec)
    a, b = SessionReader(session), SessionReader(out)
    assert sorted(b.topics) == sorted(a.topics)
    for t in a.topics:
        assert [r.payload for r in b.records(t)] == [r.payload for r in a.records(t)], t
    rj = json.loads(out.with_suffix(".json").read_text())
    assert rj["recorded"] == 480 and rj["rejected"] == 0 and rj["lost"] == 0
    assert b.meta["studio"]["camera"][0]["publish"] == load_config(cfg_path).cameras[0].publish


def make_session(path, cfg, seconds=0.5, rate=60.0):
    """A session with dots of every camera plus markers/arm/character/status streams."""
    t0 = time.time_ns()
    rng = np.random.default_rng(0)
    with SessionWriter(path, rate_hz=rate, studio=cfg.to_dict()) as w:
        for k in range(int(seconds * rate)):
            t = t0 + int(k * 1e9 / rate)
            for c in cfg.cameras:
                w.write(f"dots/{c.id}", encode("dots", c.id, k, t, cam=c.id, frame=k, width=640,
                                               height=480, dots=rng.uniform(0, 400, (3, 3)),
                                               dropped=0, trigger=-1), t + 1000)
            w.write("arm/arm", encode("arm", "tracker", k, t, theta_rad=np.zeros(4),
                                      theta_dot_rad_s=np.zeros(4), joints_m=np.zeros((4, 3)),
                                      cov_diag=np.ones(8), state="tracking"), t + 2000)
            w.write("status/old", Heartbeat("old", "x").payload(), t + 3000)
    return path


def test_replay_routes_topics_and_keeps_timing(tmp_path, make_studio, spawn_cli, run_cli):
    cfg_path = make_studio()
    cfg = load_config(cfg_path)
    s = make_session(tmp_path / "in", cfg, seconds=1.0)
    # a subscriber on the tracker endpoint only sees arm/; status/ is not replayed
    sub_arm = Subscriber(cfg.tracker.publish)
    sub_cam = Subscriber(cfg.camera("cam2").publish)
    got = {"arm": [], "cam": []}
    done = threading.Event()

    def listen():
        while not done.is_set():
            for key, sub in (("arm", sub_arm), ("cam", sub_cam)):
                r = sub.recv(10)
                if r:
                    got[key].append(r[0])

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    try:
        # config from the session's [studio] table, original timing
        run_cli("replay", "--session", s, "--wait", "1.5", "--json", tmp_path / "r.json", timeout=60)
        time.sleep(0.3)
    finally:
        done.set()
        th.join(5)
        sub_arm.close()
        sub_cam.close()
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["sent"] == 3 * 60 and "status/old" not in r["streams"]
    assert 0.9 < r["seconds"] < 3.0  # 1 s of recording replayed at x1
    assert got["arm"] == ["arm/arm"] * 60 and got["cam"] == ["dots/cam2"] * 60


def test_topic_endpoint_and_speed_parsing(make_studio):
    cfg = load_config(make_studio())
    assert topic_endpoint(cfg, "dots/cam1")[0] == cfg.camera("cam1").publish
    assert topic_endpoint(cfg, "frame/cam2")[0] == cfg.camera("cam2").publish
    assert topic_endpoint(cfg, "markers/test")[0] == cfg.reconstruct.publish
    assert topic_endpoint(cfg, "arm/arm")[0] == cfg.tracker.publish
    assert topic_endpoint(cfg, "character/char")[0] == cfg.synth.publish
    assert topic_endpoint(cfg, "dots/cam9") is None and topic_endpoint(cfg, "status/x") is None
    assert parse_speed("max") is None and parse_speed("2.5") == 2.5
    for bad in ("0", "-1", "fast", "inf", "nan"):
        with pytest.raises(InputError, match="--speed"):
            parse_speed(bad)


def test_status_lists_every_node(tmp_path, make_studio, spawn_cli, run_cli):
    cfg_path = make_studio()
    cfg = load_config(cfg_path)
    rec = start_recorder(spawn_cli, cfg_path, tmp_path / "S")
    pub = Publisher(cfg.camera("cam1").publish)
    hb = Heartbeat("capture-cam1", "capture", interval_s=0.2)
    hb.state = "running"
    hb.rejected = 4
    done = threading.Event()

    def beat():
        while not done.is_set():
            hb.item(2.0)
            hb.publish_if_due(pub)
            time.sleep(0.02)

    th = threading.Thread(target=beat, daemon=True)
    th.start()
    try:
        cp = run_cli("status", "--config", cfg_path, "--timeout", "2.5", "--json",
                     tmp_path / "st.json", timeout=30)
    finally:
        done.set()
        th.join(5)
        pub.close()
        stop(rec)
    lines = cp.stdout.strip().splitlines()
    assert len(lines) == 6, cp.stdout  # 2 cameras, reconstruct, tracker, synth, recorder
    nodes = {n["name"]: n for n in json.loads((tmp_path / "st.json").read_text())["nodes"]}
    assert nodes["capture-cam1"]["silent"] is False and nodes["capture-cam1"]["rejected"] == 4
    assert nodes["capture-cam1"]["role"] == "capture" and nodes["capture-cam1"]["state"] == "running"
    assert nodes["recorder"]["role"] == "recorder" and nodes["recorder"]["state"] == "recording"
    for n in ("capture-cam2", "reconstruct", "tracker", "synth"):
        assert nodes[n]["silent"] is True
    assert any("silent" in ln and "synth" in ln for ln in lines)
    assert any("role=capture" in ln and "rejected=4" in ln for ln in lines)


def test_bench_spine_quick(tmp_path, run_cli):
    cp = run_cli("bench", "spine", "--quick", "--json", tmp_path / "b.json", timeout=120)
    rows = json.loads((tmp_path / "b.json").read_text())["rows"]
    codec = [r for r in rows if r["case"] == "dots n=40 encode+decode"][0]
    replay = [r for r in rows if r["case"].startswith("replay 4 cams")][0]
    for r in (codec, replay):
        assert {"bench", "case", "impl", "ms", "baseline_impl", "baseline_ms", "speedup"} <= set(r)
        assert r["ms"] > 0 and r["baseline_ms"] > 0
    assert replay["received"] == replay["sent"] == 4 * 600
    assert "encode+decode" in cp.stdout


@pytest.mark.parametrize("args,needle", [
    (["record", "--config", "/nonexistent/studio.toml", "--out", "x"], "does not exist"),
    (["replay", "--session", "/nonexistent/S"], "not a directory"),
    (["replay", "--session", str(WALK4), "--speed", "fast"], "--speed"),
    (["status", "--config", "/nonexistent/studio.toml"], "does not exist"),
])
def test_bad_input_exits_2_naming_the_fault(run_cli, args, needle):
    cp = run_cli(*args, check=False, timeout=60)
    assert cp.returncode == 2 and needle in cp.stderr, cp.stderr


def test_replay_without_studio_table_needs_config(tmp_path, run_cli):
    with SessionWriter(tmp_path / "S") as w:
        w.write("dots/cam1", b"x", 1)
    cp = run_cli("replay", "--session", tmp_path / "S", check=False)
    assert cp.returncode == 2 and "--config" in cp.stderr


def test_bench_rejects_unknown_name(run_cli):
    cp = run_cli("bench", "nonsense", check=False)
    assert cp.returncode == 2 and "invalid choice" in cp.stderr


def test_record_stops_after_seconds(tmp_path, make_studio, run_cli):
    cfg_path = make_studio()
    t0 = time.monotonic()
    cp = run_cli("record", "--config", cfg_path, "--out", tmp_path / "S", "--seconds", "1",
                 "--json", tmp_path / "r.json", timeout=60)
    assert time.monotonic() - t0 < 30
    s = json.loads((tmp_path / "r.json").read_text())
    assert s["recorded"] == 0 and 1.0 <= s["seconds"] < 5 and "recorded 0 messages" in cp.stdout
    r = SessionReader(tmp_path / "S")
    assert r.topics == [] and r.meta["studio"]["studio"]["name"] == "test"
    cp = run_cli("record", "--config", cfg_path, "--out", tmp_path / "S", "--seconds", "0",
                 check=False)
    assert cp.returncode == 2 and "--seconds" in cp.stderr


@pytest.mark.parametrize("session", SESSIONS, ids=lambda p: p.name)
def test_committed_sessions_pass_the_shared_dots_checker(session):
    import subprocess
    import sys

    tool = Path(__file__).resolve().parents[2] / ".." / "shared" / "tools" / "check_dots_stream.py"
    if not tool.is_file():
        pytest.skip(f"{tool} is absent")
    for cam in ("cam1", "cam2", "cam3", "cam4"):
        cp = subprocess.run([sys.executable, tool, "--camera", cam, session], capture_output=True,
                            text=True, timeout=60)
        assert cp.returncode == 0 and "0 violation(s)" in cp.stdout, cp.stdout + cp.stderr


def test_replay_publisher_pushes_back_instead_of_dropping(endpoint):
    """A slow subscriber: max-speed replay waits (bounded queue) and loses nothing."""
    from common.commands import ReplayPublisher, wait_for_replay_subscribers

    ep = endpoint()
    pub = ReplayPublisher(ep, hwm=20)
    sub = Subscriber(ep, hwm=20)
    n, size = 400, 64_000  # 25 MB: far more than the queues and socket buffers hold
    finished = []
    try:
        assert wait_for_replay_subscribers([pub], 10)

        def produce():
            for i in range(n):
                pub.send("dots/cam1", i.to_bytes(4, "little") * (size // 4))
            finished.append(time.monotonic())

        th = threading.Thread(target=produce, daemon=True)
        th.start()
        time.sleep(0.5)  # the subscriber is not reading yet
        t_read = time.monotonic()
        got = []
        t_end = time.monotonic() + 30
        while len(got) < n and time.monotonic() < t_end:
            r = sub.recv(100)
            if r is not None:
                got.append(int.from_bytes(r[1][:4], "little"))
        th.join(10)
        assert got == list(range(n)) and pub.dropped == 0 and pub.sent == n
        assert finished and finished[0] > t_read  # the sender was held back, not buffering all
    finally:
        sub.close()
        pub.sock.close(0)


def test_replay_publisher_gives_up_on_a_stuck_subscriber(endpoint):
    from common.commands import ReplayPublisher, wait_for_replay_subscribers

    ep = endpoint()
    pub = ReplayPublisher(ep, hwm=5, send_timeout_ms=100)
    sub = Subscriber(ep, hwm=5)  # never reads
    try:
        assert wait_for_replay_subscribers([pub], 10)
        t0 = time.monotonic()
        while pub.dropped == 0 and time.monotonic() - t0 < 20:
            pub.send("dots/cam1", b"x" * 100_000)
        assert pub.dropped >= 1 and time.monotonic() - t0 < 20
    finally:
        sub.close()
        pub.sock.close(0)
