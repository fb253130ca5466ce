"""Live soak of ``reconstruct-node``: 4 camera streams replayed at the studio rate, markers timed.

``python -m reconstruct_node.soak --seconds 300 [--cameras 4] [--json F]`` simulates
the dots of the demo's walk (``builtin:walk``, default rig: 160° arc, body
occlusion, 0.1 px noise), starts ``reconstruct-node`` as its own process on free
ports, publishes every camera's ``dots/`` at 60 Hz (looping the take, frame
counters increasing, a trigger so frames align), and records each
``markers/`` message's ``latency_ns`` (publish − newest capture) and the
node's last ``status/reconstruct``.  Prints progress every 10 s to stderr and
a JSON summary (p50/p99/max latency, frames sent/received, skipped/lost) to
stdout; with ``--png`` also a latency plot.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _status(payload: bytes) -> dict:
    """A validated ``status`` message with its extra keys (frames, skipped, lost, ...)."""
    import msgpack

    from common.messages import decode

    m = dict(decode(payload, "status"))
    extra = msgpack.unpackb(payload, raw=False)
    m.update({k: v for k, v in extra.items() if k not in m})
    return m


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--take-seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=60.0)
    ap.add_argument("--json")
    ap.add_argument("--png")
    args = ap.parse_args(argv)

    from common.calibration import Calibration, save_calibration
    from common.messages import decode, encode
    from common.sim.actors import make_actor
    from common.sim.rig import default_rig
    from common.transport import Publisher, Subscriber, free_port

    from .simdots import project_dots

    cams = default_rig(args.cameras).cameras
    xyz = make_actor("builtin:walk", seconds=args.take_seconds, rate_hz=args.rate, rng=7).xyz_m
    frames, _ = project_dots(cams, xyz, noise_px=0.1, occlude=True, seed=1)
    tmp = Path(tempfile.mkdtemp(prefix="recon-soak-"))
    ports = [free_port() for _ in cams]
    node_port = free_port()
    save_calibration(Calibration(cams), tmp / "cal.toml")
    lines = ["[studio]", 'name = "soak"', f"rate_hz = {args.rate}", ""]
    for i, c in enumerate(cams):
        lines += ["[[camera]]", f'id = "{c.id}"', 'source = "sim:x"',
                  f'publish = "tcp://127.0.0.1:{ports[i]}"', ""]
    lines += ["[reconstruct]", f'publish = "tcp://127.0.0.1:{node_port}"',
              f'calibration = "{tmp / "cal.toml"}"']
    (tmp / "studio.toml").write_text("\n".join(lines) + "\n")
    pubs = [Publisher(f"tcp://127.0.0.1:{p}") for p in ports]
    sub = Subscriber([f"tcp://127.0.0.1:{node_port}"], ["markers/", "status/"])
    proc = subprocess.Popen([sys.executable, "-m", "reconstruct_node", "--config",
                             str(tmp / "studio.toml"), "--max-seconds", str(args.seconds + 60)],
                            stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    lat, recv_t, status = [], [], None
    sent = 0
    try:
        t_end = time.monotonic() + 60
        while status is None and time.monotonic() < t_end:
            got = sub.recv(200)
            if got and got[0].startswith("status/"):
                status = _status(got[1])
            if proc.poll() is not None:
                raise SystemExit("reconstruct-node exited")
        time.sleep(0.3)
        period = 1.0 / args.rate
        t0 = time.monotonic()
        n = int(args.seconds * args.rate)
        next_report = 10.0
        for k in range(n):
            target = t0 + k * period
            while True:  # receive while waiting for the next capture time
                dt = target - time.monotonic()
                got = sub.recv(max(0, int(dt * 1000))) if dt > 0.001 else sub.recv(0)
                if got is not None:
                    if got[0].startswith("markers/"):
                        m = decode(got[1], "markers")
                        lat.append(m["latency_ns"] / 1e6)
                        recv_t.append(time.monotonic() - t0)
                    else:
                        status = _status(got[1])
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
                a = np.array(lat[-600:]) if lat else np.array([np.nan])
                print(f"soak {k * period:.0f}/{args.seconds:.0f} s: {len(lat)}/{sent} markers, "
                      f"last-10s p50 {np.median(a):.2f} ms p99 {np.percentile(a, 99):.2f} ms",
                      file=sys.stderr)
                next_report += 10.0
        t_end = time.monotonic() + 3
        while time.monotonic() < t_end:
            got = sub.recv(100)
            if got is None:
                continue
            if got[0].startswith("markers/"):
                lat.append(decode(got[1], "markers")["latency_ns"] / 1e6)
                recv_t.append(time.monotonic() - t0)
            else:
                status = _status(got[1])
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        for p in pubs:
            p.close()
        sub.close()
    a = np.array(lat)
    out = {"seconds": args.seconds, "cameras": len(cams), "rate_hz": args.rate,
           "frames_sent": sent, "markers_received": len(lat),
           "latency_p50_ms": float(np.median(a)), "latency_p99_ms": float(np.percentile(a, 99)),
           "latency_max_ms": float(a.max()),
           "per_minute_p99_ms": [float(np.percentile(a[(np.array(recv_t) >= 60 * i)
                                                        & (np.array(recv_t) < 60 * (i + 1))], 99))
                                 for i in range(int(np.ceil(args.seconds / 60)))
                                 if ((np.array(recv_t) >= 60 * i)
                                     & (np.array(recv_t) < 60 * (i + 1))).any()],
           "status": {k: status.get(k) for k in ("dropped", "rejected", "errors", "frames",
                                                  "skipped", "lost", "late", "incomplete")}
           if status else None}
    print(json.dumps(out, indent=1, default=str))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=str))
    if args.png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 3))
        ax.plot(recv_t, a, ".", ms=1)
        ax.set_yscale("log")
        ax.set_xlabel("s")
        ax.set_ylabel("latency (ms)")
        ax.set_title(f"reconstruct-node soak: p50 {out['latency_p50_ms']:.2f} ms, "
                     f"p99 {out['latency_p99_ms']:.2f} ms")
        fig.tight_layout()
        fig.savefig(args.png, dpi=100)
    return 0


if __name__ == "__main__":
    sys.exit(main())
