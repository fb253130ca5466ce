"""Live reconstruction: frame assembly, the pure node step, and the node as a process."""
from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from common.calibration import Calibration, save_calibration
from common.config import config_from_dict
from common.messages import MessageError, decode, encode
from reconstruct_node.__main__ import ReconstructNode
from reconstruct_node.live import FrameAssembler
from reconstruct_node.simdots import project_dots


def _walk(seconds=2.0, seed=0):
    from common.sim.actors import make_actor

    return make_actor("builtin:walk", seconds=seconds, rate_hz=60.0, rng=seed).xyz_m


def _rig(n=4):
    """Cameras all around (the live node labels from the first frame with all 18 markers)."""
    from common.sim.rig import default_rig

    return default_rig(n, layout="ring").cameras


def _dots_msgs(cams, frames, t0_ns=10**18, rate=60.0, trigger=True, offsets_s=None):
    """(cam index, payload) per camera per frame, in capture order."""
    out = []
    for k, fr in enumerate(frames):
        for c, cam in enumerate(cams):
            off = 0.0 if offsets_s is None else offsets_s[c]
            uv = fr[c]
            d = np.concatenate([uv, np.full((len(uv), 1), 200.0)], axis=1).astype("<f4")
            t_ns = t0_ns + int(round((k / rate + off) * 1e9))
            out.append((c, t_ns, encode("dots", f"capture-{cam.id}", k, t_ns, cam=cam.id,
                                        frame=k + 7, width=cam.width, height=cam.height,
                                        dots=d, dropped=0, trigger=7 if trigger else -1)))
    return out


def _cfg(cams, ports=None, node_port=None, **rec):
    return config_from_dict({
        "studio": {"name": "lab", "rate_hz": 60.0},
        "camera": [{"id": c.id, "source": "sim:x",
                    "publish": f"tcp://127.0.0.1:{ports[i] if ports else 6000 + i}"}
                   for i, c in enumerate(cams)],
        "reconstruct": {"publish": f"tcp://127.0.0.1:{node_port or 6100}", **rec}})


def _msg(cam, frame, t_ns, trigger=-1):
    return {"cam": cam, "frame": frame, "t_ns": t_ns, "trigger": trigger}


def test_assembler_trigger_and_bounded_wait():
    a = FrameAssembler(["a", "b", "c"], 60.0, "auto", wait_ms=30)
    now = 0
    for cam in "ab":
        a.add(_msg(cam, 5, 0, trigger=5), now)
    assert a.ready(now) == []  # c missing, not waited long enough
    a.add(_msg("c", 5, 0, trigger=5), now)
    ((k, msgs),) = a.ready(now)
    assert k == 0 and set(msgs) == {"a", "b", "c"}
    # camera c dies: frame 1 is released after the wait, never stalls
    a.add(_msg("a", 6, 0, trigger=5), 1_000_000)
    a.add(_msg("b", 6, 0, trigger=5), 1_000_000)
    assert a.ready(10_000_000) == []
    ((k, msgs),) = a.ready(32_000_000)
    assert k == 1 and set(msgs) == {"a", "b"} and a.counters["incomplete"] == 1
    a.add(_msg("c", 6, 0, trigger=5), 40_000_000)  # too late now
    assert a.counters["late"] == 1
    with pytest.raises(ValueError, match="sync"):
        FrameAssembler(["a"], 60.0, "genlock")


def test_assembler_releases_a_frame_once_its_missing_camera_has_moved_on():
    """A camera that dropped frame 1 at the source and delivers frame 2: frame 1 is released at
    once (its messages arrive in order, waiting cannot complete it), not after wait_ms."""
    a = FrameAssembler(["a", "b", "c"], 60.0, "auto", wait_ms=30)
    for cam in "abc":
        a.add(_msg(cam, 0, 0, trigger=0), 0)
    assert [k for k, _ in a.ready(0)] == [0]
    a.add(_msg("a", 1, 0, trigger=0), 1_000_000)
    a.add(_msg("c", 1, 0, trigger=0), 1_000_000)
    assert a.ready(2_000_000) == []  # b may still come
    a.add(_msg("b", 2, 0, trigger=0), 3_000_000)  # b dropped frame 1
    ((k, msgs),) = a.ready(3_000_000)
    assert k == 1 and set(msgs) == {"a", "c"} and a.counters["incomplete"] == 1
    assert a.ready(3_000_000) == []  # frame 2 waits for a and c
    a.add(_msg("a", 2, 0, trigger=0), 4_000_000)
    a.add(_msg("c", 2, 0, trigger=0), 4_000_000)
    assert [k for k, _ in a.ready(4_000_000)] == [2] and a.counters["late"] == 0


def test_assembler_timestamps_with_offsets():
    a = FrameAssembler(["a", "b"], 60.0, "timestamp", tolerance_ms=4)
    p = 1e9 / 60
    for k in range(5):
        a.add(_msg("a", k, int(1e12 + k * p)), 0)
        a.add(_msg("b", 100 + k, int(1e12 + k * p + 0.3 * p)), 0)  # 0.3 frame late
    got = a.ready(0)
    assert [k for k, _ in got] == [0, 1, 2, 3, 4]
    assert all(len(m) == 2 for _, m in got)
    assert a.offset_frames[1] == pytest.approx(0.3, abs=0.01)


def test_node_step_reconstructs_and_labels():
    cams = _rig(4)
    xyz = _walk(2.0)
    frames, _ = project_dots(cams, xyz, noise_px=0.1, seed=2)
    node = ReconstructNode(_cfg(cams), Calibration(cams))
    outs = []
    for c, t_ns, p in _dots_msgs(cams, frames):
        node.feed(f"dots/{cams[c].id}", p, t_ns + 2_000_000)
        outs += node.step(t_ns + 2_500_000)
    assert len(outs) == len(frames)
    with pytest.raises(MessageError):
        node.feed("dots/cam1", b"\x93garbage", 0)
    right = have = 0
    for topic, payload, lat in outs:
        m = decode(payload, "markers")
        assert topic == "markers/lab" and m["latency_ns"] == lat
        X = np.asarray(m["xyz_m"], float)
        ok = np.isfinite(X[:, 0])
        have += ok.sum()
        right += (np.linalg.norm(X[ok] - xyz[m["frame"]][ok], axis=1) < 0.02).sum()
    assert have > 0.85 * np.isfinite(xyz[..., 0]).sum()
    assert right >= 0.999 * have
    assert node.lost == 0


def test_node_latency_breakdown_parts():
    """The status breakdown: capture -> read, the loop's busy time at the read, the spread of
    the cameras, the release, queue, step and publish parts (here with a fixed clock)."""
    cams = _rig(4)
    frames, _ = project_dots(cams, _walk(0.5), noise_px=0.1, seed=2)
    node = ReconstructNode(_cfg(cams), Calibration(cams))
    ms = 1_000_000
    for c, t_ns, p in _dots_msgs(cams, frames[:10]):
        # camera c's message read (c + 1) ms after the capture; the loop busy 0.5 ms at the last
        node.feed(f"dots/{cams[c].id}", p, t_ns + (c + 1) * ms, ms // 2 if c == 3 else 0)
        node.step(t_ns + 5 * ms)  # released 1 ms after the last camera was read
    b = node.breakdown()
    assert len(node.timing["step"]) == 10
    want = {"capture_to_arrival": 4.0, "read_wait": 0.5, "camera_spread": 3.0, "release": 1.0,
            "queue": 0.0, "step": 0.0, "publish": 0.0, "in_node": 1.0}
    for k, v in want.items():
        assert b[f"{k}_p50_ms"] == pytest.approx(v, abs=1e-3), k
        assert b[f"{k}_p99_ms"] == pytest.approx(v, abs=1e-3), k
    assert 0 < b["step_cpu_p50_ms"] < 1000  # the step's own CPU time, real clock


def test_node_sends_each_frame_before_stepping_the_next():
    """With send=, a backlog's frames go out one by one as they are done (a frame must not
    wait for the later frames of its batch to be reconstructed)."""
    cams = _rig(4)
    frames, _ = project_dots(cams, _walk(0.5), noise_px=0.1, seed=2)
    node = ReconstructNode(_cfg(cams, max_backlog=100), Calibration(cams))
    events = []
    real = node.rec.step

    def step(k, *a, **kw):
        events.append(("step", k))
        return real(k, *a, **kw)

    node.rec.step = step
    msgs = _dots_msgs(cams, frames[:6])
    for c, t_ns, p in msgs:  # six frames ready at once
        node.feed(f"dots/{cams[c].id}", p, t_ns)
    out = node.step(msgs[-1][1], send=lambda tp, pl: events.append(
        ("send", decode(pl, "markers")["frame"])))
    assert len(out) == 6
    assert events == [e for k in range(6) for e in (("step", k), ("send", k))]


def test_async_initial_labelling_matches_inline():
    """The anatomical search in a worker process labels the same threads, a few frames later,
    and never on the critical path (the frame that qualifies is published unlabelled)."""
    from reconstruct_node.live import LiveReconstructor

    cams = _rig(4)
    xyz = _walk(2.0)
    frames, _ = project_dots(cams, xyz, noise_px=0.1, seed=2)
    inline = LiveReconstructor(cams)
    worker = LiveReconstructor(cams, async_init=True)
    try:
        t_end = time.monotonic() + 120
        first = None
        for k, fr in enumerate(frames):
            uv = {c.id: fr[i] for i, c in enumerate(cams)}
            a = inline.step(k, uv)
            if worker._job is not None:  # deterministic test: wait for the worker's answer
                while not worker._job[4].done() and time.monotonic() < t_end:
                    time.sleep(0.01)
            b = worker.step(k, uv)
            if first is None and np.isfinite(b.xyz_m[:, 0]).any():
                first = k
            if first is not None and k > first:
                # same threads, same labels once both are labelled
                ok = np.isfinite(a.xyz_m[:, 0]) & np.isfinite(b.xyz_m[:, 0])
                np.testing.assert_allclose(a.xyz_m[ok], b.xyz_m[ok], atol=1e-9)
        ev_i = [e for e in inline.labeller.state.events if e["event"] == "initial"]
        ev_w = [e for e in worker.labeller.state.events if e["event"] == "initial"]
        assert ev_i and ev_w and ev_w[0]["frame"] == ev_i[0]["frame"]
        assert ev_w[0]["applied_frame"] == ev_w[0]["frame"] + 1  # the next frame
        assert first == ev_w[0]["applied_frame"]
        assert worker.labeller.state.label_of == inline.labeller.state.label_of
    finally:
        worker.close()


def test_async_initial_labelling_of_ended_threads_is_retried():
    """An answer for threads that ended meanwhile is not applied (the labeller would start with
    missing labels and no statistics): the next qualifying frame is tried at once."""
    from concurrent.futures import Future

    from reconstruct_node.live import LiveReconstructor

    cams = _rig(4)
    frames, _ = project_dots(cams, _walk(0.5), noise_px=0.1, seed=2)
    rec = LiveReconstructor(cams, async_init=True)
    try:
        fut = Future()
        fut.set_result((np.arange(18), 1.0))  # a confident labelling...
        # ...of threads that no longer exist
        rec._job = (0, np.arange(10_000, 10_018), np.zeros((18, 3)), False, fut)
        rec.labeller._last_try_full = 0
        uv = {c.id: frames[1][i] for i, c in enumerate(cams)}
        rec.step(1, uv)
        st = rec.labeller.state
        assert not st.label_of
        ev = [e["event"] for e in st.events]
        assert ev[0] == "initial" and ev[1] == "initial_stale"
        # retried on the next qualifying frame, not init_every frames later
        assert rec._job is not None or (rec.labeller._last_try_full is None
                                        and rec.labeller._last_try is None)
    finally:
        rec.close()


def test_live_labelling_starts_again_when_most_labels_are_lost():
    """async_init: a labeller left with most points unlabelled (threads broken by a burst of
    skipped frames) for RELABEL_FRAMES frames starts again from the anatomical search."""
    from reconstruct_node import live

    cams = _rig(4)
    frames, _ = project_dots(cams, _walk(4.0), noise_px=0.1, seed=2)
    rec = live.LiveReconstructor(cams, async_init=True)
    try:
        t_end = time.monotonic() + 120
        n_lab = []
        wiped = None
        for k, fr in enumerate(frames):
            if rec._job is not None:
                while not rec._job[4].done() and time.monotonic() < t_end:
                    time.sleep(0.01)
            if wiped is None and k >= 30 and rec.labeller.state.initialized:
                wiped = k  # every label lost at once, statistics too few to place them again
                rec.labeller.state.label_of.clear()
                rec.labeller.state.n[:] = 0
            out = rec.step(k, {c.id: fr[i] for i, c in enumerate(cams)})
            n_lab.append(int(np.isfinite(out.xyz_m[:, 0]).sum()))
        ev = [e["event"] for e in rec.labeller.state.events if e["event"].startswith("initial")]
        assert wiped is not None and ev[:2] == ["initial", "initial_again"], ev
        again = next(e["frame"] for e in rec.labeller.state.events
                     if e["event"] == "initial_again")
        assert again - wiped <= live.RELABEL_FRAMES + 2
        assert np.mean(n_lab[again + 10:]) > 12  # labelled again
    finally:
        rec.close()


def test_node_rejects_uncalibrated_studio():
    from common.errors import InputError

    cams = _rig(2)
    with pytest.raises(InputError, match="need at least 2"):
        ReconstructNode(_cfg(cams), Calibration(cams[:1]))


def test_node_process_replays_a_session(tmp_path, free_port, node_kernels):
    """reconstruct-node as its own process: dots in on free ports, markers and status out."""
    from common.transport import Publisher, Subscriber

    cams = _rig(4)
    xyz = _walk(2.0, seed=0)
    frames, _ = project_dots(cams, xyz, noise_px=0.1, seed=2)
    ports = [free_port() for _ in cams]
    node_port = free_port()
    cal = tmp_path / "cal.toml"
    save_calibration(Calibration(cams), cal)
    studio = tmp_path / "studio.toml"
    lines = ['[studio]', 'name = "lab"', 'rate_hz = 60.0', '']
    for i, c in enumerate(cams):
        lines += ['[[camera]]', f'id = "{c.id}"', 'source = "sim:x"',
                  f'publish = "tcp://127.0.0.1:{ports[i]}"', '']
    lines += ['[reconstruct]', f'publish = "tcp://127.0.0.1:{node_port}"',
              f'calibration = "{cal}"',
              'max_backlog = 1000']  # every frame is expected
    studio.write_text("\n".join(lines) + "\n")
    pubs = [Publisher(f"tcp://127.0.0.1:{p}") for p in ports]
    sub = Subscriber([f"tcp://127.0.0.1:{node_port}"], ["markers/", "status/"])
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "reconstruct_node", "--config", str(studio),
                             "--max-seconds", "150"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        # wait for the node's first heartbeat: then it is subscribed (start-up loads its numba
        # kernels; at load 8-12 on 2 cores that took more than 20 s)
        t_end = time.monotonic() + 90
        status = None
        while time.monotonic() < t_end and status is None:
            got = sub.recv(200)
            if got and got[0] == "status/reconstruct":
                status = decode(got[1], "status")
            assert proc.poll() is None, proc.stderr.read()
        assert status is not None, "no status/reconstruct heartbeat"
        time.sleep(0.3)
        msgs = _dots_msgs(cams, frames, t0_ns=time.time_ns())
        pubs[0].send("dots/cam1", b"\x81\xa1v\x07")  # a bad payload: counted, not fatal
        markers = []
        per = len(cams)
        for i in range(0, len(msgs), per):
            for c, _, p in msgs[i:i + per]:
                pubs[c].send(f"dots/{cams[c].id}", p)
            time.sleep(1 / 60)
            while (got := sub.recv(0)) is not None:
                if got[0].startswith("markers/"):
                    markers.append(decode(got[1], "markers"))
        t_end = time.monotonic() + 10
        last_status = None
        while time.monotonic() < t_end and (len(markers) < len(frames) or last_status is None
                                            or last_status["rejected"] < 1):
            got = sub.recv(200)
            if got is None:
                continue
            if got[0].startswith("markers/"):
                markers.append(decode(got[1], "markers"))
            else:
                last_status = decode(got[1], "status")
        assert len(markers) >= len(frames) - 2
        assert last_status is not None and last_status["rejected"] >= 1
        # the initial labelling runs in the node's worker process and lands a few frames
        # after the frame it was computed on (how many depends on the machine's load): the
        # second half of the take must be labelled
        half = len(frames) // 2
        labelled = sum(int(np.isfinite(np.asarray(m["xyz_m"])[:, 0]).sum()) for m in markers
                       if m["frame"] >= half)
        assert labelled > 0.8 * np.isfinite(xyz[half:, :, 0]).sum()
        assert all(m["latency_ns"] < 2e9 for m in markers)
        assert proc.poll() is None
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        for p in pubs:
            p.close()
        sub.close()


def test_node_drains_a_backlog_instead_of_accumulating_latency():
    """Frames ready at once beyond max_backlog are skipped (counted), not queued."""
    cams = _rig(4)
    xyz = _walk(1.0)
    frames, _ = project_dots(cams, xyz, noise_px=0.1, seed=2)
    node = ReconstructNode(_cfg(cams, max_backlog=3), Calibration(cams))
    msgs = _dots_msgs(cams, frames)
    n_first = 20 * len(cams)
    outs = []
    for c, t_ns, p in msgs[:n_first]:  # in time: one frame per step
        node.feed(f"dots/{cams[c].id}", p, t_ns)
        outs += node.step(t_ns)
    assert len(outs) == 20 and node.skipped == 0
    # the node stalled: the next 10 frames arrive all at once
    burst = msgs[n_first:n_first + 10 * len(cams)]
    for c, t_ns, p in burst:
        node.feed(f"dots/{cams[c].id}", p, t_ns)
    got = node.step(burst[-1][1])
    assert len(got) == 3 and node.skipped == 7 and node.lost == 0
    frames_out = [decode(p, "markers")["frame"] for _, p, _ in got]
    assert frames_out == [27, 28, 29]
    # and it keeps going afterwards, one frame per step
    for c, t_ns, p in msgs[n_first + 10 * len(cams):n_first + 14 * len(cams)]:
        node.feed(f"dots/{cams[c].id}", p, t_ns)
        got = node.step(t_ns)
        assert len(got) <= 1
    assert node.skipped == 7 and node.lost == 0


def test_labelling_worker_exits_when_the_node_is_killed():
    """A SIGKILLed node (no chance to shut its pool down) leaves no labelling worker behind."""
    import signal

    code = ("import sys; from common.sim.rig import default_rig; "
            "from reconstruct_node.live import LiveReconstructor; "
            "r = LiveReconstructor(default_rig(4, layout='ring').cameras, async_init=True); "
            "print(*r._pool._processes, flush=True); import time; time.sleep(120)")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()  # the worker is up once its pid is printed
        pids = [int(x) for x in line.split()]
        assert len(pids) == 1
        os.kill(pids[0], 0)  # alive
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        try:
            os.kill(pids[0], 0)
        except ProcessLookupError:
            break
        try:  # reap it if it became our child (it does not; it is re-parented to init)
            os.waitpid(pids[0], os.WNOHANG)
        except ChildProcessError:
            pass
        time.sleep(0.2)
    else:
        os.kill(pids[0], signal.SIGKILL)
        pytest.fail("the labelling worker outlived its node")


def test_close_stops_a_busy_labelling_worker():
    """A node closing while its worker searches exits at once (the interpreter would otherwise
    wait for the search at exit, and a supervisor's SIGINT would end in SIGKILL)."""
    code = ("import time; from common.sim.rig import default_rig; "
            "from reconstruct_node.live import LiveReconstructor; "
            "r = LiveReconstructor(default_rig(4, layout='ring').cameras, async_init=True); "
            "pid, = r._pool._processes; r._pool.submit(time.sleep, 120); time.sleep(0.5); "
            "t = time.monotonic(); r.close(); print(pid, time.monotonic() - t, flush=True)")
    t0 = time.monotonic()
    cp = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                        timeout=100)
    assert cp.returncode == 0, cp.stderr[-2000:]
    pid, close_s = cp.stdout.split()
    assert float(close_s) < 5.0
    with pytest.raises(ProcessLookupError):
        os.kill(int(pid), 0)
    assert time.monotonic() - t0 < 90  # the process exited without waiting for the sleep


def test_markers_payload_is_the_validated_encoding():
    """markers_payload skips the generic validation only where its own checks cover it: the
    bytes are those of the validated encode, and a bad frame still raises the same error."""
    from common.conventions import MARKERS
    from reconstruct_node.live import LiveFrame, markers_payload

    rng = np.random.default_rng(5)
    for k in range(20):
        xyz = rng.normal(size=(18, 3))
        xyz[rng.integers(0, 18, 3)] = np.nan
        res = np.abs(rng.normal(size=18)) * 1e-3
        sup = rng.integers(0, 70000, 18)  # clipped to u2
        fr = LiveFrame(k, xyz, res, sup, rng.normal(size=(k % 4, 3)), 10**18 + k, 4)
        want = encode("markers", "reconstruct", k, fr.t_ns, frame=k, labels=list(MARKERS),
                      xyz_m=xyz.astype("<f4"), residual_m=res.astype("<f4"),
                      support=np.clip(sup, 0, 65535).astype("<u2"),
                      unlabeled_m=fr.unlabeled_m.astype("<f4"), latency_ns=123)
        assert markers_payload(fr, "reconstruct", k, fr.t_ns + 123) == want
    bad = LiveFrame(1, xyz, res, sup, np.array([[0.0, np.nan, 1.0]]), 10**18, 4)
    with pytest.raises(MessageError) as ei:
        markers_payload(bad, "reconstruct", 1)
    assert (ei.value.reason, ei.value.field) == ("finite", "unlabeled_m")
    short = LiveFrame(1, xyz[:17], res, sup, np.zeros((0, 3)), 10**18, 4)
    with pytest.raises(MessageError) as ei:
        markers_payload(short, "reconstruct", 1)
    assert ei.value.reason == "shape"


def test_soak_studio_is_the_demo_writer(tmp_path):
    """The soak's studio TOML (the demo's writer): cameras, sources, ports and calibration
    as given, also for a directory whose name TOML must escape."""
    from common.config import load_config
    from common.demo import walk_source
    from reconstruct_node.soak import _studio

    cams = _rig(4)
    d = tmp_path / 'a "quoted" \\ dir'
    d.mkdir()
    specs = [walk_source(12, 4, 123) for _ in cams]
    cfg = load_config(_studio(d, cams, [7001, 7002, 7003, 7004], 7100, 60.0, specs))
    assert cfg.studio.name == "soak" and cfg.studio.rate_hz == 60.0
    assert [c.id for c in cfg.cameras] == [c.id for c in cams]
    assert [c.publish for c in cfg.cameras] == [f"tcp://127.0.0.1:{p}" for p in range(7001, 7005)]
    assert cfg.cameras[0].source == "sim:builtin:walk?seconds=12&seed=7&cameras=4&epoch_ns=123"
    assert cfg.reconstruct.publish == "tcp://127.0.0.1:7100"
    assert cfg.reconstruct.calibration == str(d / "cal.toml")


def test_cameras_prepared_ahead_give_the_same_output():
    """The 2-D part done ahead for the cameras already in (while the frame waits for the
    others) gives byte-identical markers, whatever the cameras' arrival order, with frames a
    camera dropped and a burst that makes the node skip."""
    cams = _rig(4)
    frames, _ = project_dots(cams, _walk(3.0), noise_px=0.1, seed=2)
    msgs = _dots_msgs(cams, frames, trigger=True)
    rng = np.random.default_rng(4)
    order = []
    C = len(cams)
    for k in range(len(frames)):
        per = msgs[k * C:(k + 1) * C]
        per = [per[i] for i in rng.permutation(C)]
        if k % 17 == 5:
            per = per[1:]  # a camera dropped this frame at the source
        order.append(per)
    outs = {}
    done = []
    for ahead in (True, False):
        node = ReconstructNode(_cfg(cams, max_backlog=5), Calibration(cams), prepare_ahead=ahead)
        real = node.rec.prepare

        def counting(*a, _real=real):
            n = _real(*a)
            done.append(n)
            return n

        node.rec.prepare = counting
        got = []
        for k, per in enumerate(order):
            burst = 100 <= k < 110  # frames 100-109 arrive at once: some are skipped
            for c, t_ns, p in per:
                node.feed(f"dots/{cams[c].id}", p, t_ns)
                if not burst:
                    got += [pl for _, pl, _ in node.step(t_ns + 1000)]
        got += [pl for _, pl, _ in node.step(msgs[-1][1] + 10**9)]
        outs[ahead] = (got, node.skipped, node.lost)
    assert outs[True][1] > 0 and outs[True][1:] == outs[False][1:]
    assert len(outs[True][0]) == len(outs[False][0]) > 150
    assert outs[True][0] == outs[False][0]
    assert sum(n > 0 for n in done) > 100  # prepare did cameras on most frames


def test_soak_counts_frames_not_published_by_capture_time():
    """The capture soak's accounting: a frame whose dots came before the window opened and
    whose markers after it is neither sent nor missing (it once gave -1); a sent frame with no
    markers is counted missing."""
    from common.markers import MARKERS
    from reconstruct_node.soak import _Log, capture_counts

    cams = _rig(2)
    frames, _ = project_dots(cams, _walk(0.2), noise_px=0.1, seed=2)
    msgs = _dots_msgs(cams, frames[:4])
    t_of = sorted({t for _, t, _ in msgs})

    def markers(t_ns, k):
        M = len(MARKERS)
        return encode("markers", "reconstruct", k, t_ns, frame=k, labels=list(MARKERS),
                      xyz_m=np.zeros((M, 3), "<f4"), residual_m=np.zeros(M, "<f4"),
                      support=np.full(M, 2, "<u2"), unlabeled_m=np.zeros((0, 3), "<f4"),
                      latency_ns=1000)

    log = _Log(0)
    for c, t, p in msgs[:2]:  # frame 0's dots, before the window
        log.take((f"dots/{cams[c].id}", p))
    log.start_window()
    log.take(("markers/lab", markers(t_of[0], 0)))  # its markers, inside
    for c, t, p in msgs[2:]:  # frames 1-3
        log.take((f"dots/{cams[c].id}", p))
    for k in (1, 3):  # frame 2 never published
        log.take(("markers/lab", markers(t_of[k], k)))
    n = capture_counts(log)
    assert n["frames_sent"] == 3 and n["frames_all_cameras"] == 3
    assert n["frames_not_published"] == 1
    assert len(log.lat) == 3  # markers received in the window: the old count gave 3 - 3 = 0
