"""The capture node: ``capture-node --config studio.toml --camera ID`` (SPEC §1-§3).

Reads one camera (any ``SRC`` of SPEC §2), detects dots in every frame and publishes
``dots/<cam>`` (one message per frame, also when empty), optionally ``frame/<cam>`` (gray8,
ycrcb8 or jpeg, every ``frame_decimate``-th frame), and a 1 Hz ``status/capture-<cam>``
heartbeat (state ``ok``, ``lost`` while a camera is being retried, ``ended`` when an offline
source is exhausted; ``dropped``, ``rejected`` = bad frames, ``errors``; extra keys
``overflow``, ``blobs_rejected``, ``frames``, ``trigger``, ``last_error``).  Flags override the
config.  SIGINT/SIGTERM stop it cleanly.

The per-frame work is :func:`capture_node.pipeline.step`; this module is the poll loop around it.
The loop keeps the time from a frame's capture (its ``t_ns``) to the end of its ``zmq`` send short:
housekeeping (status, garbage collection, the detector's periodic background estimate) runs after
the send (a live node's background estimate half a period after the frame's capture, in the quiet
part of the period: ``UPKEEP_AT``), the collector does not scan the start-up objects
(``gc.freeze``), sleeps to a paced frame's due time have a 1 us timer slack, and the node can ask
for a short scheduler slice (``--sched-slice-us``, off by default) or, with the privilege
(CAP_SYS_NICE or an RLIMIT_RTPRIO, e.g. the deploy unit's ``LimitRTPRIO``), SCHED_FIFO
(``--realtime``, the deployed mode).  ``--latency-log`` keeps every frame's capture->publish time
(the soak, :mod:`capture_node.soak`, reads it).
"""
from __future__ import annotations

import argparse
import gc
import logging
import os
import sys
import time
from array import array

from common.errors import DeviceError, InputError

log = logging.getLogger("capture_node")

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5551"
LOST_POLL_S = 0.05
#: frames a (paced) camera buffers before it overwrites the oldest (V4L2 buffer count)
BUFFERS = 4
#: young-generation collections are run after a frame is published, once this many objects
#: were allocated (CPython's own default threshold), every GC_FULL_EVERY-th one a full one
GC_YOUNG = 700
GC_FULL_EVERY = 100
#: timer slack of the node (ns): sleeps to a frame's due time end within ~this much of it
#: (Linux's default is 50 us)
TIMER_SLACK_NS = 1000
#: the scheduler slice the node asks for by default (Linux >= 6.12 EEVDF custom slice, no
#: privilege needed; 0: the kernel's default). Off: 60 s soaks showed no gain from 100 us.
SCHED_SLICE_US = 0
#: a live node runs a frame's heavy upkeep (the detector's periodic background estimate,
#: ~0.5 ms) this fraction of a frame period after the frame's capture time, not right after its
#: send: out of the part of the period where the other cameras detect the same instant's frame
#: and the reconstruct node reads and steps it
UPKEEP_AT = 0.5


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="capture-node", description=__doc__.splitlines()[0])
    p.add_argument("--config", help="studio TOML")
    p.add_argument("--camera", required=True, help="camera id")
    p.add_argument("--source", help="override the camera's source")
    p.add_argument("--publish", help="endpoint subscribers connect to")
    p.add_argument("--bind", help="bind address when it differs from --publish")
    p.add_argument("--width", type=int)
    p.add_argument("--height", type=int)
    p.add_argument("--fps", type=float)
    p.add_argument("--pixel-format", choices=("GREY", "YUYV", "MJPG"))
    p.add_argument("--exposure", type=float)
    p.add_argument("--gain", type=float)
    p.add_argument("--threshold", type=float, help="DN above background; 0 = automatic")
    p.add_argument("--estimator")
    p.add_argument("--mask", help="region-of-interest PNG")
    p.add_argument("--max-dots", type=int)
    p.add_argument("--frames", choices=("off", "gray8", "ycrcb8", "jpeg"))
    p.add_argument("--frame-decimate", type=int)
    p.add_argument("--pace", action="store_true", default=True,
                   help="deliver offline frames (video:, images:, replay:) at --fps like a camera "
                   "(the default)")
    p.add_argument("--no-pace", dest="pace", action="store_false",
                   help="process offline frames as fast as possible")
    p.add_argument("--loop", action="store_true", help="with --pace: start again at the end")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after S seconds (0: never)")
    p.add_argument("--no-trigger", action="store_true", help="ignore the [trigger] section")
    p.add_argument("--sched-slice-us", type=float, default=SCHED_SLICE_US,
                   help="scheduler time slice to ask for, us (Linux >= 6.12; 0: the kernel's "
                   f"default; default {SCHED_SLICE_US})")
    p.add_argument("--realtime", type=int, default=0, metavar="PRIO",
                   help="run the node's threads SCHED_FIFO at priority PRIO (1-99; needs "
                   "CAP_SYS_NICE or an RLIMIT_RTPRIO; 0: off, the default)")
    p.add_argument("--latency-log", metavar="NPY",
                   help="write every published frame's (t_ns, capture->publish ns, capture->"
                   "frame-in-hand ns, loop CPU ns from frame in hand to sent) here at exit "
                   "(int64 (N, 4) .npy; the soak reads it)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


class Settings:
    """The camera's settings: config section overridden by flags."""

    def __init__(self, args):
        from common.config import CameraSection, load_config

        self.cfg = load_config(args.config) if args.config else None
        if self.cfg is not None:
            cam = self.cfg.camera(args.camera)
        else:
            if not args.source:
                raise InputError("--source is required without --config")
            cam = CameraSection(id=args.camera, source=args.source,
                                publish=args.publish or DEFAULT_ENDPOINT)
        over = {"source": args.source, "publish": args.publish, "bind": args.bind,
                "width": args.width, "height": args.height, "fps": args.fps,
                "pixel_format": args.pixel_format, "exposure": args.exposure, "gain": args.gain,
                "threshold": args.threshold, "estimator": args.estimator, "mask": args.mask,
                "max_dots": args.max_dots, "frames": args.frames,
                "frame_decimate": args.frame_decimate}
        for k, v in vars(cam).items():
            setattr(self, k, v)
        for k, v in over.items():
            if v is not None:
                setattr(self, k, v)
        if self.mask and self.cfg is not None and not args.mask:
            from pathlib import Path

            m = Path(self.mask)
            if not m.is_absolute():  # a config's relative mask path is relative to the config
                self.mask = str(Path(args.config).resolve().parent / m)
        trig = self.cfg.trigger if self.cfg is not None else None
        self.trigger = trig if (trig is not None and trig.enabled and not args.no_trigger) else None


class PacedSource:
    """An offline source delivered at ``fps`` like a camera (optionally looping).

    Looping sources are preloaded (at most ``max_frames``) so that reading costs nothing and
    their counter goes on across loops; a single pass keeps the source's frame counter.
    ``t_ns`` is CLOCK_REALTIME at the frame's due time.  Like a camera with ``BUFFERS`` buffers,
    a reader further behind than that loses the oldest frames (counted in ``dropped``).
    """

    live = True

    def __init__(self, src, fps: float, loop: bool, max_frames: int = 2000):
        self.src, self.fps, self.loop = src, float(fps), loop
        self.width, self.height = src.width, src.height
        self.spec = src.spec
        self.rate_hz = self.fps
        self.state = "ok"
        self.last_error = ""
        self.frames = None
        if loop:
            self.frames = []
            for f in src:
                self.frames.append(f)
                if len(self.frames) >= max_frames:
                    break
            if not self.frames:
                raise InputError(f"{src.spec}: no readable frame to loop over")
        self.k = 0
        self.lost = 0
        self.t0 = None  # the clock starts at the first read (after the kernels are loaded)
        from .sources import Frame

        self._Frame = Frame

    def read(self):
        Frame = self._Frame
        now = time.time_ns()
        if self.t0 is None:
            self.t0 = now
        # a camera keeps BUFFERS frames: a node further behind than that loses the oldest
        behind = int((now - self.t0) * self.fps * 1e-9) - self.k
        lost = behind - BUFFERS + 1 if behind >= BUFFERS else 0
        if self.frames is not None:
            self.k += lost
            f0 = self.frames[self.k % len(self.frames)]
            f = Frame(self.k, 0, f0.image, lost + (f0.dropped if self.k < len(self.frames) else 0),
                      f0.color)
        else:
            for _ in range(lost):
                if self.src.read() is None:
                    break
            self.k += lost
            f = self.src.read()
            if f is None:
                self.state = "ended"
                return None
            f.dropped += lost  # the source's own frame counter is kept (replay: ground truth)
        self.lost += lost
        due = self.t0 + int(round(self.k * 1e9 / self.fps))
        wait = due - time.time_ns()
        if wait > 0:
            time.sleep(wait * 1e-9)
        f.t_ns = due
        self.k += 1
        return f

    def close(self):
        self.src.close()


def open_node_source(s: Settings, args):
    """The frame source of the node; a camera that cannot be opened starts ``lost``."""
    from .sources import LiveSource, make_v4l2_device, open_source

    spec = s.source
    if spec.startswith(("v4l2:", "v4l2cv:")):
        # v4l2: the ioctl backend (driver sequence numbers), v4l2cv: OpenCV's V4L2 backend
        dev = make_v4l2_device(spec, s.width, s.height, s.fps, s.pixel_format, s.exposure, s.gain)
        # a camera that cannot be opened starts lost and is retried with backoff
        return LiveSource(spec, dev, s.fps, raise_on_first=False)
    src = open_source(spec, width=s.width, height=s.height, fps=s.fps, rate_hz=s.fps,
                      pixel_format=s.pixel_format, exposure=s.exposure, gain=s.gain,
                      camera=s.id, paced=True,
                      time_offset_s=s.time_offset_s if s.time_offset_s else None)
    if args.pace and not src.live:
        src = PacedSource(src, s.fps, args.loop)
    return src


def run(args) -> int:
    from common.transport import Heartbeat, Publisher, install_signal_handlers, set_realtime

    from .cli import load_mask
    from .pipeline import after_publish, make_state, step, upkeep_due

    if args.realtime and not 1 <= args.realtime <= 99:
        raise InputError(f"--realtime {args.realtime}: expected a priority 1-99 (0 = off)")
    s = Settings(args)
    mask = load_mask(s.mask, s.width, s.height) if s.mask else None
    src = open_node_source(s, args)
    w = src.width or s.width
    h = src.height or s.height
    if (w, h) != (s.width, s.height):
        log.warning("source gives %dx%d, config says %dx%d: using the source's size", w, h,
                    s.width, s.height)
        if mask is not None and mask.shape != (h, w):
            raise InputError(f"mask {s.mask}: {mask.shape[1]}x{mask.shape[0]}, frames {w}x{h}")
    state = make_state(s.id, w, h, threshold=s.threshold, estimator=s.estimator, mask=mask,
                       max_dots=s.max_dots, frames=s.frames, frame_decimate=s.frame_decimate)
    node = f"capture-{s.id}"
    # compile/load the kernels before the first frame counts (and before real time)
    import numpy as np

    state.detector.detect(np.zeros((h, w), np.uint8))
    state.detector.restart_background()  # the blank frame is no background estimate
    if args.realtime:  # before the first socket: the ZeroMQ threads start with it
        set_realtime(args.realtime, reset_on_fork=False)  # the trigger thread inherits it
    pub = Publisher(s.publish, bind=s.bind or None)
    hb = Heartbeat(node, "capture")
    trig = None
    if s.trigger is not None:
        from .trigger import Trigger, TriggerThread

        tcfg = s.trigger
        trig = TriggerThread(lambda: Trigger(tcfg.vendor_id, tcfg.product_id))
    stop = install_signal_handlers()
    end = time.monotonic() + args.seconds if args.seconds > 0 else None
    log.info("%s: %s -> %s (%dx%d @ %.0f Hz)", node, s.source, s.publish, w, h, s.fps)
    lat_ns = array("q")  # capture->publish of every published frame
    # --latency-log: due/capture time, capture->frame in hand, CPU of the frame's path
    t_log = array("q") if args.latency_log else None
    read_log = array("q") if args.latency_log else None
    cpu_log = array("q") if args.latency_log else None
    thread_time_ns = time.thread_time_ns
    _set_timer_slack(TIMER_SLACK_NS)
    if not args.realtime and args.sched_slice_us > 0:
        _set_sched_slice(int(args.sched_slice_us * 1000))
    # everything allocated so far lives as long as the node: out of the collector's sight, so
    # that a full collection scans only what the loop allocates (~1 ms, not ~50 ms)
    gc.collect()
    gc.freeze()
    cpu0, t_run0 = time.process_time(), time.monotonic()  # the loop's CPU use, for the exit line
    gc.disable()  # collections run in the loop, after a frame is published
    n_young = 0
    send = pub.send
    live = bool(getattr(src, "live", False))
    upkeep_ns = int(UPKEEP_AT * 1e9 / (src.rate_hz or s.fps))
    try:
        while not stop.is_set():
            if end is not None and time.monotonic() >= end:
                break
            if gc.get_count()[0] >= GC_YOUNG:  # after the last frame's send, before the wait
                n_young += 1
                gc.collect(2 if n_young % GC_FULL_EVERY == 0 else 0)
            try:
                frame = src.read()
            except Exception as e:  # a source bug must not kill the node
                hb.error(e)
                log.exception("source read failed")
                time.sleep(LOST_POLL_S)
                frame = None
            if frame is None:
                hb.state = src.state
                if src.last_error:
                    hb.last_error = src.last_error
                _status(hb, pub, state, trig)
                if src.state == "ended":
                    break
                continue
            if t_log is not None:
                t_hand = time.time_ns()
                c_hand = thread_time_ns()
            try:
                state, msgs = step(state, frame, triggered=trig.fired() if trig else False)
            except Exception as e:
                hb.error(e)
                log.exception("frame %d failed", frame.index)
                state.pending_dropped += 1
                continue
            for tp, payload in msgs:
                send(tp, payload)
            if msgs:
                # honest capture->publish: from the frame's capture (due) time to after the send
                lat = time.time_ns() - frame.t_ns
                lat_ns.append(lat)
                if t_log is not None:
                    cpu_log.append(thread_time_ns() - c_hand)
                    t_log.append(frame.t_ns)
                    read_log.append(t_hand - frame.t_ns)
                hb.item(lat * 1e-6)
                if live and upkeep_due(state):  # in the quiet part of the period
                    wait = frame.t_ns + upkeep_ns - time.time_ns()
                    if wait > 0:
                        time.sleep(wait * 1e-9)
                after_publish(state, frame)  # the detector's periodic estimate, after the send
            # housekeeping after the frame is out
            hb.state = src.state
            _status(hb, pub, state, trig)
        hb.state = "ended" if src.state == "ended" else "stopped"
        _status(hb, pub, state, trig, force=True)
        time.sleep(0.05)
    finally:
        gc.enable()
        src.close()
        if trig is not None:
            trig.close()
        pub.close()
    if lat_ns:
        a = np.frombuffer(lat_ns, np.int64) * 1e-6
        log.info("%s: %d frames, dropped %d, bad %d, latency p50 %.3f ms p99 %.3f ms max %.3f ms",
                 node, state.n_frames, state.dropped_total, state.bad_frames,
                 np.percentile(a, 50), np.percentile(a, 99), a.max())
    if t_log is not None:
        np.save(args.latency_log, np.stack([np.frombuffer(t_log, np.int64),
                                            np.frombuffer(lat_ns, np.int64),
                                            np.frombuffer(read_log, np.int64),
                                            np.frombuffer(cpu_log, np.int64)], axis=1))
    print(f"{node}: {state.n_frames} frames, {state.n_dots} dots, dropped {state.dropped_total}, "
          f"bad frames {state.bad_frames}, overflow {state.overflow_total}, "
          f"cpu {time.process_time() - cpu0:.2f} s in {time.monotonic() - t_run0:.1f} s",
          file=sys.stderr)
    return 0


def _set_timer_slack(ns: int) -> None:
    """Linux: the node's sleeps end within ``ns`` of their deadline (prctl PR_SET_TIMERSLACK)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0) != 0:  # PR_SET_TIMERSLACK
            log.debug("prctl(PR_SET_TIMERSLACK) failed: errno %d", ctypes.get_errno())
    except (OSError, AttributeError) as e:
        log.debug("no timer slack setting: %s", e)


def _set_sched_slice(ns: int) -> None:
    """Linux >= 6.12: ask for an EEVDF slice of ``ns`` for every thread of the node (policy and
    nice unchanged; ignored by older kernels, which do not read ``sched_runtime`` of a
    SCHED_OTHER task)."""
    if not sys.platform.startswith("linux") or os.uname().machine not in _SCHED_SETATTR:
        return
    import ctypes
    import struct

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        nice = os.getpriority(os.PRIO_PROCESS, 0)
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except (OSError, ValueError) as e:
        log.debug("no scheduler slice setting: %s", e)
        return
    # struct sched_attr (SCHED_ATTR_SIZE_VER1): size, policy, flags, nice, priority, runtime,
    # deadline, period, util_min, util_max
    attr = ctypes.create_string_buffer(struct.pack("IIQiIQQQII", 56, 0, 0, nice, 0, ns, 0, 0,
                                                   0, 0))
    for tid in tids:
        if os.sched_getscheduler(tid) != os.SCHED_OTHER:
            continue  # a real-time policy set from outside is kept
        if libc.syscall(_SCHED_SETATTR[os.uname().machine], tid, attr, 0) != 0:
            log.debug("sched_setattr(%d) failed: errno %d", tid, ctypes.get_errno())


_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274}


def _status(hb, pub, state, trig, force=False) -> None:
    if not force and not hb.is_due():
        return
    hb.dropped = state.dropped_total + state.bad_frames
    hb.rejected = state.bad_frames
    hb.extra = {"overflow": int(state.overflow_total),
                "blobs_rejected": int(state.blobs_rejected_total),
                "frames": int(state.n_frames), "trigger": int(state.trigger),
                "camera": state.cam}
    if state.last_error:
        hb.last_error = state.last_error
    if trig is not None and trig.error:
        hb.extra["trigger_error"] = trig.error
    if force:
        pub.send(hb.topic, hb.payload())
    else:
        hb.publish_if_due(pub)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return run(args)
    except (InputError, DeviceError) as e:
        print(f"capture-node: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # e.g. the endpoint cannot be bound
        print(f"capture-node: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
