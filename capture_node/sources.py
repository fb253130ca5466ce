"""Frame sources of the capture node behind one interface (SPEC §2 ``SRC``).

``open_source(spec, ...)`` returns a :class:`FrameSource`; ``source.read()`` returns the next
:class:`Frame` or None (offline: end of stream; live: no frame now — the camera is lost and being
retried, see ``source.state``).  Specs:

``v4l2:/dev/videoN`` (default backend)
    A live camera through the kernel's V4L2 ioctls (:class:`capture_node.v4l2.V4L2Camera`: mmap
    streaming, pixel format GREY, YUYV or MJPG, size, frame rate, manual exposure, gain).  Each
    frame carries the driver's buffer sequence number and its timestamp converted to
    CLOCK_REALTIME (the time of arrival when the driver gives none).
``v4l2cv:/dev/videoN``
    The same camera through OpenCV's V4L2 backend (:class:`V4L2Device`): no sequence number, so
    missed frames are found from the timestamps only.  The fallback for a driver the ioctl
    backend does not handle.
``video:PATH``, ``images:GLOB``
    Offline: frames numbered from 0 in source order, ``t_ns = index / rate``; a frame that cannot
    be read is skipped and counted in the next frame's ``dropped``.
``sim:SPEC``
    The simulated studio (:class:`common.sim.frames.SimFrameSource`).
``replay:SESSION``
    Frames stored in a session's ``frame/<cam>`` stream.

Live cameras: :class:`LiveSource` wraps a *device* (anything with ``open()``, ``read() ->
(ok, image, t_ns or None[, sequence or None[, colour]])`` and ``close()``;
:class:`capture_node.v4l2.V4L2Camera` or :class:`V4L2Device` for real cameras, fakes in the
tests).  A :class:`DeviceError` from ``read`` (the device vanished), or no frame for longer than
``stall_s``, marks the source ``lost``; it is reopened with exponential backoff (``BACKOFF_S``).
Missed frames are counted from the driver's sequence numbers when the device gives them and they
continue the previous frame's (``sequence − previous − 1``; a counter that goes back, as after a
reopen, is a restarted stream), else from the timestamps (the thesis's missed-frame detection: a
gap of ``dt`` at frame period ``T`` lost ``round(dt / T) - 1`` frames); the frame counter jumps
by as much, so frames lost during an outage are counted too.
"""
from __future__ import annotations

import collections
import glob as _glob
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import DeviceError, InputError

log = logging.getLogger(__name__)

BACKOFF_S = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
STALL_S = 1.0
PIXEL_FORMATS = ("GREY", "YUYV", "MJPG")
MAX_CONSECUTIVE_BAD = 50
STARTUP_FRAMES = 60


@dataclass
class Frame:
    """One frame of a source.

    Attributes
    ----------
    index : int
        Camera frame counter (jumps over lost frames).
    t_ns : int
        Capture time, CLOCK_REALTIME ns (offline: index / rate).
    image : (H, W) uint8 or uint16 ndarray
        Grayscale image.
    dropped : int
        Frames lost or unreadable since the previous frame.
    color : (H, W, 3) uint8 BGR ndarray or None
        The colour image when the source has one (for ``frame/<cam>`` ycrcb8/jpeg).
    """

    index: int
    t_ns: int
    image: np.ndarray
    dropped: int = 0
    color: np.ndarray | None = None


class LazyColorFrame(Frame):
    """A :class:`Frame` whose ``color`` is made on first use from a zero-argument callable
    (a live camera's BGR image is needed only for the frames published on ``frame/<cam>``)."""

    @property
    def color(self):
        c = self.__dict__.get("_color")
        if callable(c):
            c = self.__dict__["_color"] = c()
        return c

    @color.setter
    def color(self, value):
        self.__dict__["_color"] = value


def to_gray(img: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """(gray, colour or None) of an OpenCV image (gray, BGR or BGRA)."""
    if img.ndim == 2:
        return img, None
    if img.ndim == 3 and img.shape[2] == 1:
        return img[:, :, 0], None
    if img.ndim == 3 and img.shape[2] in (3, 4):
        import cv2

        bgr = img[:, :, :3] if img.shape[2] == 4 else img
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), np.ascontiguousarray(bgr)
    raise ValueError(f"image of shape {img.shape} is neither grayscale nor BGR")


class FrameSource:
    """Base class: ``read() -> Frame | None``, ``close()``, iteration, ``state``.

    Attributes
    ----------
    spec : str
    width, height : int or None
        Frame size when known in advance.
    rate_hz : float
    live : bool
        True for cameras (and paced simulations): ``read`` returning None is not the end.
    state : str
        ``ok``, ``lost`` (live, being retried) or ``ended``.
    """

    live = False

    def __init__(self, spec: str, rate_hz: float):
        self.spec = spec
        self.rate_hz = float(rate_hz)
        self.width = None
        self.height = None
        self.state = "ok"
        self.last_error = ""

    def read(self) -> Frame | None:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __iter__(self):
        while True:
            f = self.read()
            if f is None:
                if self.live and self.state != "ended":
                    continue
                return
            yield f

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --------------------------------------------------------------------------
# offline sources
# --------------------------------------------------------------------------
class ImagesSource(FrameSource):
    """``images:GLOB``: the matching files in lexicographic order."""

    def __init__(self, pattern: str, rate_hz: float):
        super().__init__(f"images:{pattern}", rate_hz)
        self.files = sorted(_glob.glob(pattern))
        if not self.files:
            raise InputError(f"images:{pattern}: no file matches")
        self._i = 0
        self._pending_drop = 0

    def read(self) -> Frame | None:
        import cv2

        while self._i < len(self.files):
            i = self._i
            self._i += 1
            img = cv2.imread(self.files[i], cv2.IMREAD_UNCHANGED)
            if img is None or img.dtype not in (np.uint8, np.uint16):
                log.warning("%s: unreadable image, skipped", self.files[i])
                self.last_error = f"{self.files[i]}: unreadable"
                self._pending_drop += 1
                continue
            gray, color = to_gray(img)
            d, self._pending_drop = self._pending_drop, 0
            return Frame(i, int(round(i / self.rate_hz * 1e9)), np.ascontiguousarray(gray), d,
                         color)
        self.state = "ended"
        return None


class VideoSource(FrameSource):
    """``video:PATH``: any file OpenCV reads; corrupt frames are skipped and counted."""

    def __init__(self, path: str, rate_hz: float):
        import cv2

        super().__init__(f"video:{path}", rate_hz)
        if not Path(path).is_file():
            raise InputError(f"video:{path}: no such file")
        self.cap = cv2.VideoCapture(path)
        if not self.cap.isOpened():
            raise InputError(f"video:{path}: OpenCV cannot open it (corrupt or unknown format)")
        n = self.cap.get(cv2.CAP_PROP_FRAME_COUNT)
        self.n_frames = int(n) if n and n > 0 else None
        self.width = int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH)) or None
        self.height = int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) or None
        self._i = 0
        self._pending_drop = 0

    def read(self) -> Frame | None:
        bad = 0
        while True:
            if self.n_frames is not None and self._i >= self.n_frames:
                break
            i = self._i
            self._i += 1
            ok, img = self.cap.read()
            if ok and img is not None:
                gray, color = to_gray(img)
                d, self._pending_drop = self._pending_drop, 0
                return Frame(i, int(round(i / self.rate_hz * 1e9)), np.ascontiguousarray(gray),
                             d, color)
            if self.n_frames is None:
                break
            bad += 1
            self._pending_drop += 1
            self.last_error = f"{self.spec}: frame {i} unreadable"
            log.warning("%s: frame %d unreadable, skipped", self.spec, i)
            if bad >= MAX_CONSECUTIVE_BAD:
                self.last_error = f"{self.spec}: {bad} unreadable frames in a row, giving up"
                break
        self.state = "ended"
        return None

    def close(self) -> None:
        self.cap.release()


class ReplaySource(FrameSource):
    """``replay:SESSION``: frames of the session's ``frame/<cam>`` stream."""

    def __init__(self, session: str, cam_id: str, rate_hz: float | None):
        from common.sessions import SessionReader

        self.reader = SessionReader(session)
        super().__init__(f"replay:{session}", rate_hz or float(self.reader.rate_hz))
        topic = f"frame/{cam_id}"
        if topic not in self.reader.topics:
            raise InputError(f"replay:{session}: no stream {topic!r} (has {self.reader.topics})")
        self._it = iter(self.reader.records(topic))
        self._pending_drop = 0

    def read(self) -> Frame | None:
        from common.messages import MessageError, decode

        for rec in self._it:
            try:
                m = decode(rec.payload, "frame")
                img, color = decode_frame(m)
            except (MessageError, ValueError) as e:
                self._pending_drop += 1
                self.last_error = f"{self.spec}: {e}"
                continue
            d, self._pending_drop = self._pending_drop, 0
            return Frame(int(m["frame"]), int(m["t_ns"]), img, d, color)
        self.state = "ended"
        return None


def decode_frame(m: dict) -> tuple[np.ndarray, np.ndarray | None]:
    """(gray, colour or None) of a decoded ``frame`` message."""
    import cv2

    w, h, enc, data = m["width"], m["height"], m["encoding"], m["data"]
    if enc == "gray8":
        if len(data) != w * h:
            raise ValueError(f"gray8 frame of {len(data)} bytes for {w}x{h}")
        return np.frombuffer(data, np.uint8).reshape(h, w).copy(), None
    if enc in ("bgr8", "ycrcb8"):
        if len(data) != w * h * 3:
            raise ValueError(f"{enc} frame of {len(data)} bytes for {w}x{h}")
        img = np.frombuffer(data, np.uint8).reshape(h, w, 3)
        bgr = img.copy() if enc == "bgr8" else cv2.cvtColor(img, cv2.COLOR_YCrCb2BGR)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), bgr
    if enc == "jpeg":
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError("undecodable jpeg frame")
        return to_gray(img)
    raise ValueError(f"unknown frame encoding {enc!r}")


#: frames a paced simulated camera buffers before it overwrites the oldest (V4L2 buffer count)
BUFFERS = 4
#: a paced simulated camera renders its next frame this long before the frame is due, at least
#: (s): in the quiet end of the frame period, not right after its last send, when the other
#: cameras' detection and the reconstruct node's step of that frame need the CPUs
RENDER_LEAD_MIN_S = 0.002
#: ... and at least this many times its slowest render (wall) of the last RENDER_WINDOW frames;
#: a lead of a period or more renders right after the send
RENDER_LEAD_FACTOR = 3.0
RENDER_WINDOW = 64
#: give up the CPU to the runnable threads of the same priority (a no-op where unsupported)
_yield = getattr(os, "sched_yield", lambda: None)


class SimSource(FrameSource):
    """``sim:SPEC``: wraps :class:`common.sim.frames.SimFrameSource`.

    ``paced`` (the node) delivers frames at their times like a camera; offline (``lumocap
    detect``) they come as fast as they are rendered with ``t_ns = index / rate``.

    Paced, the render stands in for a camera's exposure and readout, which cost a real
    camera's host nothing: the next frame is rendered :attr:`render_lead_s` before it is due
    (the slowest recent render times ``RENDER_LEAD_FACTOR``, at least ``RENDER_LEAD_MIN_S``),
    so that it falls in the quiet part of the period, then the source sleeps to the due time.
    A render that cannot start that early (high rates, slow renders) starts right after the
    last frame's send, after giving way to the threads the send woke; a late render delays its
    frame, it never drops it.  A reader more than ``BUFFERS`` frames behind loses the oldest
    (as a V4L2 camera does).  ``clock_ns`` and ``sleep`` are injectable for tests.
    """

    def __init__(self, spec: str, cam_id: str, rate_hz: float, paced: bool = False,
                 offset_s: float | None = None, clock_ns=time.time_ns, sleep=time.sleep):
        try:
            from common.sim.frames import SimFrameSource
        except ImportError as e:
            raise InputError(f"sim:{spec}: the simulator is not available ({e})") from None
        super().__init__(f"sim:{spec}", rate_hz)
        self.paced = paced
        self.live = paced
        kw = {} if offset_s is None else {"offset_s": float(offset_s)}
        # times relative to the take; a paced source adds its clock at the first read (after the
        # node has loaded its kernels), unless the spec has a studio-wide epoch_ns
        self.sim = SimFrameSource(spec, cam_id, t0_ns=0, **kw)
        self.has_epoch = getattr(self.sim, "epoch_ns", None) is not None
        self.width, self.height = int(self.sim.width), int(self.sim.height)
        self.rate_hz = float(self.sim.rate_hz)
        self.clock_ns, self.sleep = clock_ns, sleep
        self._period_ns = 1e9 / self.rate_hz
        self._it = iter(self.sim)
        self._prev = None
        self._prev_t = None  # due time (ns) of the last frame delivered
        self._t0 = None
        self._n = 0
        self._render_ns = collections.deque(maxlen=RENDER_WINDOW)  # recent renders (wall)
        self.renders_early = 0  # renders started at the lead time (else right after the send)

    @property
    def render_lead_s(self) -> float:
        """How long before its due time the next frame is rendered (s)."""
        slow = max(self._render_ns) * 1e-9 if self._render_ns else 0.0
        return max(RENDER_LEAD_MIN_S, RENDER_LEAD_FACTOR * slow)

    def read(self) -> Frame | None:
        paced = self.paced
        if paced and self._prev is not None:
            now = self.clock_ns()
            # like a camera with BUFFERS buffers: a reader further behind loses the oldest
            n_due = int((now - self._prev_t) / self._period_ns)  # frames after _prev due by now
            if n_due - 1 >= BUFFERS:
                self.sim.skip_to = self._prev + n_due - BUFFERS + 1
            # the next frame is due a period after the last one at the earliest (a dropped
            # frame of the simulator makes it later): render it the lead time before that
            start = self._prev_t + self._period_ns - self.render_lead_s * 1e9
            if start > now:
                self.renders_early += 1
                self.sleep((start - now) * 1e-9)
            else:
                # no quiet time left: the threads the last frame's send woke (ZeroMQ's I/O
                # thread, at the node's priority under --realtime, where it could not preempt
                # this one) run first, as they would while a camera's reader blocks
                _yield()
        r0 = self.clock_ns() if paced else 0
        try:
            k, t_ns, img = next(self._it)
        except StopIteration:
            self.state = "ended"
            return None
        if paced:
            now = self.clock_ns()
            if self._prev is not None:
                self._render_ns.append(now - r0)
            if not self.has_epoch:
                # the first frame is "now"; during start-up (lazy initialisations of the
                # renderer) a frame more than 2 periods late re-anchors the clock instead of
                # piling up latency
                if self._t0 is None or (self._n < STARTUP_FRAMES
                                        and now - (t_ns + self._t0) > 2 * self._period_ns):
                    self._t0 = now - t_ns
                t_ns += self._t0
            wait = (t_ns - now) * 1e-9
            if wait > 0:
                self.sleep(wait)
            self._prev_t = t_ns
        self._n += 1
        d = 0 if self._prev is None else max(0, k - self._prev - 1)
        self._prev = k
        return Frame(int(k), int(t_ns), np.ascontiguousarray(img), d)


# --------------------------------------------------------------------------
# live cameras
# --------------------------------------------------------------------------
class V4L2Device:
    """A V4L2 camera through ``cv2.VideoCapture(path, cv2.CAP_V4L2)`` (``v4l2cv:``, the fallback).

    ``read()`` returns ``(ok, image, t_ns)`` with ``t_ns`` the driver's buffer timestamp
    converted to CLOCK_REALTIME (None when the driver gives none).
    """

    def __init__(self, path: str, width: int, height: int, fps: float, pixel_format: str = "GREY",
                 exposure: float = -1.0, gain: float = -1.0):
        if pixel_format not in PIXEL_FORMATS:
            raise InputError(f"pixel_format {pixel_format!r} not one of {list(PIXEL_FORMATS)}")
        self.path = path
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.pixel_format = pixel_format
        self.exposure, self.gain = exposure, gain
        self.cap = None

    def open(self) -> None:
        import cv2

        if not Path(self.path).exists():
            raise DeviceError(f"v4l2:{self.path}: no such device")
        cap = cv2.VideoCapture(self.path, cv2.CAP_V4L2)
        if not cap.isOpened():
            raise DeviceError(f"v4l2:{self.path}: cannot open (permission? in use? check "
                              "`v4l2-ctl --list-devices` and that the user is in group video)")
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.pixel_format))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        cap.set(cv2.CAP_PROP_FPS, self.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 4)
        if self.pixel_format == "GREY":
            cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
        if self.exposure >= 0:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2 "manual" mode
            cap.set(cv2.CAP_PROP_EXPOSURE, self.exposure)
        if self.gain >= 0:
            cap.set(cv2.CAP_PROP_GAIN, self.gain)
        if hasattr(cv2, "CAP_PROP_READ_TIMEOUT_MSEC"):
            cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, int(STALL_S * 1000))
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if (w, h) != (self.width, self.height):
            cap.release()
            raise DeviceError(f"v4l2:{self.path}: the driver gives {w}x{h}, "
                              f"configured {self.width}x{self.height}")
        self.cap = cap

    def read(self):
        import cv2

        if self.cap is None:
            return False, None, None
        ok, img = self.cap.read()
        if not ok or img is None:
            return False, None, None
        t_ms = self.cap.get(cv2.CAP_PROP_POS_MSEC)
        t_ns = None
        if t_ms and t_ms > 0:
            # V4L2 buffer timestamps are CLOCK_MONOTONIC: shift them to CLOCK_REALTIME
            mono = int(t_ms * 1e6)
            now_mono = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
            if 0 <= now_mono - mono < 10_000_000_000:
                t_ns = time.time_ns() - (now_mono - mono)
        if img.ndim == 3 and img.shape[2] == 2:  # raw YUYV: Y is the first channel
            img = img[:, :, 0]
        return True, img, t_ns

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None


class LiveSource(FrameSource):
    """A live camera: reopen with backoff when lost, count missed frames from the driver's
    sequence numbers (else timestamps).

    Parameters
    ----------
    device : object with ``open()``, ``read()``, ``close()``
        ``read() -> (ok, image, t_ns | None)`` or ``(ok, image, t_ns | None, sequence | None)``
        or ``(ok, gray, t_ns | None, sequence | None, colour)`` with ``colour`` None, a BGR
        image or a zero-argument callable making it (:class:`LazyColorFrame`); it may raise
        :class:`DeviceError` (device gone: the source is lost at once).
    clock : callable returning seconds (monotonic), injectable for tests
    now_ns : callable returning CLOCK_REALTIME ns, injectable for tests
    sleep : callable(seconds)
    raise_on_first : bool
        Raise :class:`DeviceError` when the first open fails (``lumocap detect``); else start
        ``lost`` and retry (the node: an unreadable device is a status, not a crash).
    """

    live = True

    def __init__(self, spec: str, device, rate_hz: float, stall_s: float = STALL_S,
                 backoff_s=BACKOFF_S, clock=time.monotonic, now_ns=time.time_ns,
                 sleep=time.sleep, raise_on_first: bool = True):
        super().__init__(spec, rate_hz)
        self.device = device
        self.stall_s = stall_s
        self.backoff_s = tuple(backoff_s)
        self.clock, self.now_ns, self.sleep = clock, now_ns, sleep
        self.period_ns = 1e9 / self.rate_hz
        self.index = -1
        self.last_t_ns = None
        self.last_seq = None
        self.dropped_total = 0
        self.seq_drops = 0
        self.time_drops = 0
        self.seq_restarts = 0
        self._device_error = ""
        self._last_driver_time = False
        self.reopens = 0
        self.lost_events = 0
        self._attempt = 0
        self._retry_at = 0.0
        self._open = False
        self._last_frame_clock = None
        self.state = "lost"
        self._try_open(first=True, raise_error=raise_on_first)

    def _try_open(self, first=False, raise_error=False) -> None:
        try:
            self.device.open()
        except DeviceError as e:
            if raise_error:
                raise
            self.state = "lost"
            self._schedule_retry(str(e))
            return
        self._open = True
        self._last_frame_clock = self.clock()
        warnings = getattr(self.device, "warnings", None)
        if warnings:  # e.g. a driver that cannot set the frame rate: shown in the status
            self.last_error = f"{self.spec}: " + "; ".join(warnings)
        self.last_seq = None  # a reopened device restarts its sequence numbers
        if first:
            self.state = "ok"
            self._attempt = 0
        else:  # still lost until a frame comes (a camera that opens but stays dark backs off)
            self.reopens += 1
            log.info("%s: camera reopened, waiting for frames", self.spec)

    def _schedule_retry(self, why: str) -> None:
        delay = self.backoff_s[min(self._attempt, len(self.backoff_s) - 1)]
        self._attempt += 1
        self._retry_at = self.clock() + delay
        self.last_error = why
        log.warning("%s; retry in %.1f s", why, delay)

    def _lose(self, why: str) -> None:
        if self.state != "lost":
            self.lost_events += 1
        self.state = "lost"
        try:
            self.device.close()
        finally:
            self._open = False
        self._schedule_retry(why)

    def read(self) -> Frame | None:
        if not self._open:
            wait = self._retry_at - self.clock()
            if wait > 0:
                self.sleep(min(wait, 0.1))
                return None
            self._try_open()
            if not self._open:
                return None
        try:
            r = self.device.read()
        except DeviceError as e:  # vanished mid-stream (ENODEV) or failed (EIO)
            self._lose(str(e))
            return None
        ok, img, t_ns = r[0], r[1], r[2]
        if not ok:
            why = getattr(self.device, "last_error", "")
            if why and why != self._device_error:  # a corrupt buffer, skipped
                self._device_error = why
                self.last_error = f"{self.spec}: {why}"
            if self.clock() - self._last_frame_clock > self.stall_s:
                self._lose("no frame for %.1f s (stalled or unplugged)" % self.stall_s)
            else:
                self.sleep(0.001)
            return None
        seq = r[3] if len(r) > 3 else None
        self._last_frame_clock = self.clock()
        if self.state != "ok":
            self.state = "ok"
            self._attempt = 0
            log.info("%s: camera back", self.spec)
        driver_time = t_ns is not None
        if t_ns is None:
            t_ns = self.now_ns()
        dropped = self._count_dropped(int(t_ns), seq, driver_time)
        self.index += 1 + dropped
        self.last_t_ns = t_ns
        self.dropped_total += dropped
        if len(r) > 4:  # the device gave (gray, colour or a maker of it) itself
            cls = LazyColorFrame if callable(r[4]) else Frame
            return cls(self.index, int(t_ns), np.ascontiguousarray(img), dropped, r[4])
        try:
            gray, color = to_gray(img)
        except ValueError as e:
            self.last_error = str(e)
            return Frame(self.index, int(t_ns), np.zeros((0, 0), np.uint8), dropped)
        return Frame(self.index, int(t_ns), np.ascontiguousarray(gray), dropped, color)

    def _count_dropped(self, t_ns: int, seq: int | None, driver_time: bool = True) -> int:
        """Frames missed before this one: from the driver's sequence number when it has one
        and it continues the previous frame's, else from the timestamps."""
        by_time = None
        if self.last_t_ns is not None:
            by_time = max(0, int(round((t_ns - self.last_t_ns) / self.period_ns)) - 1)
        last_seq, self.last_seq = self.last_seq, seq
        # the times can vouch for a sequence jump only when both are the driver's (arrival
        # times bunch up when queued buffers are read late)
        both_driver, self._last_driver_time = self._last_driver_time and driver_time, driver_time
        if seq is not None and last_seq is not None:
            step = (int(seq) - last_seq) & 0xFFFFFFFF  # __u32 counter: wraps
            if 0 < step < 1 << 31:
                by_seq = step - 1
                # a counter cannot run faster than time: a jump far beyond what the timestamps
                # allow is a driver glitch, not lost frames
                if by_time is None or not both_driver or by_seq <= 2 * by_time + 10:
                    self.seq_drops += by_seq
                    return by_seq
                log.warning("%s: sequence jumped by %d but only %.0f frame periods passed; "
                            "counting from the timestamps", self.spec, step, by_time + 1)
            else:  # the counter went back (or repeated): the driver restarted its stream
                self.seq_restarts += 1
                log.info("%s: sequence went from %d to %d (stream restarted); counting from "
                         "the timestamps", self.spec, last_seq, seq)
        if by_time is None:
            return 0
        self.time_drops += by_time
        return by_time

    def close(self) -> None:
        self.device.close()
        self._open = False
        self.state = "ended"


def make_v4l2_device(spec: str, width: int, height: int, fps: float, pixel_format: str = "GREY",
                     exposure: float = -1.0, gain: float = -1.0):
    """The camera device of a ``v4l2:PATH`` (ioctl backend, the default) or ``v4l2cv:PATH``
    (OpenCV backend) source, for :class:`LiveSource`."""
    scheme, _, path = spec.partition(":")
    if not path:
        raise InputError(f"source {spec!r}: no device path (e.g. v4l2:/dev/video0)")
    if scheme == "v4l2":
        from .v4l2 import V4L2Camera

        return V4L2Camera(path, width, height, fps, pixel_format, exposure, gain)
    if scheme == "v4l2cv":
        return V4L2Device(path, width, height, fps, pixel_format, exposure, gain)
    raise InputError(f"source {spec!r}: not a camera (v4l2:PATH or v4l2cv:PATH)")


def open_source(spec: str, *, width: int = 640, height: int = 480, fps: float = 60.0,
                rate_hz: float | None = None, pixel_format: str = "GREY",
                exposure: float = -1.0, gain: float = -1.0, camera: str = "cam",
                paced: bool = False, time_offset_s: float | None = None) -> FrameSource:
    """The :class:`FrameSource` of a SPEC §2 source string.

    ``rate_hz`` (default ``fps``) numbers offline frames; ``paced`` makes ``sim:`` deliver frames
    at camera speed (the node does, ``lumocap detect`` does not).

    Raises
    ------
    InputError
        Unknown scheme, missing file, no matching image, unknown pixel format.
    DeviceError
        A camera that cannot be opened.
    """
    if not isinstance(spec, str) or ":" not in spec:
        raise InputError(f"source {spec!r}: expected v4l2:/dev/videoN, v4l2cv:/dev/videoN, "
                         "video:PATH, images:GLOB, sim:SPEC or replay:SESSION")
    scheme, _, rest = spec.partition(":")
    rate = float(rate_hz or fps)
    if not rate > 0 or not math.isfinite(rate):
        raise InputError(f"source {spec}: rate must be positive, got {rate}")
    if scheme in ("v4l2", "v4l2cv"):
        return LiveSource(spec, make_v4l2_device(spec, width, height, fps, pixel_format,
                                                 exposure, gain), fps)
    if scheme == "video":
        return VideoSource(rest, rate)
    if scheme == "images":
        return ImagesSource(rest, rate)
    if scheme == "sim":
        return SimSource(rest, camera, rate, paced=paced, offset_s=time_offset_s)
    if scheme == "replay":
        return ReplaySource(rest, camera, rate_hz)
    raise InputError(f"source {spec!r}: unknown scheme {scheme!r} (v4l2, v4l2cv, video, images, "
                     "sim, replay)")
