"""``reconstruct-node``: the live 3-D reconstruction and labelling node (SPEC §1, §3).

Subscribes to the ``dots/`` stream of every camera of the studio config,
validates every message with :func:`common.messages.decode` (bad ones are
counted in ``rejected`` and logged, never fatal), assembles studio frames
(:class:`~reconstruct_node.live.FrameAssembler`: trigger-aligned counters, or
timestamps within ``tolerance_ms``, released when all cameras are in or after
``wait_ms``), reconstructs and labels them
(:class:`~reconstruct_node.live.LiveReconstructor`) and publishes
``markers/<studio>`` with ``latency_ns`` plus a 1 Hz ``status/reconstruct``
heartbeat.  The calibration is ``--calibration`` or ``[reconstruct]
calibration``.
"""
from __future__ import annotations

import argparse
import gc
import logging
import os
import sys
import time
from pathlib import Path

from common.errors import InputError

from common.transport import set_realtime  # noqa: F401 (the node's --realtime; tests)

log = logging.getLogger("reconstruct-node")
POLL_MS = 2


class ReconstructNode:
    """Everything the node does, without sockets: feed payloads, get payloads back."""

    def __init__(self, cfg, calibration, src: str = "reconstruct", async_init: bool = False,
                 prepare_ahead: bool = True):
        import numpy as np

        from common.messages import decode

        from .correspond import MatchRules
        from .live import FrameAssembler, LiveReconstructor, markers_payload, markers_topic
        from .segments import SegmentRules

        sec = cfg.reconstruct
        ids = [c.id for c in cfg.cameras]
        missing = [i for i in ids if i not in calibration.ids]
        cams = [calibration.camera(i) for i in ids if i in calibration.ids]
        if len(cams) < 2:
            raise InputError(f"calibration has {len(cams)} of the studio's cameras {ids} "
                             f"(calibrated: {calibration.ids}); need at least 2")
        for c in cams:
            if not c.has_extrinsics:
                raise InputError(f"calibration: camera {c.id} has no extrinsics (rvec/tvec)")
        if missing:
            log.warning("cameras %s are not calibrated: their dots are ignored", missing)
        from ._kernels import warm_up

        warm_up()  # JIT now, not on the first frame (a first-frame stall would be drained)
        self.np = np
        self._decode = decode
        self._markers_payload = markers_payload
        self.studio = cfg.studio.name
        self.topic = markers_topic(self.studio)
        self.src = src
        self.asm = FrameAssembler([c.id for c in cams], cfg.studio.rate_hz, sec.sync,
                                  sec.wait_ms, sec.tolerance_ms)
        self.rec = LiveReconstructor(cams, SegmentRules.from_config(sec),
                                     MatchRules.from_config(sec), start_pose=sec.start_pose,
                                     interpolate=sec.interpolate == "on",
                                     async_init=async_init)
        self.interpolate = sec.interpolate
        self.seq = 0
        self.rejected = 0
        self.ignored = 0
        self.last_frame = None
        self.lost = 0
        self.skipped = 0  # stale frames drained when behind (counted in dropped)
        self.max_backlog = max(1, int(getattr(sec, "max_backlog", 4)))
        self.prepare_ahead = prepare_ahead
        self.prepare_cpu_ns = 0  # CPU of the 2-D work done ahead (status: prepare_cpu_s)
        # latency breakdown of the last frames (ms), every part of newest capture -> sent:
        #   capture_to_arrival  newest capture t_ns -> the frame's last message read by the loop
        #   read_wait           of that: how long the loop had been busy (not waiting on its
        #                       socket) when it read it, an upper bound of its time queued there
        #   camera_spread       first -> last message of the frame read (waiting for cameras)
        #   release             last message read -> frame released (the release rule)
        #   queue               released -> its step starts (earlier frames of a backlog)
        #   step                LiveReconstructor.step, wall (step_cpu: its thread CPU time)
        #   publish             step end -> markers encoded and sent
        #   in_node             last message read -> sent (release + queue + step + publish)
        import collections

        self.parts = ("capture_to_arrival", "read_wait", "camera_spread", "release", "queue",
                      "step", "step_cpu", "publish", "in_node")
        self.timing = {k: collections.deque(maxlen=1000) for k in self.parts}
        self.to_arrival_ms = self.timing["capture_to_arrival"]
        self.in_node_ms = self.timing["in_node"]
        # --latency-log: every message read (t_ns, camera index, read ns) and every frame
        # published (t_ns, first read, last read, released, step start, step end, sent), flat
        self.read_log = None
        self.frame_log = None

    def keep_log(self) -> None:
        """Keep every message's read time and every frame's times (:meth:`save_log`)."""
        from array import array

        self.read_log, self.frame_log = array("q"), array("q")

    def save_log(self, path) -> None:
        """The kept times as ``.npz``: ``reads`` (N, 3) = capture t_ns, camera index (in
        ``cams``), read ns; ``frames`` (M, 7) = newest capture t_ns, first read, last read,
        released, step start, step end, sent ns (CLOCK_REALTIME)."""
        np = self.np
        np.savez(path, reads=np.frombuffer(self.read_log, np.int64).reshape(-1, 3),
                 frames=np.frombuffer(self.frame_log, np.int64).reshape(-1, 7),
                 cams=np.array(self.asm.cam_ids))

    def breakdown(self) -> dict:
        """p50/p99 (ms) of every part of the latency over the last 1000 frames."""
        np = self.np
        out = {}
        for name in self.parts:
            q = self.timing[name]
            if q:
                a = np.fromiter(q, float)
                p50, p99 = np.percentile(a, (50, 99))
                out[f"{name}_p50_ms"] = round(float(p50), 3)
                out[f"{name}_p99_ms"] = round(float(p99), 3)
        return out

    def close(self) -> None:
        self.rec.close()

    def feed(self, topic: str, payload: bytes, now_ns: int, busy_ns: int = 0) -> None:
        """One received message; raises MessageError for an invalid one.

        ``busy_ns``: how long the loop had been busy (not waiting on its socket) when it read
        the message (an upper bound of the time it sat in the queue; 0 when unknown).
        """
        msg = self._decode(payload, "dots")
        if topic != f"dots/{msg['cam']}":
            self.ignored += 1
            return
        self.asm.add(msg, now_ns, busy_ns)
        if self.read_log is not None:
            self.read_log.extend((msg["t_ns"], self.asm.index.get(msg["cam"], -1), now_ns))

    def _prepare(self) -> None:
        """When the loop is about to wait (every message read, every ready frame done) and the
        next frame waits for cameras, do its 2-D part for those in (in camera order,
        :meth:`LiveReconstructor.prepare`): off the critical path of its last camera.  Only
        the frame right after the last released one (no earlier frame can come first)."""
        asm = self.asm
        k = asm.next_index
        slot = asm.pending.get(k) if k is not None else None
        if slot is None or len(slot["msgs"]) == len(asm.cam_ids):
            return  # nothing, or complete: the step is due now anyway
        if self.rec.prepared_frame not in (None, k):
            return
        c0 = time.thread_time_ns()
        self.rec.prepare(k, {c: m["dots"] for c, m in slot["msgs"].items()})
        self.prepare_cpu_ns += time.thread_time_ns() - c0

    def step(self, now_ns: int | None = None, send=None) -> list[tuple[str, bytes, int]]:
        """Process every releasable frame: ``[(topic, payload, latency_ns), ...]``; then, when
        the next frame still waits for cameras, prepare the 2-D part of those in.

        With ``send(topic, payload)`` each frame's markers go out as soon as they are encoded,
        not after the later frames of a backlog (the loop passes its publisher's send).
        """
        clock = time.time_ns if now_ns is None else (lambda: now_ns)
        now = clock()
        ready = self.asm.ready(now)
        if not ready:
            if self.prepare_ahead:
                self._prepare()
            return []
        out = []
        skip = ()
        if len(ready) > self.max_backlog:
            # far behind (machine overloaded): drain the queue instead of accumulating
            # latency — only the newest max_backlog frames are reconstructed, the
            # stale ones are counted as skipped (status: dropped); a frame whose cameras
            # were prepared is stepped (its 2-D segments already have it)
            first = 1 if ready[0][0] == self.rec.prepared_frame else 0
            n_skip = len(ready) - self.max_backlog
            skip = {k for k, _ in ready[first:first + n_skip]}
        timing = self.timing
        for k, msgs in ready:
            # frames no camera delivered are lost; the skipped are counted apart
            if self.last_frame is not None and k > self.last_frame + 1:
                self.lost += k - self.last_frame - 1
            self.last_frame = k
            if k in skip:
                self.skipped += 1
                self.asm.arrival_ns.pop(k, None)
                continue
            t0 = clock()
            c0 = time.thread_time_ns()
            uv = {c: m["dots"] for c, m in msgs.items()}
            t_ns = max(m["t_ns"] for m in msgs.values())
            dt = None
            if self.interpolate != "off" and self.asm.t_ref is not None:
                # the offsets' largest magnitude in Python floats (the same test as numpy's
                # on their array); the shift needs their array only when it is on
                off = self.asm.offsets
                self.rec.interpolate = self.interpolate == "on" or max(map(abs, off)) > 0.05
                if self.rec.interpolate:
                    dt = -self.np.array(off)
            fr = self.rec.step(k, uv, dt, t_ns)
            c1 = time.thread_time_ns()
            t1 = pub_ns = clock()
            topic_ = self.topic
            payload = self._markers_payload(fr, self.src, self.seq, pub_ns)
            self.seq += 1
            if send is not None:
                send(topic_, payload)
            t2 = clock()
            arr = self.asm.arrival_ns.pop(k, None)
            if arr is not None:
                first, last, busy, released = arr
                timing["capture_to_arrival"].append((last - t_ns) * 1e-6)
                timing["read_wait"].append(busy * 1e-6)
                timing["camera_spread"].append((last - first) * 1e-6)
                timing["release"].append((released - last) * 1e-6)
                timing["queue"].append((t0 - released) * 1e-6)
                timing["step"].append((t1 - t0) * 1e-6)
                timing["step_cpu"].append((c1 - c0) * 1e-6)
                timing["publish"].append((t2 - t1) * 1e-6)
                timing["in_node"].append((t2 - last) * 1e-6)
                if self.frame_log is not None:
                    self.frame_log.extend((t_ns, first, last, released, t0, t1, t2))
            out.append((topic_, payload, pub_ns - t_ns))
        if self.prepare_ahead:
            self._prepare()
        return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="reconstruct-node", description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True, help="studio.toml")
    ap.add_argument("--calibration", help="calibration TOML (overrides [reconstruct] calibration)")
    ap.add_argument("--publish", help="override [reconstruct] publish")
    ap.add_argument("--max-seconds", type=float, default=0.0,
                    help="stop after this many seconds (0: run until SIGINT/SIGTERM)")
    ap.add_argument("--nice", type=int, default=0,
                    help="scheduling niceness of the node (negative: ahead of batch work on a "
                    "shared machine; needs the privilege, e.g. systemd Nice=); 0 leaves it")
    ap.add_argument("--realtime", type=int, default=0, metavar="PRIO",
                    help="SCHED_FIFO at PRIO (1-99) for the node's loop and its ZeroMQ I/O "
                    "thread (needs the privilege, e.g. systemd CPUSchedulingPolicy=); "
                    "the labelling worker stays at normal priority; 0 (default): off")
    ap.add_argument("--no-prepare-ahead", action="store_true",
                    help="do not do the 2-D part of the cameras already in while a frame waits "
                    "for its last camera (for A/B measurements; the output is the same)")
    ap.add_argument("--latency-log", metavar="NPZ",
                    help="write every message's read time and every frame's times here at exit "
                    "(.npz, see ReconstructNode.save_log; the soak reads it)")
    args = ap.parse_args(argv)
    if args.realtime and not 1 <= args.realtime <= 99:
        ap.error(f"--realtime {args.realtime}: expected a priority 1-99 (0: off)")
    logging.basicConfig(level=logging.INFO,
                        format="%(asctime)s reconstruct-node %(levelname)s %(message)s")
    from common.calibration import load_calibration
    from common.config import load_config
    from common.messages import MessageError
    from common.transport import Heartbeat, Publisher, Subscriber, install_signal_handlers

    try:
        cfg = load_config(args.config)
        cal_path = args.calibration or cfg.reconstruct.calibration
        if not cal_path:
            raise InputError(f"{args.config}: no calibration (give --calibration or "
                             "[reconstruct] calibration)")
        if not Path(cal_path).is_absolute() and not Path(cal_path).exists():
            cal_path = str(Path(args.config).parent / cal_path)
        # the initial-labelling search (tens of ms) runs in a worker process: never on a frame
        node = ReconstructNode(cfg, load_calibration(cal_path), async_init=True,
                               prepare_ahead=not args.no_prepare_ahead)
    except InputError as e:
        print(f"reconstruct-node: error: {e}", file=sys.stderr)
        return 2
    sec = cfg.reconstruct
    if args.latency_log:
        node.keep_log()
    if args.nice:
        # before the sockets: ZeroMQ's I/O thread inherits it
        try:
            os.setpriority(os.PRIO_PROCESS, 0, args.nice)
        except OSError as e:
            log.warning("cannot set niceness %d: %s", args.nice, e)
    if args.realtime:  # before the first socket: the ZeroMQ threads start with it
        set_realtime(args.realtime)
    stop = install_signal_handlers()
    pub = Publisher(args.publish or sec.publish, bind=sec.bind or None)
    sub = Subscriber([c.publish for c in cfg.cameras if c.id in node.asm.index],
                     [f"dots/{c}" for c in node.asm.cam_ids])
    hb = Heartbeat("reconstruct", "reconstruct")
    hb.state = "running"
    log.info("subscribed to %d cameras, publishing markers/%s on %s", len(node.asm.cam_ids),
             node.studio, args.publish or sec.publish)
    t_end = time.monotonic() + args.max_seconds if args.max_seconds > 0 else None
    # everything allocated so far (modules, numba, calibration) is permanent: no collection
    # pass ever scans it again, so the per-frame collections stay short
    gc.collect()
    gc.freeze()
    empty_ns = time.time_ns()  # when the socket's queue was last seen empty
    try:
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            # nothing queued: the loop waits for the next message, read as it comes; queued:
            # it came while the loop was busy, after empty_ns (read_wait: an upper bound of
            # its time in the queue)
            waits = not sub.pending()
            try:
                got = sub.recv(POLL_MS)
            except MessageError as e:
                hb.reject(e)
                log.warning("rejected a message: %s", e)
                got = None
            if waits or got is None:
                empty_ns = time.time_ns()
            while got is not None:
                topic_, payload = got
                try:
                    now = time.time_ns()
                    node.feed(topic_, payload, now, now - empty_ns)
                except MessageError as e:
                    hb.reject(e)
                    log.warning("rejected %s: %s", topic_, e)
                t_check = time.time_ns()
                try:
                    got = sub.recv(0)
                    if got is None:
                        empty_ns = t_check
                except MessageError as e:
                    hb.reject(e)
                    got = None
            try:
                for tp, payload, lat in node.step(send=pub.send):
                    hb.item(lat / 1e6)
            except Exception as e:  # a bug on one frame must not kill the node
                hb.error(e)
                log.exception("frame failed")
            hb.dropped = node.asm.counters["late"] + node.lost + node.skipped
            if hb.is_due():  # the extras only when the heartbeat is due
                hb.extra = {"frames": node.seq,
                            "incomplete": node.asm.counters["incomplete"],
                            "late": node.asm.counters["late"], "lost": node.lost,
                            "skipped": node.skipped, **node.breakdown(),
                            "prepare_cpu_s": round(node.prepare_cpu_ns * 1e-9, 3),
                            "initial_labelling": [e["event"] for e in
                                                  node.rec.labeller.state.events
                                                  if e["event"].startswith("initial")][-5:]}
            hb.publish_if_due(pub)
    finally:
        hb.state = "stopped"
        try:
            pub.send(hb.topic, hb.payload())
        finally:
            node.close()
            sub.close()
            pub.close()
            if args.latency_log:
                node.save_log(args.latency_log)
    return 0


if __name__ == "__main__":
    sys.exit(main())
