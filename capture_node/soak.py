"""Soak test of several capture nodes on this machine (issue 3, the node target).

    python -m capture_node.soak [--nodes 4] [--fps 120] [--seconds 300] [--width 640]
                                [--height 480] [--markers 18] [--json FILE]

Starts ``--nodes`` capture-node processes, each reading a looping, paced ``images:`` source of
rendered spot frames (a virtual camera that keeps 4 buffers and loses the oldest frame when the
node falls further behind, like V4L2), publishing on its own free port, and one subscriber
(this process) that receives every ``dots`` message.  Reports per node: frames received, seq
gaps (messages lost in transport), frames dropped by the node (the ``dropped`` field, i.e. the
virtual camera overwrote frames the node was too slow to take), capture->receive latency
percentiles measured by the subscriber, and the node's own capture->publish p50/p99 over the
whole run (from its exit line).  Writes a latency histogram PNG next to the JSON.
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

LAT_RE = re.compile(r"latency p50 ([0-9.]+) ms p99 ([0-9.]+) ms")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, default=4)
    ap.add_argument("--fps", type=float, default=120.0)
    ap.add_argument("--seconds", type=float, default=300.0)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--markers", type=int, default=18)
    ap.add_argument("--json", help="write the summary here (and a PNG beside it)")
    a = ap.parse_args(argv)

    import cv2

    from common.messages import decode
    from common.transport import Subscriber, free_port

    from . import spots

    tmp = Path(tempfile.mkdtemp(prefix="lumocap-soak-"))
    rng = np.random.default_rng(0)
    for i in range(16):
        cv2.imwrite(str(tmp / f"f{i:03d}.png"),
                    spots.render((a.height, a.width), a.markers, rng)[0])
    eps, procs = [], []
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for k in range(a.nodes):
        ep = f"tcp://127.0.0.1:{free_port()}"
        eps.append(ep)
        cmd = [sys.executable, "-m", "capture_node", "--camera", f"soak{k}", "--source",
               f"images:{tmp}/*.png", "--width", str(a.width), "--height", str(a.height),
               "--fps", str(a.fps), "--pace", "--loop", "--publish", ep, "--threshold", "20",
               "--seconds", str(a.seconds + 3)]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                      text=True, env=env))
    sub = Subscriber(eps, ["dots/"])
    per = {f"soak{k}": {"n": 0, "gaps": 0, "dropped": 0, "lat": [], "last_seq": None}
           for k in range(a.nodes)}
    t_start = None
    t_end = time.monotonic() + a.seconds + 30  # start-up margin
    next_print = time.monotonic() + 10
    try:
        while time.monotonic() < t_end:
            r = sub.recv(200)
            now_ns = time.time_ns()
            if r is None:
                if all(p.poll() is not None for p in procs):
                    break
                continue
            m = decode(r[1], "dots")
            if t_start is None:
                t_start = time.monotonic()
                t_end = t_start + a.seconds
            s = per[m["cam"]]
            if s["last_seq"] is not None and m["seq"] != s["last_seq"] + 1:
                s["gaps"] += max(0, m["seq"] - s["last_seq"] - 1)
            s["last_seq"] = m["seq"]
            s["n"] += 1
            s["dropped"] += m["dropped"]
            s["lat"].append((now_ns - m["t_ns"]) * 1e-6)
            if time.monotonic() > next_print:
                next_print += 10
                print(f"soak: {time.monotonic() - t_start:.0f} s, "
                      f"{sum(v['n'] for v in per.values())} messages", file=sys.stderr,
                      flush=True)
    finally:
        sub.close()
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        node_lat = []
        for p in procs:
            try:
                _, err = p.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                _, err = p.communicate()
            mm = LAT_RE.search(err or "")
            node_lat.append((float(mm.group(1)), float(mm.group(2))) if mm else (None, None))
    elapsed = (time.monotonic() - t_start) if t_start else 0.0
    rows = []
    for (cam, s), (p50n, p99n) in zip(per.items(), node_lat):
        lat = np.asarray(s["lat"]) if s["lat"] else np.full(1, np.nan)
        rows.append({"camera": cam, "messages": s["n"], "rate_hz": s["n"] / max(elapsed, 1e-9),
                     "seq_gaps": s["gaps"], "dropped_by_node": s["dropped"],
                     "recv_latency_p50_ms": float(np.percentile(lat, 50)),
                     "recv_latency_p99_ms": float(np.percentile(lat, 99)),
                     "recv_latency_max_ms": float(np.max(lat)),
                     "node_publish_latency_p50_ms": p50n, "node_publish_latency_p99_ms": p99n})
    summary = {"nodes": a.nodes, "fps": a.fps, "width": a.width, "height": a.height,
               "markers": a.markers, "seconds": elapsed, "rows": rows,
               "load_average": os.getloadavg()}
    for r in rows:
        print(f"{r['camera']}: {r['messages']} msgs ({r['rate_hz']:.1f} Hz), seq gaps "
              f"{r['seq_gaps']}, dropped by node {r['dropped_by_node']}, capture->publish p50 "
              f"{r['node_publish_latency_p50_ms']} p99 {r['node_publish_latency_p99_ms']} ms, "
              f"capture->receive p50 {r['recv_latency_p50_ms']:.3f} p99 "
              f"{r['recv_latency_p99_ms']:.3f} max {r['recv_latency_max_ms']:.1f} ms")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(summary, indent=2) + "\n")
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            fig, ax = plt.subplots(figsize=(7, 4))
            for cam, s in per.items():
                if s["lat"]:
                    ax.hist(np.clip(s["lat"], 0, 10), bins=200, histtype="step", label=cam)
            ax.set_yscale("log")
            ax.set_xlabel("capture -> receive latency (ms, clipped at 10)")
            ax.set_ylabel("messages")
            ax.set_title(f"{a.nodes} capture nodes, {a.width}x{a.height} @ {a.fps:.0f} Hz, "
                         f"{elapsed:.0f} s")
            ax.legend()
            fig.tight_layout()
            fig.savefig(str(Path(a.json).with_suffix(".png")), dpi=100)
        except Exception as e:  # the plot is a convenience
            print(f"soak: no plot ({e})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
