"""Live soak of ``reconstruct-node``: 4 camera streams at the studio rate, every ``markers/`` timed.

``python -m reconstruct_node.soak --seconds 300 [--source capture|replay] [--json F] [--png F]``

``--source capture`` (the default, the issue's "alongside 4 capture nodes"): four
real ``capture-node`` processes render and detect the demo's walk live (``sim:
builtin:walk`` seed 7, the default 160° arc rig, 640×480 at 60 Hz, one shared
``epoch_ns`` so they watch the same scene, as ``lumocap demo`` does) and
``reconstruct-node`` (its own process, true rig calibration, timestamp sync)
reconstructs them.  The latency is the node's ``latency_ns`` = publish time −
newest contributing capture ``t_ns`` (the frame's exposure time), so it includes
the capture nodes' own detect-and-publish delay.  The processes run as the deploy units
run them (``--realtime``, the default: capture nodes SCHED_FIFO 10, reconstruct-node 20, each
set after its start-up; ``--no-realtime``: all at normal priority).

``--source replay``: the dots of the same walk simulated once (0.1 px noise,
occlusion) and published by this process for all cameras at once, looping the
take, with a trigger (no capture nodes; the node's own cost only).

The soak listens to every ``status/`` (the node's ``skipped``/``lost``/``late``/
``incomplete`` and its latency breakdown, the capture nodes' own latency) and, capture
mode, runs every process with ``--latency-log``: after the run it joins the capture nodes'
logs (each frame's publish time) with the node's (each message's read time, each frame's
release/step/send times) by capture time, which gives the frame accounting (``frames_sent``
= studio frames some camera published in the window) and the split of every frame's latency
(``split``: cameras' publish, publish -> read by the node, in the node) with no cost while it
runs.  ``--watch-dots`` also subscribes the soak to the cameras' ``dots/`` and decodes them
as they come (capture -> delivered to a second listener; off by default: 4 more receptions
and decodes in this process at the frame's critical moment, on the same cores).  It prints progress every
10 s to stderr and a final JSON summary to stdout (p50/p99/max latency, per-minute
p99, frames sent/received, skipped/lost, load average); ``--json``/``--png`` write
it and a latency plot.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zmq

from capture_node.soak import DEPLOY_RT

WALK_SEED = 7


def _status(payload: bytes) -> dict:
    """A validated ``status`` message with its extra keys (frames, skipped, lost, ...)."""
    import msgpack

    from common.messages import decode

    m = dict(decode(payload, "status"))
    extra = msgpack.unpackb(payload, raw=False)
    m.update({k: v for k, v in extra.items() if k not in m})
    return m


def _env() -> dict:
    root = str(Path(__file__).resolve().parents[1])
    pp = os.environ.get("PYTHONPATH")
    return dict(os.environ, PYTHONUNBUFFERED="1",
                PYTHONPATH=root + (os.pathsep + pp if pp else ""))


class _Log:
    """Everything received: markers latency/time, dots per camera, last status per node."""

    def __init__(self, t0_ns: int):
        self.t0_ns = t0_ns
        self.lat: list[float] = []
        self.labelled: list[int] = []  # labelled markers per published frame
        self.recv_s: list[float] = []
        self.lat_here: list[float] = []  # capture -> markers received here (ms)
        self.t_markers: list[int] = []  # their t_ns (newest contributing capture)
        self.dots: dict[str, set] = {}
        # capture t_ns -> when this process received the newest camera message of that time:
        # the cameras' capture -> delivered to an idle listener, the reference for the node's
        # own capture -> read (the difference is the node's loop and scheduling)
        self.dots_here: dict[int, int] = {}
        self.dots_lat: dict[str, list] = {}  # per camera: capture -> received here (ms)
        self.status: dict[str, dict] = {}
        self.load: list[float] = []
        self.base: dict = {}  # node counters at the start of the measured window
        self.log_split: dict | None = None  # capture mode: split from the processes' logs

    def start_window(self) -> None:
        """Forget what came before now (start-up); the node's counters so far become the base."""
        self.t0_ns = time.time_ns()
        self.lat, self.recv_s, self.labelled = [], [], []
        self.lat_here, self.t_markers = [], []
        self.dots = {c: set() for c in self.dots}
        self.dots_here, self.dots_lat = {}, {c: [] for c in self.dots_lat}
        self.base = dict(self.status.get("reconstruct", {}))

    def take(self, got) -> None:
        from common.messages import decode

        if got is None:
            return
        tp, payload = got
        now = time.time_ns()
        if tp.startswith("markers/"):
            m = decode(payload, "markers")
            self.lat.append(m["latency_ns"] / 1e6)
            self.lat_here.append((now - m["t_ns"]) * 1e-6)
            self.t_markers.append(int(m["t_ns"]))
            self.recv_s.append((now - self.t0_ns) * 1e-9)
            self.labelled.append(int(np.isfinite(np.asarray(m["xyz_m"])[:, 0]).sum()))
        elif tp.startswith("dots/"):
            m = decode(payload, "dots")
            self.dots.setdefault(m["cam"], set()).add(int(m["frame"]))
            t = int(m["t_ns"])
            self.dots_here[t] = max(self.dots_here.get(t, 0), now)
            self.dots_lat.setdefault(m["cam"], []).append((now - t) * 1e-6)
        elif tp.startswith("status/"):
            s = _status(payload)
            self.status[s["src"]] = s


#: SCHED_FIFO priorities of the deploy units (deploy/capture-node@.service,
#: deploy/reconstruct-node.service): the node above the capture nodes
CAPTURE_RT, NODE_RT = DEPLOY_RT, 20


def node_args(args) -> list:
    """reconstruct-node's arguments: the deployed --realtime unless --no-realtime, then
    --node-arg (a later option wins)."""
    return (["--realtime", str(NODE_RT)] if args.realtime else []) + list(args.node_arg)


def capture_args(args) -> list:
    """Every capture-node's arguments: the deployed --realtime unless --no-realtime, then
    --capture-arg."""
    return (["--realtime", str(CAPTURE_RT)] if args.realtime else []) + list(args.capture_arg)


def _studio(tmp: Path, cams, ports, node_port, rate, source_specs) -> Path:
    from common.calibration import Calibration, save_calibration
    from common.demo import studio_toml

    save_calibration(Calibration(cams), tmp / "cal.toml")
    text = studio_toml({"name": "soak", "rate_hz": float(rate)},
                       [{"id": c.id, "source": source_specs[i],
                         "publish": f"tcp://127.0.0.1:{ports[i]}", "fps": float(rate)}
                        for i, c in enumerate(cams)],
                       reconstruct={"publish": f"tcp://127.0.0.1:{node_port}",
                                    "calibration": str(tmp / "cal.toml")})
    (tmp / "studio.toml").write_text(text)
    return tmp / "studio.toml"


def _start_node(studio: Path, seconds: float, tmp: Path, nice: int = 0,
                extra: list | None = None, latency_log: Path | None = None) -> subprocess.Popen:
    log_arg = ["--latency-log", str(latency_log)] if latency_log else []
    return subprocess.Popen([sys.executable, "-m", "reconstruct_node", "--config", str(studio),
                             "--max-seconds", str(seconds), "--nice", str(nice),
                             *log_arg, *(extra or [])],
                            stdout=open(tmp / "reconstruct-node.log", "w"),
                            stderr=subprocess.STDOUT, env=_env())


def _wait_status(sub, log: _Log, node: str, proc, timeout_s: float) -> None:
    t_end = time.monotonic() + timeout_s
    while node not in log.status and time.monotonic() < t_end:
        log.take(sub.recv(200))
        if proc.poll() is not None:
            raise SystemExit(f"{node} exited ({proc.returncode})")
    if node not in log.status:
        raise SystemExit(f"{node}: no status within {timeout_s:.0f} s")


def _progress(log: _Log, t_s: float, total_s: float, sent: int) -> None:
    a = np.array(log.lat[-600:]) if log.lat else np.array([np.nan])
    st = log.status.get("reconstruct", {})
    w = {k: (st.get(k) or 0) - (log.base.get(k) or 0) for k in ("skipped", "lost", "incomplete")}
    parts = " ".join(f"{k} {st.get(k + '_p50_ms', float('nan')):.1f}/"
                     f"{st.get(k + '_p99_ms', float('nan')):.1f}"
                     for k in ("capture_to_arrival", "read_wait", "release", "queue", "step"))
    print(f"soak {t_s:.0f}/{total_s:.0f} s: {len(log.lat)}/{sent} markers, last-10s p50 "
          f"{np.median(a):.2f} ms p99 {np.percentile(a, 99):.2f} ms; skipped "
          f"{w['skipped']} lost {w['lost']} incomplete {w['incomplete']}; node p50/p99 ms: "
          f"{parts}; load {os.getloadavg()[0]:.2f}", file=sys.stderr, flush=True)


def run_capture(args, tmp: Path, log_holder: list) -> dict:
    """4 capture-node processes (sim: walk) -> reconstruct-node; the soak listens."""
    from common.demo import walk_source
    from common.sim.rig import default_rig
    from common.transport import Subscriber, free_port

    cams = default_rig(args.cameras).cameras
    ports = [free_port() for _ in cams]
    node_port = free_port()
    specs = [walk_source(args.seconds + 60, args.cameras, "EPOCH", WALK_SEED) for _ in cams]
    procs: dict[str, subprocess.Popen] = {}
    sub = Subscriber([f"tcp://127.0.0.1:{node_port}"] + [f"tcp://127.0.0.1:{p}" for p in ports],
                     ["markers/", "status/", "dots/"])
    try:
        # the node first (its subscribers connect before the cameras publish), then the
        # cameras with scene time 0 far enough ahead for them to load their kernels
        studio0 = _studio(tmp, cams, ports, node_port, args.rate, [s.replace("EPOCH", "0")
                                                                  for s in specs])
        # its time limit covers the longest wait for the cameras below, and the run
        wait_s = max(300.0, 3 * args.startup)
        procs["reconstruct"] = _start_node(studio0, args.seconds + wait_s + 360, tmp,
                                           args.node_nice, node_args(args), tmp / "node-lat.npz")
        log = _Log(time.time_ns())
        log_holder.append(log)
        _wait_status(sub, log, "reconstruct", procs["reconstruct"], 300)
        epoch_ns = time.time_ns() + int(args.startup * 1e9)
        studio = _studio(tmp, cams, ports, node_port, args.rate,
                         [s.replace("EPOCH", str(epoch_ns)) for s in specs])
        for c in cams:
            procs[c.id] = subprocess.Popen(
                [sys.executable, "-m", "capture_node", "--config", str(studio), "--camera", c.id,
                 "--latency-log", str(tmp / f"capture-{c.id}-lat.npy"), *capture_args(args)],
                stdout=open(tmp / f"capture-{c.id}.log", "w"), stderr=subprocess.STDOUT,
                env=_env())
        # the measured window starts when every camera publishes (a capture node may take
        # long to start: a cold numba compile after its code changed); counters before it
        # (start-up) are subtracted
        t_end = time.monotonic() + wait_s
        while len(log.dots) < len(cams) and time.monotonic() < t_end:
            log.take(sub.recv(100))
            dead = [n for n, p in procs.items() if p.poll() is not None]
            if dead:
                raise SystemExit(f"exited early: {dead} (logs in {tmp})")
        if len(log.dots) < len(cams):
            raise SystemExit(f"only cameras {sorted(log.dots)} published (logs in {tmp})")
        if not args.watch_dots:  # the capture nodes' and the node's logs count the frames
            sub.sock.setsockopt(zmq.UNSUBSCRIBE, b"dots/")
        log.start_window()
        t0_ns = log.t0_ns
        t_stop = t0_ns + int(args.seconds * 1e9)
        next_report = 10.0
        while time.time_ns() < t_stop:
            log.take(sub.recv(100))
            t_s = (time.time_ns() - t0_ns) * 1e-9
            if t_s >= next_report:
                log.load.append(os.getloadavg()[0])
                sent = (len(set().union(*log.dots.values())) if args.watch_dots
                        else _node_frames(log))
                _progress(log, t_s, args.seconds, sent)
                next_report += 10.0
            dead = [n for n, p in procs.items() if p.poll() is not None]
            if dead:
                raise SystemExit(f"exited early: {dead} (logs in {tmp})")
        # stop the cameras, then let the node publish what it holds and its last status
        for c in cams:
            procs[c.id].send_signal(signal.SIGINT)
        t_end = time.monotonic() + 3
        while time.monotonic() < t_end:
            log.take(sub.recv(100))
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        sub.close()
    out = {"source": "capture", "watch_dots": bool(args.watch_dots),
           "window_ns": [t0_ns, t_stop]}  # the logs (in "logs") can be read again
    logs = _read_logs(tmp, cams)
    if logs is not None:
        out.update(log_counts(log, *logs, t0_ns, t_stop))
        log.log_split = log_split(log, *logs, t0_ns, t_stop)
    if args.watch_dots:
        out["dots_watch"] = capture_counts(log)
        if logs is None:
            out.update(out["dots_watch"])
    return out


def _node_frames(log: "_Log") -> int:
    """Frames the node published in the window so far (its status)."""
    st = log.status.get("reconstruct", {})
    return int((st.get("frames") or 0) - (log.base.get("frames") or 0))


def _capture_nodes(log: "_Log") -> dict:
    """The capture nodes' own latency and drops (their last status)."""
    return {n: {k: s.get(k) for k in ("latency_p50_ms", "latency_p99_ms", "dropped", "frames")}
            for n, s in log.status.items() if n.startswith("capture")}


def _read_logs(tmp: Path, cams):
    """The capture nodes' ``--latency-log`` ({cam: (N, 4)}) and the node's (reads, frames, cam
    ids), or None when one is missing (a process killed before it wrote it)."""
    try:
        cap = {c.id: np.load(tmp / f"capture-{c.id}-lat.npy") for c in cams}
        z = np.load(tmp / "node-lat.npz")
        return cap, z["reads"], z["frames"], [str(c) for c in z["cams"]]
    except (OSError, KeyError, ValueError) as e:
        print(f"soak: latency logs incomplete ({e}): no log-based counts", file=sys.stderr)
        return None


def _published(cap: dict, t0_ns: int, t_stop: int) -> dict:
    """{(t_ns, cam): publish ns} of the messages the cameras sent in the window."""
    out = {}
    for cam, a in cap.items():
        if not len(a):
            continue
        pub = a[:, 0] + a[:, 1]
        sel = (pub >= t0_ns) & (pub < t_stop)
        for t, p in zip(a[sel, 0].tolist(), pub[sel].tolist()):
            out[(t, cam)] = p
    return out


def log_counts(log: "_Log", cap: dict, reads, frames, cam_ids, t0_ns: int,
               t_stop: int) -> dict:
    """Capture mode's frame accounting from the processes' own logs (see
    :func:`capture_counts` for the meaning; here "sent" = published by a capture node in the
    window, by its own clock, and "read" = read by the node)."""
    pub = _published(cap, t0_ns, t_stop)
    sent: dict[int, set] = {}
    for t, cam in pub:
        sent.setdefault(t, set()).add(cam)
    per_cam = {c: sum(1 for (_, cc) in pub if cc == c) for c in sorted(cap)}
    read = {(int(t), cam_ids[int(i)]) for t, i, _ in reads.tolist() if 0 <= i < len(cam_ids)}
    return {"frames_sent": len(sent),
            "frames_not_published": len(set(sent) - set(log.t_markers)),
            "frames_all_cameras": sum(len(v) == len(cap) for v in sent.values()),
            "frames_sent_per_camera": per_cam,
            "messages_sent_not_read_by_node": len(set(pub) - read),
            "capture_nodes": _capture_nodes(log)}


def log_split(log: "_Log", cap: dict, reads, frames, cam_ids, t0_ns: int,
              t_stop: int) -> dict:
    """Every frame's latency split from the logs (ms, p50/p99 over the window's frames):
    ``cameras_publish``: capture -> sent by each capture node (its clock after the send
    returned: a reader preempting it right after the send can read the message "before" it),
    split into ``cameras_wake_up``, ``cameras_path`` and ``cameras_path_cpu``; ``newest_camera_publish``:
    capture -> the last of a frame's cameras sent; ``publish_to_read``: a message's send by its
    capture node -> its read by the node's loop (zmq, both processes' wake-ups, the node's
    busy time), per camera and for all; ``newest_publish_to_last_read``: the frame's last
    camera send -> its last message read (not always the same camera's); ``capture_to_last_read``,
    ``last_read_to_sent`` (release, queue, step, encode and send in the node) and ``latency``
    (capture -> sent, the node's latency_ns) of the same frames."""
    pub = _published(cap, t0_ns, t_stop)
    ms = 1e-6
    per_cam: dict[str, list] = {c: [] for c in sorted(cap)}
    for t, i, r in reads.tolist():
        c = cam_ids[int(i)] if 0 <= i < len(cam_ids) else None
        p = pub.get((t, c))
        if p is not None:
            per_cam[c].append((r - p) * ms)
    newest: dict[int, int] = {}
    for (t, _), p in pub.items():
        newest[t] = max(newest.get(t, 0), p)
    if len(frames) and newest:
        fr = frames[np.isin(frames[:, 0], np.fromiter(newest, np.int64, len(newest)))]
    else:
        fr = frames[:0]
    t, last, sent = fr[:, 0], fr[:, 2], fr[:, 6]
    nw = np.array([newest[int(x)] for x in t], np.int64)
    win = {c: a[(a[:, 0] + a[:, 1] >= t0_ns) & (a[:, 0] + a[:, 1] < t_stop)]
           for c, a in sorted(cap.items()) if len(a)}
    out = {"cameras_publish": {c: _p(a[:, 1] * ms) for c, a in win.items()},
           # of it: due -> frame in hand (the capture loop's wake-up), in hand -> sent (the
           # frame's path, wall) and that path's CPU (wall - CPU: waiting for a core)
           "cameras_wake_up": {c: _p(a[:, 2] * ms) for c, a in win.items()},
           "cameras_path": {c: _p((a[:, 1] - a[:, 2]) * ms) for c, a in win.items()},
           "cameras_path_cpu": {c: _p(a[:, 3] * ms) for c, a in win.items()},
           "newest_camera_publish": _p((nw - t) * ms),
           "publish_to_read": {c: _p(v) for c, v in per_cam.items()},
           "publish_to_read_all": _p([x for v in per_cam.values() for x in v]),
           "newest_publish_to_last_read": _p((last - nw) * ms),
           "capture_to_last_read": _p((last - t) * ms),
           "last_read_to_sent": _p((sent - last) * ms),
           "latency": _p((sent - t) * ms)}
    return out


def capture_counts(log: "_Log") -> dict:
    """Capture mode's frame accounting over the measured window.

    ``frames_sent``: studio frames at least one camera delivered (the cameras' frame counters
    count scene frames from the shared epoch): what the node could publish; the rest were
    dropped by every capture node (machine too slow to render/detect), not by reconstruct-node.
    ``frames_not_published``: of those, the ones with no ``markers/`` message, matched by
    capture time (the cameras share one epoch: a studio frame's dots all carry the same t_ns,
    and its markers the newest of them), so a frame whose dots came just before the window
    opened and whose markers just after is neither sent nor missing.
    """
    any_cam = len(set().union(*log.dots.values())) if log.dots else 0
    return {"frames_sent": any_cam,
            "frames_not_published": len(set(log.dots_here) - set(log.t_markers)),
            "frames_all_cameras":
            len(set.intersection(*log.dots.values())) if log.dots else 0,
            "frames_sent_per_camera": {k: len(v) for k, v in sorted(log.dots.items())},
            "capture_nodes": _capture_nodes(log)}


def run_replay(args, tmp: Path, log_holder: list) -> dict:
    """This process publishes the simulated dots of every camera at once (looping the take)."""
    from common.messages import encode
    from common.sim.actors import make_actor
    from common.sim.rig import default_rig
    from common.transport import Publisher, Subscriber, free_port

    from .simdots import project_dots

    cams = default_rig(args.cameras).cameras
    xyz = make_actor("builtin:walk", seconds=args.take_seconds, rate_hz=args.rate,
                     rng=WALK_SEED).xyz_m
    frames, _ = project_dots(cams, xyz, noise_px=0.1, occlude=True, seed=1)
    ports = [free_port() for _ in cams]
    node_port = free_port()
    studio = _studio(tmp, cams, ports, node_port, args.rate, ["sim:x"] * len(cams))
    pubs = [Publisher(f"tcp://127.0.0.1:{p}") for p in ports]
    sub = Subscriber([f"tcp://127.0.0.1:{node_port}"], ["markers/", "status/"])
    proc = _start_node(studio, args.seconds + 60, tmp, args.node_nice, node_args(args))
    sent = 0
    try:
        log = _Log(time.time_ns())
        log_holder.append(log)
        _wait_status(sub, log, "reconstruct", proc, 300)
        time.sleep(0.3)
        period = 1.0 / args.rate
        t0 = time.monotonic()
        log.start_window()
        n = int(args.seconds * args.rate)
        next_report = 10.0
        for k in range(n):
            target = t0 + k * period
            while True:  # receive while waiting for the next capture time
                dt = target - time.monotonic()
                got = sub.recv(max(0, int(dt * 1000))) if dt > 0.001 else sub.recv(0)
                if got is not None:
                    log.take(got)
                    continue
                if time.monotonic() >= target:
                    break
            fr = frames[k % len(frames)]
            t_ns = time.time_ns()
            for c, cam in enumerate(cams):
                uv = fr[c]
                d = np.concatenate([uv, np.full((len(uv), 1), 200.0)], axis=1).astype("<f4")
                pubs[c].send(f"dots/{cam.id}", encode(
                    "dots", f"capture-{cam.id}", k, t_ns, cam=cam.id, frame=k, width=cam.width,
                    height=cam.height, dots=d, dropped=0, trigger=0))
            sent += 1
            if k * period >= next_report:
                log.load.append(os.getloadavg()[0])
                _progress(log, k * period, args.seconds, sent)
                next_report += 10.0
        t_end = time.monotonic() + 3
        while time.monotonic() < t_end:
            log.take(sub.recv(100))
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        for p in pubs:
            p.close()
        sub.close()
    return {"source": "replay", "frames_sent": sent}


def _p(a) -> dict:
    a = np.asarray(a, float)
    if not a.size:
        return {}
    p50, p99 = np.percentile(a, (50, 99))
    return {"p50": round(float(p50), 3), "p99": round(float(p99), 3), "n": int(a.size)}


#: the node's own parts of its latency (status, last 1000 frames), in order
NODE_PARTS = ("capture_to_arrival", "read_wait", "camera_spread", "release", "queue", "step",
              "step_cpu", "publish", "in_node")


def split(log: _Log) -> dict:
    """Where the latency goes (ms, p50/p99): the cameras (their own capture -> publish from
    their status, and capture -> delivered to this idle process, per camera and for the
    newest camera of each studio frame), the node's parts (its status: capture -> read by its
    loop, of which read_wait is the loop's busy time, then release, queue, step, publish),
    and capture -> markers received here.  The node's capture -> read minus the newest
    camera's capture -> delivered here is what the node's loop and scheduling add."""
    out: dict = {}
    caps = {n: (s.get("latency_p50_ms"), s.get("latency_p99_ms"))
            for n, s in log.status.items() if n.startswith("capture")}
    if caps:
        out["capture_nodes_publish_p50_p99_ms"] = caps
    if log.dots_lat:
        out["capture_to_delivered_per_camera"] = {c: _p(v) for c, v in sorted(log.dots_lat.items())}
    if log.dots_here and log.t_markers:
        d = [(log.dots_here[t] - t) * 1e-6 for t in log.t_markers if t in log.dots_here]
        out["capture_to_delivered_newest_camera"] = _p(d)
    st = log.status.get("reconstruct", {})
    out["node"] = {k: {"p50": st.get(f"{k}_p50_ms"), "p99": st.get(f"{k}_p99_ms")}
                   for k in NODE_PARTS if f"{k}_p50_ms" in st}
    out["capture_to_markers_received_here"] = _p(log.lat_here)
    if log.log_split is not None:
        out["from_logs"] = log.log_split
    return out


def summary(args, log: _Log, extra: dict) -> dict:
    a = np.array(log.lat) if log.lat else np.array([np.nan])
    rt = np.array(log.recv_s)
    per_min = []
    for i in range(int(np.ceil(args.seconds / 60))):
        sel = (rt >= 60 * i) & (rt < 60 * (i + 1))
        if sel.any():
            per_min.append(round(float(np.percentile(a[sel], 99)), 2))
    st = log.status.get("reconstruct")
    counters = ("dropped", "rejected", "errors", "frames", "skipped", "lost", "late",
                "incomplete")
    keys = ("dropped", "rejected", "errors", "frames", "skipped", "lost", "late", "incomplete",
            "initial_labelling")
    out = {"seconds": args.seconds, "cameras": args.cameras, "rate_hz": args.rate,
           "node_nice": args.node_nice, "realtime": bool(args.realtime),
           "node_args": node_args(args), "capture_args": capture_args(args), **extra,
           "markers_received": len(log.lat),
           # lost by the node (capture mode: sent frames with no markers, by capture time)
           "frames_not_published": extra.get("frames_not_published",
                                             extra["frames_sent"] - len(log.lat)),
           "latency_p50_ms": float(np.median(a)), "latency_p99_ms": float(np.percentile(a, 99)),
           "latency_max_ms": float(np.max(a)), "per_minute_p99_ms": per_min,
           # a node publishing empty frames fast would be no use: how much it labelled
           "labelled_markers_per_frame": float(np.mean(log.labelled[len(log.labelled) // 10:]))
           if log.labelled else None,
           # counters of the measured window (start-up subtracted); the latency breakdown
           # (p50/p99 of the node's last 1000 frames) as reported last
           "status": {k: (st.get(k) - log.base.get(k, 0) if k in counters and st.get(k)
                          is not None else st.get(k)) for k in keys} if st else None,
           "split": split(log),
           "load_avg_1min": {"mean": float(np.mean(log.load)) if log.load else None,
                             "max": float(np.max(log.load)) if log.load else None,
                             "end": os.getloadavg()[0]}}
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--source", choices=("capture", "replay"), default="capture",
                    help="4 capture-node processes (default) or dots replayed by the soak")
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--take-seconds", type=float, default=20.0, help="replay: take length")
    ap.add_argument("--startup", type=float, default=15.0,
                    help="capture: seconds the capture nodes get before scene time 0")
    ap.add_argument("--rate", type=float, default=60.0)
    ap.add_argument("--node-nice", type=int, default=0,
                    help="reconstruct-node --nice (e.g. -10: ahead of other work on the machine)")
    ap.add_argument("--node-arg", action="append", default=[], metavar="ARG",
                    help="pass ARG to reconstruct-node (repeat; e.g. "
                    "--node-arg=--no-prepare-ahead)")
    ap.add_argument("--realtime", action=argparse.BooleanOptionalAction, default=True,
                    help=f"run the processes as the deploy units do: capture nodes "
                    f"--realtime {CAPTURE_RT}, reconstruct-node --realtime {NODE_RT} "
                    "(SCHED_FIFO, each set after its start-up); --no-realtime: all at "
                    "normal priority (the soaks before 2026-12-17 14:40)")
    ap.add_argument("--capture-arg", action="append", default=[], metavar="ARG",
                    help="capture: pass ARG to every capture-node (repeat; e.g. "
                    "--capture-arg=--realtime=10, as deploy/capture-node@.service runs them)")
    ap.add_argument("--watch-dots", action="store_true",
                    help="capture: also receive and decode every camera's dots/ in the soak "
                    "while it runs (capture -> delivered to a second listener; costs CPU at "
                    "each frame's critical moment, so off by default)")
    ap.add_argument("--json")
    ap.add_argument("--png")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="recon-soak-"))
    holder: list = []
    extra = (run_capture if args.source == "capture" else run_replay)(args, tmp, holder)
    out = summary(args, holder[0], extra)
    out["logs"] = str(tmp)
    text = json.dumps(out, indent=1, default=str)
    print(text)
    if args.json:
        Path(args.json).write_text(text)
    if args.png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        log = holder[0]
        fig, ax = plt.subplots(figsize=(8, 3))
        ax.plot(log.recv_s, log.lat, ".", ms=1)
        ax.set_yscale("log")
        ax.axhline(5.0, color="r", lw=0.8)
        ax.set_xlabel("s")
        ax.set_ylabel("latency (ms)")
        ax.set_title(f"reconstruct-node soak ({args.source}): p50 {out['latency_p50_ms']:.2f} "
                     f"ms, p99 {out['latency_p99_ms']:.2f} ms, {out['markers_received']}/"
                     f"{out['frames_sent']} frames")
        fig.tight_layout()
        fig.savefig(args.png, dpi=100)
    return 0


if __name__ == "__main__":
    sys.exit(main())
