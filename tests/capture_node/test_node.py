"""Capture pipeline step, live-camera loss/recovery, the node process, lumocap detect."""
import importlib.util
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import msgpack
import numpy as np
import pytest

from common.messages import decode
from capture_node import spots
from capture_node.pipeline import after_publish, make_state, step
from capture_node.sources import Frame, LiveSource, decode_frame, open_source

CHECKER = Path(__file__).resolve().parents[2] / ".." / "shared" / "tools" / "check_dots_stream.py"


def _frame(rng, k, shape=(120, 160), n=5):
    img, uv, _ = spots.render(shape, n, rng)
    return Frame(k, k * 16_666_667, img, 0), uv


def test_step_one_message_per_frame_and_counters():
    rng = np.random.default_rng(0)
    st = make_state("c1", 160, 120, threshold=20.0, background=8.0)
    f0, uv = _frame(rng, 0)
    st, msgs = step(st, f0)
    assert [t for t, _ in msgs] == ["dots/c1"]
    m = decode(msgs[0][1], "dots")
    assert m["seq"] == 0 and m["frame"] == 0 and m["dropped"] == 0 and m["trigger"] == -1
    assert m["dots"].shape == (5, 3)
    # a frame of the wrong size: no message, counted, reported as dropped in the next one
    st, msgs = step(st, Frame(1, 1, np.zeros((100, 100), np.uint8), 0))
    assert msgs == [] and st.bad_frames == 1 and "configured 160x120" in st.last_error
    st, msgs = step(st, Frame(2, 2, np.zeros((120, 160, 3), np.uint8), 0))
    assert msgs == [] and st.bad_frames == 2
    f3, _ = _frame(rng, 3)
    f3.dropped = 1  # the source lost one more
    st, msgs = step(st, f3, triggered=True)
    m = decode(msgs[0][1], "dots")
    assert m["seq"] == 1 and m["dropped"] == 3 and m["trigger"] == 3
    f4, _ = _frame(rng, 4)
    st, msgs = step(st, f4)
    m = decode(msgs[0][1], "dots")
    assert m["seq"] == 2 and m["dropped"] == 0 and m["trigger"] == 3


def test_after_publish_runs_the_background_estimate_for_the_next_frame():
    """The automatic background is estimated after a frame is sent (from it), not inside the
    next due frame's step; the first frame is still estimated inline; without after_publish the
    detector estimates inside step, as before."""
    from capture_node.detect import BACKGROUND_EVERY, Detector, estimate_background

    rng = np.random.default_rng(3)
    frames = []
    for k in range(2 * BACKGROUND_EVERY + 2):
        img, _, _ = spots.render((120, 160), 4, rng, background_dn=10.0 + k)
        frames.append(Frame(k, k, img, 0))
    st = make_state("c1", 160, 120)  # automatic background and threshold
    inline = make_state("c1", 160, 120)
    calls = []
    real = st.detector._update_background
    st.detector._update_background = lambda f: (calls.append(len(calls)), real(f))
    for k, f in enumerate(frames):
        st, msgs = step(st, f)
        inline, m2 = step(inline, f)
        due_here = k % BACKGROUND_EVERY == 0
        src = f if k == 0 else frames[k - 1] if due_here else None
        if src is not None:  # the level in use for frame k came from this frame
            bg, sigma = estimate_background(src.image)
            assert st.detector.background_level == bg
        if due_here:
            assert inline.detector.background_level == estimate_background(f.image)[0]
        ref = Detector(160, 120, threshold=st.detector.threshold_level,
                       background=st.detector.background_level).detect(f.image)
        np.testing.assert_array_equal(decode(msgs[0][1], "dots")["dots"], ref)
        n_before = len(calls)
        after_publish(st, f)
        assert len(calls) - n_before == (1 if (k + 1) % BACKGROUND_EVERY == 0 else 0)
    assert len(calls) == 1 + (len(frames) - 1) // BACKGROUND_EVERY
    # a fixed background and threshold: nothing to estimate
    fixed = make_state("c1", 160, 120, threshold=20.0, background=8.0)
    for f in frames:
        fixed, _ = step(fixed, f)
        assert fixed.detector.refresh_background(f.image) is False


def test_upkeep_due_tells_the_frames_after_which_the_estimate_runs():
    """upkeep_due (the node defers those frames' upkeep to the quiet part of the period) is
    True after exactly the frames whose after_publish runs the background estimate, False for
    a fixed background and threshold."""
    from capture_node.detect import BACKGROUND_EVERY
    from capture_node.pipeline import upkeep_due

    rng = np.random.default_rng(4)
    frames = [Frame(k, k, spots.render((120, 160), 4, rng)[0], 0)
              for k in range(3 * BACKGROUND_EVERY + 3)]
    fixed_state = make_state("c1", 160, 120, threshold=20.0, background=8.0)
    for st in (make_state("c1", 160, 120), fixed_state):
        due, ran = [], []
        for k, f in enumerate(frames):
            st, _ = step(st, f)
            due.append(upkeep_due(st))
            ran.append(st.detector.refresh_background(f.image))
            assert upkeep_due(st) is False  # done: nothing left for this frame
            if k == 40:
                st.detector.restart_background()
        assert due == ran
        assert (sum(ran) >= 2) == (st is not fixed_state) and (sum(ran) == 0) == (st is fixed_state)


def test_step_payload_is_the_schema_encoding_byte_for_byte():
    """The pre-built dots map gives exactly what common.messages.encode (validated) gives."""
    from common.messages import encode

    rng = np.random.default_rng(5)
    st = make_state("c1", 160, 120, threshold=20.0, background=8.0, src="capture-c1")
    frames = [_frame(rng, 0)[0], Frame(7, 123_456_789_012, np.zeros((120, 160), np.uint8), 2),
              _frame(rng, 9, n=3)[0], Frame(10, 5, np.zeros((120, 160), np.uint16), 0)]
    for k, f in enumerate(frames):
        seq, dropped = st.seq, st.pending_dropped + f.dropped
        st, msgs = step(st, f, triggered=(k == 2))
        dots = decode(msgs[0][1], "dots")["dots"]
        want = encode("dots", "capture-c1", seq, f.t_ns, cam="c1", frame=f.index, width=160,
                      height=120, dots=dots, dropped=dropped, trigger=st.trigger)
        assert msgs[0][1] == want, k
    assert st.trigger == 9 and decode(msgs[0][1], "dots")["dots"].shape == (0, 3)


def test_step_rejects_non_native_or_odd_frames():
    st = make_state("c1", 16, 8, threshold=20.0, background=8.0)
    bad = [np.zeros((8, 16), ">u2"), np.zeros((8, 16), np.float32), np.zeros((16, 8), np.uint8),
           np.zeros((8, 16, 1), np.uint8), [[0] * 16] * 8]
    for k, img in enumerate(bad):
        st, msgs = step(st, Frame(k, k, img, 0))
        assert msgs == [] and st.bad_frames == k + 1, k
    st, msgs = step(st, Frame(9, 9, np.zeros((8, 16), np.uint8), 0))
    assert decode(msgs[0][1], "dots")["dropped"] == len(bad)


def test_step_caps_thousands_of_dots():
    rng = np.random.default_rng(1)
    st = make_state("c1", 320, 240, threshold=1.0, background=20.0, max_dots=64)
    img = rng.integers(0, 60, (240, 320)).astype(np.uint8)
    st, msgs = step(st, Frame(0, 0, img, 0))
    m = decode(msgs[0][1], "dots")
    assert m["dots"].shape == (64, 3)
    assert st.overflow_total > 1000 and "capped at max_dots=64" in st.last_error


@pytest.mark.parametrize("mode", ["gray8", "ycrcb8", "jpeg"])
def test_frame_publication_decimated(mode):
    rng = np.random.default_rng(2)
    st = make_state("c1", 160, 120, threshold=20.0, background=8.0, frames=mode,
                    frame_decimate=2)
    out = []
    for k in range(4):
        f, _ = _frame(rng, k)
        st, msgs = step(st, f)
        out += [(t, p, f.image) for t, p in msgs if t == "frame/c1"]
    assert len(out) == 2
    m = decode(out[0][1], "frame")
    assert m["encoding"] == mode and m["frame"] == 0
    gray, _ = decode_frame(m)
    assert gray.shape == (120, 160)
    tol = 0 if mode == "gray8" else 6
    assert np.abs(gray.astype(int) - out[0][2].astype(int)).mean() <= tol


class FakeDevice:
    """A camera that delivers frames, vanishes for a while, then comes back."""

    def __init__(self, clock, rng, vanish_at=5, vanish_for_s=1.0, fail_opens=2, period_s=0.01):
        self.clock, self.rng = clock, rng
        self.vanish_at, self.vanish_for_s, self.fail_opens = vanish_at, vanish_for_s, fail_opens
        self.period_s = period_s
        self.n = 0
        self.gone_until = None
        self.opened = 0
        self.is_open = False

    def open(self):
        from common.errors import DeviceError

        if self.gone_until is not None and (self.clock.t < self.gone_until or self.fail_opens):
            if self.fail_opens:
                self.fail_opens -= 1
            raise DeviceError("fake: no such device")
        self.opened += 1
        self.is_open = True

    def read(self):
        if not self.is_open:
            return False, None, None
        if self.n == self.vanish_at and self.gone_until is None:
            self.gone_until = self.clock.t + self.vanish_for_s
        if self.gone_until is not None and self.clock.t < self.gone_until:
            self.clock.t += 0.05  # a blocking read that times out
            return False, None, None
        self.clock.t += self.period_s
        self.n += 1
        img = spots.render((60, 80), 2, self.rng)[0]
        return True, img, int(round(self.clock.t * 1e9))

    def close(self):
        self.is_open = False


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t

    def sleep(self, s):
        self.t += s


def test_live_source_lost_backoff_and_resume():
    clock = FakeClock()
    dev = FakeDevice(clock, np.random.default_rng(3))
    src = LiveSource("fake:cam", dev, rate_hz=100.0, stall_s=0.2, backoff_s=(0.1, 0.2, 0.4),
                     clock=clock, now_ns=lambda: int(clock.t * 1e9), sleep=clock.sleep)
    st = make_state("c1", 80, 60, threshold=20.0, background=8.0)
    states, msgs = [], []
    for _ in range(2000):
        f = src.read()
        states.append(src.state)
        if f is not None:
            st, m = step(st, f)
            msgs += [decode(p, "dots") for _, p in m]
        if len(msgs) >= 12:
            break
    assert "lost" in states and states[-1] == "ok"
    assert src.lost_events == 1 and src.reopens == 1 and dev.opened == 2
    seqs = [m["seq"] for m in msgs]
    assert seqs == list(range(len(msgs)))  # consecutive across the outage
    gap = [m for m in msgs if m["dropped"] > 0]
    assert len(gap) == 1
    # about (vanish time + reopen time) * 100 Hz frames were lost; the counter jumped as much
    i = msgs.index(gap[0])
    assert gap[0]["frame"] - msgs[i - 1]["frame"] == gap[0]["dropped"] + 1
    assert gap[0]["dropped"] >= 100


def test_unreadable_device_raises_clear_error():
    from common.errors import DeviceError

    with pytest.raises(DeviceError, match="no such device"):
        open_source("v4l2:/dev/video-does-not-exist")


def test_sources_images_video_and_bad_input(tmp_path):
    from common.errors import InputError

    rng = np.random.default_rng(4)
    d = tmp_path / "img"
    d.mkdir()
    for i in range(4):
        cv2.imwrite(str(d / f"f{i}.png"), spots.render((48, 64), 2, rng)[0])
    (d / "f2.png").write_bytes(b"not a png")
    src = open_source(f"images:{d}/*.png", rate_hz=50.0)
    frames = list(src)
    assert [f.index for f in frames] == [0, 1, 3]
    assert [f.dropped for f in frames] == [0, 0, 1]
    assert frames[2].t_ns == 60_000_000
    with pytest.raises(InputError, match="no file matches"):
        open_source(f"images:{d}/*.jpg")
    bad = tmp_path / "corrupt.avi"
    bad.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(InputError, match="cannot open"):
        open_source(f"video:{bad}")
    with pytest.raises(InputError, match="unknown scheme"):
        open_source("ftp:x")
    # a real video
    path = str(tmp_path / "v.avi")
    vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48), False)
    for _ in range(5):
        vw.write(spots.render((48, 64), 2, rng)[0])
    vw.release()
    frames = list(open_source(f"video:{path}", rate_hz=30.0))
    assert len(frames) == 5 and frames[0].image.shape == (48, 64)


def _write_images(d, n, rng, shape=(120, 160)):
    d.mkdir(exist_ok=True)
    for i in range(n):
        cv2.imwrite(str(d / f"f{i:03d}.png"), spots.render(shape, 6, rng)[0])


def test_lumocap_detect_writes_valid_stream_and_continues(tmp_path, run_cli):
    rng = np.random.default_rng(5)
    _write_images(tmp_path / "img", 6, rng)
    out = tmp_path / "sess"
    cp = run_cli("detect", "--source", f"images:{tmp_path}/img/*.png", "--camera", "c1",
                 "--out", out, "--json", tmp_path / "s.json", timeout=120)
    assert "6 frames" in cp.stdout
    run_cli("detect", "--source", f"images:{tmp_path}/img/*.png", "--camera", "c1",
            "--out", out, timeout=120)
    from common.sessions import SessionReader

    msgs = list(SessionReader(out).messages("dots/c1", "dots"))
    assert [m["seq"] for m in msgs] == list(range(12))
    assert [m["frame"] for m in msgs] == list(range(12))
    assert all(len(m["dots"]) == 6 for m in msgs)
    if not CHECKER.is_file():
        pytest.skip(f"{CHECKER} is absent")
    cp = subprocess.run([sys.executable, str(CHECKER), str(out), "--camera", "c1", "--width",
                         "160", "--height", "120"], capture_output=True, text=True, timeout=60)
    assert cp.returncode == 0, cp.stdout + cp.stderr
    assert "0 violation(s), 0 warning(s)" in cp.stdout


def test_lumocap_detect_bad_input(tmp_path, run_cli):
    cp = run_cli("detect", "--source", f"video:{tmp_path}/none.avi", "--camera", "c1",
                 "--out", tmp_path / "s", check=False)
    assert cp.returncode == 2 and "no such file" in cp.stderr
    cp = run_cli("detect", "--source", "images:x", "--camera", "bad id", "--out",
                 tmp_path / "s", check=False)
    assert cp.returncode == 2 and "--camera" in cp.stderr


def _collect(ep, seconds, until=None):
    from common.transport import Subscriber

    out = []
    with Subscriber([ep], [""]) as sub:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            r = sub.recv(100)
            if r is None:
                continue
            m = decode(r[1])
            if m["kind"] == "status":  # keep the extra keys (last_error, overflow, ...)
                m = {**msgpack.unpackb(r[1], raw=False), **m}
            out.append((r[0], m))
            if until is not None and until(out):
                break
    return out


def test_node_process_publishes_and_stops_on_sigterm(tmp_path, endpoint, spawn_cli):
    rng = np.random.default_rng(6)
    _write_images(tmp_path / "img", 8, rng)
    ep = endpoint()
    p = spawn_cli("--camera", "c1", "--source", f"images:{tmp_path}/img/*.png", "--width",
                  "160", "--height", "120", "--fps", "100", "--pace", "--loop", "--publish", ep,
                  "--frames", "jpeg", "--frame-decimate", "10", "--latency-log",
                  tmp_path / "lat.npy", module="capture_node")
    got = _collect(ep, 30, until=lambda o: sum(t == "dots/c1" for t, _ in o) >= 150
                   and any(t.startswith("status/") for t, _ in o))
    assert p.poll() is None, p.stderr.read()
    p.send_signal(signal.SIGTERM)
    assert p.wait(10) == 0
    dots = [m for t, m in got if t == "dots/c1"]
    seqs = [m["seq"] for m in dots]
    assert len(dots) >= 150 and seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert all(len(m["dots"]) == 6 for m in dots)
    status = [m for t, m in got if t == "status/capture-c1"]
    assert status and status[-1]["state"] == "ok" and status[-1]["role"] == "capture"
    assert any(t == "frame/c1" for t, _ in got)
    # the latency log: every published frame's due time (on the 10 ms grid) and its
    # capture->publish time (positive, the same frames the exit line counts)
    log = np.load(tmp_path / "lat.npy")
    assert log.dtype == np.int64 and log.shape[1] == 4 and len(log) >= len(dots)
    assert np.all(np.diff(log[:, 0]) > 0) and np.all(log[:, 1] > 0)
    # split: capture->frame in hand, then the frame's path; its CPU time is a part of it
    assert np.all(log[:, 2] >= 0) and np.all(log[:, 2] < log[:, 1])
    assert np.all(log[:, 3] > 0) and np.median(log[:, 3]) <= np.median(log[:, 1] - log[:, 2])
    steps = np.diff(log[:, 0]) / 10_000_000
    assert np.allclose(steps, np.round(steps), atol=1e-6)
    assert f"capture-c1: {len(log)} frames" in p.stderr.read()


@pytest.mark.parametrize("scheme", ["v4l2", "v4l2cv"])
def test_node_with_missing_camera_reports_lost(tmp_path, endpoint, spawn_cli, scheme):
    # both camera backends, the ioctl one (v4l2:) and OpenCV's (v4l2cv:), start lost and retry
    ep = endpoint()
    p = spawn_cli("--camera", "c9", "--source", f"{scheme}:/dev/video-none", "--publish", ep,
                  module="capture_node")
    got = _collect(ep, 20, until=lambda o: any(t.startswith("status/") for t, _ in o))
    assert p.poll() is None
    p.send_signal(signal.SIGINT)
    assert p.wait(10) == 0
    status = [m for t, m in got if t == "status/capture-c9"]
    assert status and status[0]["state"] == "lost"
    assert "no such device" in status[0].get("last_error", "")


def test_node_bad_config_exits_2(tmp_path):
    bad = tmp_path / "s.toml"
    bad.write_text("[studio]\nname = 1\n")
    cp = subprocess.run([sys.executable, "-m", "capture_node", "--config", str(bad), "--camera",
                         "c1"], capture_output=True, text=True, timeout=60)
    assert cp.returncode == 2 and "name" in cp.stderr


@pytest.mark.skipif(importlib.util.find_spec("common.sim.frames") is None,
                    reason="simulator not available")
def test_sim_source_wraps_simulator():
    try:
        src = open_source("sim:builtin:wand?seconds=0.1", camera="cam1")
    except Exception as e:  # the simulator's rig may name cameras differently
        pytest.skip(f"simulator spec not accepted: {e}")
    frames = list(src)
    assert frames and frames[0].image.dtype == np.uint8
    assert frames[1].t_ns - frames[0].t_ns == pytest.approx(1e9 / src.rate_hz, abs=2)


class FakeCapture:
    """Stands in for cv2.VideoCapture(path, cv2.CAP_V4L2): records the properties set."""

    instances = []

    def __init__(self, path, api):
        self.path, self.api = path, api
        self.props = {}
        self.frames = 0
        self.released = False
        FakeCapture.instances.append(self)

    def isOpened(self):
        return True

    def set(self, prop, value):
        self.props[prop] = value
        return True

    def get(self, prop):
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            return self.props.get(prop, 0)
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return self.props.get(prop, 0)
        if prop == cv2.CAP_PROP_POS_MSEC:  # driver timestamp: CLOCK_MONOTONIC, 2 ms ago
            return (time.clock_gettime_ns(time.CLOCK_MONOTONIC) - 2_000_000) / 1e6
        return 0.0

    def read(self):
        self.frames += 1
        w = int(self.props[cv2.CAP_PROP_FRAME_WIDTH])
        h = int(self.props[cv2.CAP_PROP_FRAME_HEIGHT])
        return True, np.full((h, w), 9, np.uint8)

    def release(self):
        self.released = True


def test_v4l2_device_sets_properties_and_converts_timestamps(monkeypatch, tmp_path):
    from capture_node.sources import V4L2Device

    dev_path = tmp_path / "video0"
    dev_path.write_bytes(b"")
    monkeypatch.setattr(cv2, "VideoCapture", FakeCapture)
    d = V4L2Device(str(dev_path), 320, 240, 120.0, "GREY", exposure=50.0, gain=2.0)
    d.open()
    cap = FakeCapture.instances[-1]
    assert cap.api == cv2.CAP_V4L2
    assert cap.props[cv2.CAP_PROP_FOURCC] == cv2.VideoWriter_fourcc(*"GREY")
    assert cap.props[cv2.CAP_PROP_FPS] == 120.0
    assert cap.props[cv2.CAP_PROP_EXPOSURE] == 50.0 and cap.props[cv2.CAP_PROP_GAIN] == 2.0
    ok, img, t_ns = d.read()
    assert ok and img.shape == (240, 320)
    # the buffer timestamp (2 ms before now on CLOCK_MONOTONIC) as CLOCK_REALTIME
    assert abs((time.time_ns() - t_ns) - 2_000_000) < 5_000_000
    d.close()
    assert cap.released
    src = LiveSource(f"v4l2:{dev_path}", V4L2Device(str(dev_path), 320, 240, 120.0), 120.0)
    f = src.read()
    assert f.index == 0 and f.image.shape == (240, 320) and f.dropped == 0
    from common.errors import InputError

    with pytest.raises(InputError, match="pixel_format"):
        V4L2Device(str(dev_path), 320, 240, 120.0, "RGB3")


def test_heartbeat_is_due_agrees_with_due():
    """The node builds its status extras only when is_due() says the 1 Hz status is due."""
    from common.transport import Heartbeat

    hb = Heartbeat("capture-c1", "capture", interval_s=1.0)
    t = time.monotonic() + 10.0
    assert hb.is_due(t) and hb.due(t) is not None
    assert not hb.is_due(t + 0.5) and hb.due(t + 0.5) is None
    assert hb.is_due(t + 1.0) and hb.due(t + 1.0) is not None


def test_paced_source_keeps_four_buffers_and_stamps_due_times(tmp_path):
    """A paced offline source is a camera: frames on the 1/fps grid, a reader more than
    BUFFERS frames late loses the oldest ones (counted in ``dropped``), then catches up."""
    from capture_node.__main__ import BUFFERS, PacedSource

    _write_images(tmp_path / "img", 3, np.random.default_rng(8))
    src = PacedSource(open_source(f"images:{tmp_path}/img/*.png", width=160, height=120,
                                  fps=50, rate_hz=50), 50, loop=True)
    f0 = src.read()
    assert f0.index == 0 and f0.dropped == 0 and f0.t_ns == src.t0
    time.sleep(0.3)  # 15 frame periods
    late = src.read()
    gap = late.index - f0.index - 1
    assert gap >= 15 - BUFFERS - 3 and late.dropped == gap and src.lost == gap
    assert late.t_ns == src.t0 + round(late.index * 1e9 / 50)
    nxt = src.read()
    assert nxt.index == late.index + 1 and nxt.dropped == 0
    assert time.time_ns() >= nxt.t_ns  # never delivered before it is due
    assert nxt.image is src.frames[nxt.index % 3].image  # pre-loaded, no copy per frame


def test_sched_slice_keeps_nice_and_policy():
    """The node's scheduler hint must not undo a `nice` it was started with."""
    code = ("import os; n = os.nice(3); import capture_node.__main__ as m; "
            "m._set_sched_slice(200_000); "
            "sl = [l.split(':')[1].strip() for l in open('/proc/self/sched') if 'se.slice' in l]; "
            "print(os.getpriority(os.PRIO_PROCESS, 0) - n, os.sched_getscheduler(0), *sl)")
    if not sys.platform.startswith("linux"):
        pytest.skip("Linux only")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout.split()
    assert out[0] == "0" and int(out[1]) == 0  # the nice it had, still SCHED_OTHER
    if len(out) > 2 and tuple(map(int, os.uname().release.split(".")[:2])) >= (6, 12):
        assert out[2] == "200000"  # the EEVDF slice asked for


_RT_CHILD = """
import logging, os, sys, threading, time
logging.basicConfig(level=logging.WARNING, stream=sys.stdout, format="%(levelname)s %(message)s")
cap_eff = int([l for l in open("/proc/self/status") if l.startswith("CapEff")][0].split()[1], 16)
go = threading.Event()
th = threading.Thread(target=go.wait, daemon=True)
th.start()
from common.transport import Publisher, set_realtime
set_realtime(10, reset_on_fork=False)  # as capture_node.__main__.run does
pub = Publisher("tcp://127.0.0.1:0", bind="tcp://127.0.0.1:*")  # starts the ZeroMQ threads
time.sleep(0.2)  # they set their own policy as they start
io = []
for t in os.listdir("/proc/self/task"):
    if open(f"/proc/self/task/{t}/comm").read().startswith("ZMQbg"):
        io.append((os.sched_getscheduler(int(t)), os.sched_getparam(int(t)).sched_priority))
print("RESULT", os.sched_getscheduler(0), os.sched_getscheduler(th.native_id),
      os.sched_getparam(0).sched_priority, (cap_eff >> 23) & 1,
      os.sched_getparam(th.native_id).sched_priority, len(io), min(io)[0], min(io)[1],
      max(io)[0], max(io)[1])
pub.close()
go.set()
"""


def _realtime_child(rtprio: int | None):
    """The capture node's set_realtime(10) in a child without CAP_SYS_NICE (dropped from root's bounding set) and
    RLIMIT_RTPRIO = rtprio (None: as this process is): (stdout lines, RESULT fields)."""
    import ctypes
    import resource

    def pre():
        resource.setrlimit(resource.RLIMIT_RTPRIO, (rtprio, rtprio))
        if os.geteuid() == 0:  # root: no CAP_SYS_NICE after the exec
            ctypes.CDLL(None, use_errno=True).prctl(24, 23, 0, 0, 0)  # PR_CAPBSET_DROP

    cp = subprocess.run([sys.executable, "-c", _RT_CHILD], capture_output=True, text=True,
                        timeout=60, preexec_fn=None if rtprio is None else pre)
    assert cp.returncode == 0, cp.stderr
    res = [ln.split()[1:] for ln in cp.stdout.splitlines() if ln.startswith("RESULT")]
    assert res, cp.stdout
    return cp.stdout, [int(v) for v in res[0]]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SCHED_FIFO: Linux")
def test_realtime_without_privilege_warns_and_runs_normal():
    """--realtime without CAP_SYS_NICE or an RLIMIT_RTPRIO: a warning and normal priority for
    every thread; the node goes on."""
    try:
        out, (pol, pol_thread, prio, has_cap, *io) = _realtime_child(0)
    except (subprocess.SubprocessError, OSError) as e:
        pytest.skip(f"cannot set up the unprivileged child: {e}")
    if has_cap:
        pytest.skip("the child kept CAP_SYS_NICE")
    assert (pol, pol_thread, prio) == (os.SCHED_OTHER, os.SCHED_OTHER, 0)
    assert io[1] >= 1 and (io[2], io[3], io[4], io[5]) == (os.SCHED_OTHER, 0, os.SCHED_OTHER, 0)
    assert "WARNING --realtime 10:" in out and "the node runs at normal priority" in out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SCHED_FIFO: Linux")
def test_realtime_with_rlimit_rtprio_runs_fifo_unprivileged():
    """With RLIMIT_RTPRIO >= the priority (the deploy unit's LimitRTPRIO=10) a node without
    CAP_SYS_NICE gets SCHED_FIFO for all its threads, its ZeroMQ I/O threads included, without
    a warning."""
    import resource

    if resource.getrlimit(resource.RLIMIT_RTPRIO)[1] < 10 and os.geteuid() != 0:
        pytest.skip("RLIMIT_RTPRIO hard limit below 10")
    try:
        out, (pol, pol_thread, prio, has_cap, *io) = _realtime_child(10)
    except subprocess.SubprocessError as e:  # e.g. a container without CAP_SYS_RESOURCE
        pytest.skip(f"cannot raise RLIMIT_RTPRIO to 10 here: {e}")
    if has_cap:
        pytest.skip("the child kept CAP_SYS_NICE")
    assert "WARNING" not in out
    assert (pol, pol_thread, prio, io[0]) == (os.SCHED_FIFO, os.SCHED_FIFO, 10, 10)
    assert io[1] >= 1 and (io[2], io[3], io[4], io[5]) == (os.SCHED_FIFO, 10, os.SCHED_FIFO, 10)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SCHED_FIFO: Linux")
def test_realtime_gives_the_zeromq_io_threads_the_loops_priority():
    """set_realtime(10) with the privilege (this process's): the loop, the threads already
    there and the ZeroMQ I/O threads started after it all run SCHED_FIFO 10 (the I/O threads one
    above the loop were measured and not kept: docs/realtime.md)."""
    out, (pol, pol_thread, prio, has_cap, *io) = _realtime_child(None)
    if pol != os.SCHED_FIFO:
        pytest.skip("no privilege for SCHED_FIFO here")
    assert (pol_thread, prio, io[0]) == (os.SCHED_FIFO, 10, 10)
    assert io[1] >= 1 and (io[2], io[3], io[4], io[5]) == (os.SCHED_FIFO, 10, os.SCHED_FIFO, 10)
    assert "WARNING" not in out


def test_node_bad_realtime_priority_exits_2(tmp_path):
    cp = subprocess.run([sys.executable, "-m", "capture_node", "--camera", "c1", "--source",
                         f"images:{tmp_path}/*.png", "--realtime", "200"],
                        capture_output=True, text=True, timeout=60)
    assert cp.returncode == 2 and "--realtime 200: expected a priority 1-99" in cp.stderr
