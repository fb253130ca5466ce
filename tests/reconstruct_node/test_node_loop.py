"""The reconstruct node's loop around the step: its latency log and the soak's accounting and
split from the processes' logs."""
from __future__ import annotations

import numpy as np
import pytest

from common.calibration import Calibration
from common.config import config_from_dict
from common.messages import MessageError, encode
from reconstruct_node.__main__ import ReconstructNode, main
from reconstruct_node.simdots import project_dots

MS = 1_000_000


def _cams(n=4):
    from common.sim.rig import default_rig

    return default_rig(n, layout="ring").cameras


def _frames(cams, seconds=0.3):
    from common.sim.actors import make_actor

    xyz = make_actor("builtin:walk", seconds=seconds, rate_hz=60.0, rng=0).xyz_m
    return project_dots(cams, xyz, noise_px=0.1, seed=2)[0]


def _cfg(cams):
    return config_from_dict({
        "studio": {"name": "lab", "rate_hz": 60.0},
        "camera": [{"id": c.id, "source": "sim:x", "publish": f"tcp://127.0.0.1:{6000 + i}"}
                   for i, c in enumerate(cams)],
        "reconstruct": {"publish": "tcp://127.0.0.1:6100"}})


def _dots(cam, k, t_ns, uv):
    d = np.concatenate([uv, np.full((len(uv), 1), 200.0)], axis=1).astype("<f4")
    return encode("dots", f"capture-{cam.id}", k, t_ns, cam=cam.id, frame=k, width=cam.width,
                  height=cam.height, dots=d, dropped=0, trigger=-1)


def test_node_latency_log_has_every_read_and_every_frame(tmp_path):
    """--latency-log: one row per message read (its capture time, camera, read time) and one
    per published frame (newest capture, first/last read, release, step start/end, sent), in
    the order of the node's own clock; the file round-trips."""
    cams = _cams(4)
    frames = _frames(cams)
    node = ReconstructNode(_cfg(cams), Calibration(cams))
    node.keep_log()
    t0 = 10**18
    order = [2, 0, 3, 1]
    want_reads, want_frames = [], []
    n_out = 0
    for k, fr in enumerate(frames):
        t_ns = t0 + int(round(k / 60 * 1e9))
        for j, c in enumerate(order):
            r = t_ns + (j + 1) * MS
            node.feed(f"dots/{cams[c].id}", _dots(cams[c], k, t_ns, fr[c]), r)
            want_reads.append((t_ns, c, r))
        out = node.step(t_ns + 5 * MS)
        n_out += len(out)
        want_frames.append((t_ns, t_ns + MS, t_ns + 4 * MS, t_ns + 5 * MS))
    with pytest.raises(MessageError):  # a bad message is not logged
        node.feed(f"dots/{cams[0].id}", b"\x93garbage", 0)
    path = tmp_path / "lat.npz"
    node.save_log(path)
    z = np.load(path)
    assert [str(c) for c in z["cams"]] == [c.id for c in cams]
    assert z["reads"].tolist() == [list(r) for r in want_reads]
    f = z["frames"]
    assert f.shape == (n_out, 7) and n_out == len(frames)
    assert f[:, :4].tolist() == [list(r) for r in want_frames]
    # step start/end and sent: the fixed clock of step(now_ns) for every part
    assert (f[:, 4:] == f[:, 3:4]).all()


def test_node_without_latency_log_keeps_nothing():
    cams = _cams(2)
    node = ReconstructNode(_cfg(cams), Calibration(cams))
    fr = _frames(cams, 0.05)[0]
    node.feed(f"dots/{cams[0].id}", _dots(cams[0], 0, 10**18, fr[0]), 10**18 + MS)
    assert node.read_log is None and node.frame_log is None


def test_node_cli_and_soak_options(capsys):
    """The node takes --latency-log; the soak's dots watch is off unless asked for."""
    from reconstruct_node.soak import build_parser

    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "--latency-log" in capsys.readouterr().out
    assert build_parser().parse_args([]).watch_dots is False
    assert build_parser().parse_args(["--watch-dots"]).watch_dots is True



def test_soak_runs_the_processes_as_deployed_unless_told_not_to():
    """The soak's default: capture nodes --realtime 10 and the node --realtime 20, as the
    deploy units (checked against the unit files); --no-realtime: none; extra arguments come
    after (a later option wins)."""
    from pathlib import Path

    from reconstruct_node.soak import build_parser, capture_args, node_args

    a = build_parser().parse_args([])
    assert capture_args(a) == ["--realtime", "10"] and node_args(a) == ["--realtime", "20"]
    deploy = Path(__file__).resolve().parents[2] / "deploy"
    for unit, args in (("capture-node@.service", capture_args(a)),
                       ("reconstruct-node.service", node_args(a))):
        text = (deploy / unit).read_text()
        exec_line = next(ln for ln in text.splitlines() if ln.startswith("ExecStart="))
        assert " ".join(args) in exec_line, unit
        assert f"LimitRTPRIO={args[1]}" in text, unit
    b = build_parser().parse_args(["--no-realtime", "--node-arg=--no-prepare-ahead"])
    assert capture_args(b) == [] and node_args(b) == ["--no-prepare-ahead"]
    c = build_parser().parse_args(["--node-arg=--realtime=30"])
    assert node_args(c) == ["--realtime", "20", "--realtime=30"]


def _soak_logs():
    """Two cameras, 5 frames at 60 Hz; the window holds the sends of frames 1-3."""
    from reconstruct_node.soak import _Log

    t = [10**18 + k * 16_666_667 for k in range(5)]
    # capture logs: t_ns, capture->publish, capture->frame in hand, path CPU (ns)
    cap = {"a": np.array([[x, (1 + k % 2) * MS, MS // 4, MS // 2] for k, x in enumerate(t)],
                         np.int64),
           "b": np.array([[x, 2 * MS, MS, MS // 2] for k, x in enumerate(t) if k != 2],
                         np.int64)}
    t0_ns, t_stop = t[1], t[4]  # frame 0 sent before the window, frame 4 after it
    # the node read every message 0.5 ms after its send except b's frame 3 (never read)
    reads, frames = [], []
    for k, x in enumerate(t):
        last = 0
        for i, c in enumerate(("a", "b")):
            row = cap[c][cap[c][:, 0] == x]
            if not len(row) or (c == "b" and k == 3):
                continue
            r = x + int(row[0, 1]) + MS // 2
            reads.append((x, i, r))
            last = max(last, r)
        # released at last + 0.1 ms, stepped 1 ms, sent 0.1 ms after
        frames.append((x, last, last, last + MS // 10, last + MS // 10, last + 11 * MS // 10,
                       last + 12 * MS // 10))
    log = _Log(t0_ns)
    log.t_markers = [t[1], t[3], t[4]]  # frame 2 (only camera a) never published
    return log, cap, np.array(reads, np.int64), np.array(frames, np.int64), ["a", "b"], \
        t0_ns, t_stop


def test_soak_counts_frames_from_the_processes_logs():
    from reconstruct_node.soak import log_counts

    n = log_counts(*_soak_logs())
    assert n["frames_sent"] == 3  # frames 1, 2, 3 (0 before the window, 4 after)
    assert n["frames_not_published"] == 1  # frame 2
    assert n["frames_all_cameras"] == 2  # b skipped frame 2
    assert n["frames_sent_per_camera"] == {"a": 3, "b": 2}
    assert n["messages_sent_not_read_by_node"] == 1  # b's frame 3


def test_soak_splits_each_frames_latency_from_the_logs():
    from reconstruct_node.soak import log_split

    s = log_split(*_soak_logs())
    assert s["cameras_publish"]["a"]["n"] == 3 and s["cameras_publish"]["b"]["n"] == 2
    assert s["cameras_publish"]["b"]["p50"] == 2.0
    assert s["cameras_publish"]["a"]["p50"] == 2.0  # frames 1 and 3 2 ms, frame 2 1 ms
    assert s["cameras_wake_up"]["b"]["p50"] == 1.0 and s["cameras_path"]["b"]["p50"] == 1.0
    assert s["cameras_path"]["a"]["p50"] == 1.75 and s["cameras_path_cpu"]["a"]["n"] == 3
    assert s["cameras_path_cpu"]["a"]["p99"] == 0.5
    assert s["publish_to_read_all"] == {"p50": 0.5, "p99": 0.5, "n": 4}
    assert s["publish_to_read"]["b"]["n"] == 1
    # frames 1, 2, 3: newest camera sent after 2, 1, 2 ms
    assert s["newest_camera_publish"]["n"] == 3
    assert s["newest_camera_publish"]["p50"] == 2.0
    # frame 3's last read is camera a's (b never read): 2.5 ms after capture, 0.5 after b's send
    assert s["capture_to_last_read"]["p50"] == 2.5
    assert s["newest_publish_to_last_read"]["p50"] == 0.5
    assert s["last_read_to_sent"] == {"p50": 1.2, "p99": 1.2, "n": 3}
    assert s["latency"]["p50"] == pytest.approx(3.7)


_RT_CHILD = """
import logging, os, sys, time, zmq
logging.basicConfig(level=logging.INFO, stream=sys.stdout)
import numpy, common.transport  # numpy's BLAS threads exist before, as in the node
from reconstruct_node.__main__ import set_realtime
ok = set_realtime(int(sys.argv[1]))
ctx = zmq.Context.instance(); s = ctx.socket(zmq.PUB); s.bind('tcp://127.0.0.1:*')
time.sleep(0.2)  # the ZeroMQ threads set their own policy as they start
flag = getattr(os, 'SCHED_RESET_ON_FORK', 0)
pols = [os.sched_getscheduler(int(t)) & ~flag for t in os.listdir('/proc/self/task')]
pid = os.fork()
if pid == 0:
    os._exit(0 if os.sched_getscheduler(0) == os.SCHED_OTHER else 3)
_, st = os.waitpid(pid, 0)
print('RESULT', int(ok), len(pols), sum(p == os.SCHED_FIFO for p in pols),
      os.waitstatus_to_exitcode(st))
s.close(0); ctx.term()
"""


def _rt_child(prio: int, rtprio: int | None = None):
    """set_realtime(prio) in a child, then a socket, a thread census and a fork: (stdout,
    [ok, threads, FIFO threads, fork child's exit code]).  ``rtprio``: RLIMIT_RTPRIO of a child
    without CAP_SYS_NICE (dropped from root's bounding set); None: this process's privilege."""
    import ctypes
    import os
    import resource
    import subprocess
    import sys

    def pre():
        resource.setrlimit(resource.RLIMIT_RTPRIO, (rtprio, rtprio))
        if os.geteuid() == 0:  # root: no CAP_SYS_NICE after the exec
            ctypes.CDLL(None, use_errno=True).prctl(24, 23, 0, 0, 0)  # PR_CAPBSET_DROP

    r = subprocess.run([sys.executable, "-c", _RT_CHILD, str(prio)], capture_output=True,
                       text=True, timeout=60, preexec_fn=None if rtprio is None else pre)
    assert r.returncode == 0, r.stderr  # libzmq aborts (-6) on a scheduling error
    res = [ln.split()[1:] for ln in r.stdout.splitlines() if ln.startswith("RESULT")]
    assert res, r.stdout
    return r.stdout, [int(v) for v in res[0]]


def test_realtime_sets_fifo_for_every_thread_and_not_for_children():
    """--realtime: the threads there (loop, numpy's) and the ZeroMQ threads started after it
    SCHED_FIFO; a process it starts afterwards (the labelling worker) at normal priority.
    Run in a child process (the test process keeps its policy)."""
    out, (ok, n, fifo, child) = _rt_child(3)
    if not ok:
        pytest.skip("no privilege for SCHED_FIFO here")
    assert n >= 3 and fifo == n and child == 0


def test_realtime_with_rlimit_rtprio_unprivileged():
    """With RLIMIT_RTPRIO >= the priority (the service's LimitRTPRIO=20) and no CAP_SYS_NICE:
    FIFO for every thread, ZeroMQ's included, no warning."""
    import subprocess

    try:
        out, (ok, n, fifo, child) = _rt_child(20, rtprio=20)
    except subprocess.SubprocessError as e:  # e.g. a container without CAP_SYS_RESOURCE
        pytest.skip(f"cannot raise RLIMIT_RTPRIO to 20 here: {e}")
    assert ok and n >= 3 and fifo == n and child == 0 and "WARNING" not in out


def test_realtime_without_privilege_warns_and_runs_normal():
    """No CAP_SYS_NICE, RLIMIT_RTPRIO 0: a warning, every thread normal, and ZeroMQ not asked
    for FIFO (its threads would abort the node); the node goes on."""
    import subprocess

    try:
        out, (ok, n, fifo, child) = _rt_child(20, rtprio=0)
    except subprocess.SubprocessError as e:
        pytest.skip(f"cannot set up the unprivileged child: {e}")
    if ok:
        pytest.skip("the child kept CAP_SYS_NICE")
    assert fifo == 0 and child == 0
    assert "--realtime 20:" in out and "the node runs at normal priority" in out


def test_node_bad_realtime_priority_exits_2(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--config", "x.toml", "--realtime", "200"])
    assert e.value.code == 2 and "--realtime 200: expected a priority 1-99" in \
        capsys.readouterr().err
