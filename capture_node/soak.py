"""Soak test of several capture nodes on this machine (issue 3, the node target).

    python -m capture_node.soak [--nodes 4] [--fps 120] [--seconds 300] [--width 640]
                                [--height 480] [--markers 18] [--no-realtime] [--json FILE]

Starts ``--nodes`` capture-node processes, each reading a looping, paced ``images:`` source of
rendered spot frames (pre-loaded: no rendering or decoding per frame; a virtual camera that keeps
4 buffers and loses the oldest frame when the node falls further behind, like V4L2), publishing
on its own free port, and one subscriber (this process) that receives and validates every
``dots`` message.  Reports per node: messages received, seq gaps (messages lost in transport),
frames dropped by the node (the ``dropped`` field: the virtual camera overwrote frames the node
was too slow to take), the node's own capture->publish latency (frame due time -> just after the
zmq send, every frame, from the log each node writes with ``--latency-log``): p50 / p99 / max over
the run and p99 of every minute, split into capture->frame in hand (the wake-up) and frame in
hand->sent with that path's CPU time, and capture->receive percentiles measured by the
subscriber.
The nodes run as deploy/capture-node@.service runs them (``--realtime 10``: SCHED_FIFO, set by
each node after its start-up) unless ``--no-realtime`` (normal priority, the soaks before
2026-12-17 evening).  The load average is sampled every 10 s.  Prints a final table; ``--json``
writes the summary and a PNG beside it (latency histograms and per-minute p99).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: the SCHED_FIFO priority of deploy/capture-node@.service (``--realtime 10``)
DEPLOY_RT = 10

EXIT_RE = re.compile(r"capture-\S+: (\d+) frames, \d+ dots, dropped (\d+).*?"
                     r"(?:cpu ([0-9.]+) s in ([0-9.]+) s)?$", re.M)


def node_args(realtime: bool, extra) -> list:
    """Every node's extra arguments: the deploy unit's ``--realtime`` unless not ``realtime``,
    then ``extra`` (``--node-arg``; a later option wins)."""
    return (["--realtime", str(DEPLOY_RT)] if realtime else []) + list(extra)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, default=4)
    ap.add_argument("--fps", type=float, default=120.0)
    ap.add_argument("--seconds", type=float, default=300.0)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--markers", type=int, default=18)
    ap.add_argument("--json", help="write the summary here (and a PNG beside it)")
    ap.add_argument("--sim", action="store_true",
                    help="instead of the pre-loaded images, every node renders its camera of "
                    "the simulated studio live (sim:builtin:walk at --fps, cameras cam1..camN "
                    "of the default rig, one scene epoch: the nodes' frames are due at the "
                    "same instants, like triggered cameras)")
    ap.add_argument("--realtime", action=argparse.BooleanOptionalAction, default=True,
                    help=f"run the nodes as the deploy unit does (--realtime {DEPLOY_RT}: "
                    "SCHED_FIFO, set after start-up); --no-realtime: normal priority")
    ap.add_argument("--node-arg", action="append", default=[], metavar="ARG",
                    help="extra capture-node argument (repeat; after --realtime, so a later "
                    "--node-arg=--realtime=N wins)")
    a = ap.parse_args(argv)
    a.node_arg = node_args(a.realtime, a.node_arg)
    if a.nodes < 1 or a.fps <= 0 or a.seconds <= 0:
        ap.error("--nodes, --fps and --seconds must be positive")

    import cv2

    from common.messages import decode
    from common.transport import Subscriber, free_port

    from . import spots

    # compile (or load) the detector kernels here first: the nodes then load them from
    # numba's cache instead of compiling four times at once
    from .detect import Detector

    Detector(a.width, a.height, threshold=20).detect(np.zeros((a.height, a.width), np.uint8))
    tmp = Path(tempfile.mkdtemp(prefix="lumocap-soak-"))
    if a.sim:
        if (a.width, a.height) != (640, 480):
            ap.error("--sim renders the default rig's 640x480 cameras")
        from common.sim.render import Renderer  # compile (or load) the render kernels here
        from common.sim.rig import default_rig

        Renderer(default_rig(a.nodes).cameras[0], rng=0)
        # scene time 0 a little ahead, for the nodes to start (numba cache load)
        epoch_ns = time.time_ns() + 8_000_000_000
        spec = (f"sim:builtin:walk?seconds={a.seconds + 60:g}&seed=7&cameras={a.nodes}"
                f"&rate={a.fps:g}&loop=1&epoch_ns={epoch_ns}")
        cams = [f"cam{k + 1}" for k in range(a.nodes)]
    else:
        rng = np.random.default_rng(0)
        for i in range(16):
            cv2.imwrite(str(tmp / f"f{i:03d}.png"),
                        spots.render((a.height, a.width), a.markers, rng)[0])
        spec = f"images:{tmp}/*.png"
        cams = [f"soak{k}" for k in range(a.nodes)]
    eps, procs, logs = [], [], []
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for k in range(a.nodes):
        ep = f"tcp://127.0.0.1:{free_port()}"
        eps.append(ep)
        logs.append(tmp / f"latency{k}.npy")
        cmd = [sys.executable, "-m", "capture_node", "--camera", cams[k], "--source", spec,
               "--width", str(a.width), "--height", str(a.height),
               "--fps", str(a.fps), "--pace", "--loop", "--publish", ep, "--threshold", "20",
               "--seconds", str(a.seconds + 3), "--latency-log", str(logs[-1]), *a.node_arg]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                      text=True, env=env))
    sub = Subscriber(eps, ["dots/"])
    per = {cams[k]: {"n": 0, "gaps": 0, "dropped": 0, "lat": [], "last_seq": None,
                        "bad": 0, "first": None, "last": None} for k in range(a.nodes)}
    t_start = None
    t_stop = None
    t_end = time.monotonic() + a.seconds + 60  # start-up margin (numba cache load)
    next_print = time.monotonic() + 10
    loads = [os.getloadavg()[0]]
    try:
        while time.monotonic() < t_end:
            r = sub.recv(200)
            now_ns = time.time_ns()
            if r is None:
                if all(p.poll() is not None for p in procs):
                    break
                continue
            try:
                m = decode(r[1], "dots")
            except Exception as e:  # a bad message is a finding, not a crash of the soak
                print(f"soak: bad message on {r[0]}: {e}", file=sys.stderr)
                cam = r[0].split("/", 1)[-1]
                if cam in per:
                    per[cam]["bad"] += 1
                continue
            if t_start is None:
                t_start = time.monotonic()
                t_end = t_start + a.seconds
                next_print = t_start + 10
            s = per[m["cam"]]
            if s["last_seq"] is not None and m["seq"] != s["last_seq"] + 1:
                s["gaps"] += max(0, m["seq"] - s["last_seq"] - 1)
            s["last_seq"] = m["seq"]
            s["n"] += 1
            s["last"] = time.monotonic()
            if s["first"] is None:
                s["first"] = s["last"]
            s["dropped"] += m["dropped"]
            s["lat"].append((now_ns - m["t_ns"]) * 1e-6)
            if time.monotonic() > next_print:
                next_print += 10
                loads.append(os.getloadavg()[0])
                print(f"soak: {time.monotonic() - t_start:.0f} s, "
                      f"{sum(v['n'] for v in per.values())} messages, load {loads[-1]:.2f}",
                      file=sys.stderr, flush=True)
        t_stop = time.monotonic()
    finally:
        sub.close()
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        exits = []
        for p in procs:
            try:
                _, err = p.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                _, err = p.communicate()
            exits.append((p.returncode, err or ""))
    loads.append(os.getloadavg()[0])
    elapsed = (t_stop - t_start) if (t_start and t_stop) else 0.0
    rows, minute_p99 = [], {}
    for (cam, s), (rc, err), log_path in zip(per.items(), exits, logs):
        lat = np.asarray(s["lat"]) if s["lat"] else np.full(1, np.nan)
        node = _node_latency(log_path)
        mm = EXIT_RE.search(err)
        if node is None:
            print(f"soak: {cam} wrote no latency log (exit {rc}): {err.strip()[-500:]}",
                  file=sys.stderr)
        row = {"camera": cam, "exit": rc, "messages": s["n"],
               "rate_hz": ((s["n"] - 1) / (s["last"] - s["first"])
                           if s["n"] > 1 and s["last"] > s["first"] else 0.0),
               "seq_gaps": s["gaps"], "bad_messages": s["bad"], "dropped_by_node": s["dropped"],
               "node_frames": int(mm.group(1)) if mm else None,
               "node_dropped_total": int(mm.group(2)) if mm else None,
               "node_cpu_pct": (100.0 * float(mm.group(3)) / float(mm.group(4))
                                if mm and mm.group(3) and float(mm.group(4)) > 0 else None),
               "recv_latency_p50_ms": float(np.percentile(lat, 50)),
               "recv_latency_p99_ms": float(np.percentile(lat, 99)),
               "recv_latency_max_ms": float(np.max(lat))}
        if node is not None:
            row.update(node["summary"])
            minute_p99[cam] = node["minute_p99_ms"]
        rows.append(row)
    summary = {"nodes": a.nodes, "fps": a.fps, "width": a.width, "height": a.height,
               "markers": a.markers, "source": "sim" if a.sim else "images",
               "realtime": bool(a.realtime), "node_args": a.node_arg, "seconds": elapsed,
               "rows": rows,
               "minute_publish_p99_ms": minute_p99,
               "load_average_samples": loads, "load_average_end": os.getloadavg()}
    print(_table(summary))
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(summary, indent=2) + "\n")
        try:
            _plot(summary, per, logs, Path(a.json).with_suffix(".png"))
        except Exception as e:  # the plot is a convenience
            print(f"soak: no plot ({e})", file=sys.stderr)
    for log_path in logs:
        log_path.unlink(missing_ok=True)
    return 0


def _node_latency(path: Path):
    """p50 / p99 / max and per-minute p99 (ms) of a node's --latency-log, or None."""
    try:
        t_lat = np.load(path)
    except (OSError, ValueError):
        return None
    if t_lat.ndim != 2 or t_lat.shape[1] < 2 or len(t_lat) == 0:
        return None
    lat = t_lat[:, 1] * 1e-6
    parts = {}
    if t_lat.shape[1] >= 4:  # capture->frame in hand, and the frame path's CPU time
        rd = t_lat[:, 2] * 1e-6
        cpu = t_lat[:, 3] * 1e-3
        parts = {"read_latency_p50_ms": float(np.percentile(rd, 50)),
                 "read_latency_p99_ms": float(np.percentile(rd, 99)),
                 "path_latency_p50_ms": float(np.percentile(lat - rd, 50)),
                 "path_latency_p99_ms": float(np.percentile(lat - rd, 99)),
                 "path_cpu_p50_us": float(np.percentile(cpu, 50)),
                 "path_cpu_p99_us": float(np.percentile(cpu, 99))}
    minute = (t_lat[:, 0] - t_lat[0, 0]) // 60_000_000_000
    # every minute of the node's run; a last one shorter than 30 s (the node runs 3 s past
    # the soak) is left out
    per_min = [float(np.percentile(lat[minute == k], 99)) for k in np.unique(minute)
               if k == 0 or t_lat[minute == k, 0][-1] - t_lat[minute == k, 0][0] >= 30e9]
    return {"summary": {"publish_frames": int(len(lat)),
                        "publish_latency_p50_ms": float(np.percentile(lat, 50)),
                        "publish_latency_p99_ms": float(np.percentile(lat, 99)),
                        "publish_latency_max_ms": float(lat.max()),
                        "publish_over_1ms_pct": float(100.0 * np.mean(lat > 1.0)), **parts},
            "minute_p99_ms": per_min, "lat": lat}


def _table(summary: dict) -> str:
    def f(v, fmt="{:.3f}"):
        return "-" if v is None else fmt.format(v)

    head = (("live sim:builtin:walk, " if summary.get("source") == "sim" else "")
            + f"{summary['nodes']} nodes, {summary['width']}x{summary['height']} @ "
            f"{summary['fps']:.0f} Hz, {summary['seconds']:.0f} s; load average "
            f"{min(summary['load_average_samples']):.2f}-"
            f"{max(summary['load_average_samples']):.2f} (1-min, sampled every 10 s)"
            + (f"; node args {' '.join(summary['node_args'])}" if summary["node_args"] else ""))
    cols = ("camera", "msgs", "Hz", "gaps", "dropped", "pub p50", "pub p99", "pub max",
            ">1ms %", "recv p50", "recv p99", "recv max", "cpu %")
    lines = [head, "capture->publish (pub, node) and capture->receive (recv, this process), ms; "
             "cpu: the node loop's CPU time, % of one core",
             " ".join(f"{c:>9}" for c in cols)]
    for r in summary["rows"]:
        vals = (r["camera"], str(r["messages"]), f(r["rate_hz"], "{:.1f}"), str(r["seq_gaps"]),
                str(r["dropped_by_node"]), f(r.get("publish_latency_p50_ms")),
                f(r.get("publish_latency_p99_ms")), f(r.get("publish_latency_max_ms"), "{:.2f}"),
                f(r.get("publish_over_1ms_pct"), "{:.2f}"), f(r["recv_latency_p50_ms"]),
                f(r["recv_latency_p99_ms"]), f(r["recv_latency_max_ms"], "{:.2f}"),
                f(r.get("node_cpu_pct"), "{:.1f}"))
        lines.append(" ".join(f"{v:>9}" for v in vals))
    if any("read_latency_p50_ms" in r for r in summary["rows"]):
        lines.append("capture->publish split: read = capture->frame in hand (the wake-up at the "
                     "due time), path = frame in hand->sent (ms); path cpu = its CPU time (us)")
        cols = ("camera", "read p50", "read p99", "path p50", "path p99", "cpu p50", "cpu p99")
        lines.append(" ".join(f"{c:>9}" for c in cols))
        for r in summary["rows"]:
            vals = (r["camera"], f(r.get("read_latency_p50_ms")), f(r.get("read_latency_p99_ms")),
                    f(r.get("path_latency_p50_ms")), f(r.get("path_latency_p99_ms")),
                    f(r.get("path_cpu_p50_us"), "{:.0f}"), f(r.get("path_cpu_p99_us"), "{:.0f}"))
            lines.append(" ".join(f"{v:>9}" for v in vals))
    for cam, p99s in summary["minute_publish_p99_ms"].items():
        lines.append(f"{cam} capture->publish p99 per minute (ms): "
                     + " ".join(f"{v:.3f}" for v in p99s))
    return "\n".join(lines)


def _plot(summary: dict, per: dict, logs, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1, ax2) = plt.subplots(1, 3, figsize=(15, 4))
    for (cam, s), log_path in zip(per.items(), logs):
        node = _node_latency(log_path)
        if node is not None:
            ax0.hist(np.clip(node["lat"], 0, 5), bins=250, histtype="step", label=cam)
            ax2.plot(np.arange(len(node["minute_p99_ms"])) + 1, node["minute_p99_ms"], "o-",
                     label=cam)
        if s["lat"]:
            ax1.hist(np.clip(s["lat"], 0, 10), bins=250, histtype="step", label=cam)
    for ax, what in ((ax0, "capture -> publish (node, ms, clipped at 5)"),
                     (ax1, "capture -> receive (ms, clipped at 10)")):
        ax.set_yscale("log")
        ax.set_xlabel(what)
        ax.set_ylabel("frames")
        ax.axvline(1.0, color="k", lw=0.5)
        ax.legend()
    ax2.axhline(1.0, color="k", lw=0.5)
    ax2.set_xlabel("minute")
    ax2.set_ylabel("capture -> publish p99 (ms)")
    ax2.legend()
    fig.suptitle(f"{summary['nodes']} capture nodes, {summary['width']}x{summary['height']} @ "
                 f"{summary['fps']:.0f} Hz, {summary['seconds']:.0f} s, load average "
                 f"{min(summary['load_average_samples']):.1f}-"
                 f"{max(summary['load_average_samples']):.1f}"
                 + (f", node args {' '.join(summary['node_args'])}" if summary["node_args"] else ""))
    fig.tight_layout()
    fig.savefig(str(out), dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
