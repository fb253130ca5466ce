"""``lumocap bench spine``: message codec, session replay and (when present) the simulator.

Rows (SPEC §2 bench format):

- ``codec``: :func:`common.messages.encode` + :func:`common.messages.decode` of a
  40-dot ``dots`` message (validated both ways), against plain
  ``msgpack.packb``/``unpackb`` of the same map without validation, same run.
- ``replay``: a 4-camera session (60 s at 60 Hz; 10 s with ``--quick``) written
  with :class:`common.sessions.SessionWriter`, replayed at max speed with
  :func:`common.sessions.replay_records` through the XPUB sockets of ``lumocap
  replay`` (:class:`common.commands.ReplayPublisher`, real TCP) to a SUB
  socket in this process; ``per_s`` is messages received per second, the
  baseline is reading the same records from disk without sending them.
- the simulator's render-rate rows, from ``common.sim.bench`` when it exists.
"""
from __future__ import annotations

import importlib
import sys
import tempfile
import threading
import time

import msgpack
import numpy as np

from .bench import time_median_ms, with_speedup
from .messages import build, decode, encode


def dots_fields(n: int = 40, seed: int = 0, frame: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    dots = np.column_stack([rng.uniform(0, 639, n), rng.uniform(0, 479, n),
                            rng.uniform(20, 250, n)]).astype("<f4")
    return dict(cam="cam1", frame=frame, width=640, height=480, dots=dots, dropped=0, trigger=-1)


def bench_codec(quick: bool) -> list[dict]:
    f = dots_fields(40)
    t_ns = time.time_ns()
    payload = encode("dots", "capture-cam1", 0, t_ns, **f)
    plain = build("dots", "capture-cam1", 0, t_ns, **f)
    number, repeat = (500, 5) if quick else (2000, 9)

    def ours():
        decode(encode("dots", "capture-cam1", 0, t_ns, **f), "dots")

    def base():
        msgpack.unpackb(msgpack.packb(plain, use_bin_type=True), raw=False)

    rows = []
    ms = time_median_ms(ours, repeat, number)
    bms = time_median_ms(base, repeat, number)
    rows.append(with_speedup({"bench": "spine", "case": "dots n=40 encode+decode",
                              "impl": "messages.encode+decode (validated)", "ms": ms,
                              "per_s": 1e3 / ms, "bytes": len(payload)},
                             "msgpack packb+unpackb (no validation)", bms))
    ms = time_median_ms(lambda: decode(payload, "dots"), repeat, number)
    bms = time_median_ms(lambda: msgpack.unpackb(payload, raw=False), repeat, number)
    rows.append(with_speedup({"bench": "spine", "case": "dots n=40 decode",
                              "impl": "messages.decode (validated)", "ms": ms,
                              "per_s": 1e3 / ms, "bytes": len(payload)},
                             "msgpack unpackb (no validation)", bms))
    return rows


def write_bench_session(path, cameras: int = 4, seconds: float = 60.0, rate_hz: float = 60.0,
                        dots: int = 40) -> int:
    """A synthetic session of ``cameras`` dots streams; returns the number of records."""
    from .sessions import SessionWriter

    n_frames = int(round(seconds * rate_hz))
    t0 = time.time_ns()
    rng = np.random.default_rng(1)
    base = rng.uniform(0, 400, (dots, 3)).astype("<f4")
    n = 0
    with SessionWriter(path, rate_hz=rate_hz, fsync_interval_s=60.0) as w:
        for i in range(n_frames):
            t = t0 + int(i * 1e9 / rate_hz)
            for c in range(cameras):
                cam = f"cam{c + 1}"
                p = encode("dots", f"capture-{cam}", i, t, check=False, cam=cam, frame=i,
                           width=640, height=480, dots=base + np.float32(i % 7), dropped=0,
                           trigger=-1)
                w.write(f"dots/{cam}", p, t + 1_000_000 + c * 1000)
                n += 1
    return n


def bench_replay(quick: bool) -> list[dict]:
    from .commands import ReplayPublisher, wait_for_replay_subscribers
    from .sessions import SessionReader, replay_records
    from .transport import Subscriber, free_port

    seconds = 10.0 if quick else 60.0
    with tempfile.TemporaryDirectory(prefix="lumocap-bench-") as tmp:
        print(f"bench spine: writing a 4-camera {seconds:.0f} s session", file=sys.stderr,
              flush=True)
        n = write_bench_session(tmp, 4, seconds)
        reader = SessionReader(tmp)
        t0 = time.perf_counter()
        n_read = sum(1 for _ in reader.records())
        read_s = time.perf_counter() - t0
        eps = {f"dots/cam{c + 1}": f"tcp://127.0.0.1:{free_port()}" for c in range(4)}
        pubs = {t: ReplayPublisher(ep) for t, ep in eps.items()}
        sub = Subscriber(list(eps.values()), ("dots/",))
        try:
            wait_for_replay_subscribers(list(pubs.values()), 5.0)
            got = 0
            sent = [0]
            done = threading.Event()

            def produce():
                sent[0] = replay_records(reader.records(), lambda t, p: pubs[t].send(t, p),
                                         speed=None)
                done.set()

            th = threading.Thread(target=produce, daemon=True)
            t0 = time.perf_counter()
            th.start()
            last = t0
            while True:
                r = sub.recv(500)
                if r is None:
                    if done.is_set():
                        break
                    continue
                got += 1
                last = time.perf_counter()
                if done.is_set() and got >= sent[0]:
                    break
            th.join(10)
            elapsed = last - t0
        finally:
            sub.close()
            for p in pubs.values():
                p.sock.close(0)
    print(f"bench spine: replayed {sent[0]} records, received {got} in {elapsed:.2f} s",
          file=sys.stderr, flush=True)
    row = {"bench": "spine", "case": f"replay 4 cams x {seconds:.0f} s n=40",
           "impl": "replay_records -> XPUB (lumocap replay's) -> tcp -> SUB, max speed",
           "ms": elapsed / max(got, 1) * 1e3, "per_s": got / elapsed if elapsed > 0 else 0.0,
           "sent": sent[0], "received": got, "records": n}
    return [with_speedup(row, "SessionReader.records (disk only)", read_s / max(n_read, 1) * 1e3)]


def run(quick: bool) -> list[dict]:
    rows = bench_codec(quick)
    rows += bench_replay(quick)
    try:
        sim = importlib.import_module("common.sim.bench")
    except ModuleNotFoundError as e:
        if not (e.name and "common.sim.bench".startswith(e.name)):
            raise
        print("bench spine: common.sim.bench does not exist yet; no render-rate rows",
              file=sys.stderr)
    else:
        rows += sim.run(quick)
    return rows
