"""A V4L2 camera through the kernel's ioctls (mmap streaming), with the driver's buffer
sequence number and timestamp.

OpenCV's V4L2 backend hides ``v4l2_buffer.sequence`` and the timestamp flags, so missed frames
could only be guessed from timestamps.  :class:`V4L2Camera` talks to the driver directly: QUERYCAP,
S_FMT (GREY, YUYV, MJPG), S_PARM (frame rate), QUERYCTRL/S_CTRL (manual exposure, gain),
REQBUFS/QUERYBUF/mmap/QBUF/STREAMON, then poll + DQBUF per frame.  ``read()`` returns
``(ok, gray, t_ns, sequence, colour)``: the buffer timestamp converted to CLOCK_REALTIME (from
CLOCK_MONOTONIC when the buffer flags say so) and the driver's frame sequence number, from which
:class:`capture_node.sources.LiveSource` counts the dropped frames.

Every system call goes through one small object (:class:`LinuxSys`: ``open``, ``close``,
``ioctl``, ``mmap``, ``poll``) so that the tests can put a fake driver at that boundary; the
fake checks the size and direction encoded in every request number and reads and writes the
kernel's byte offsets itself, so a wrong struct layout fails the tests.

Struct layouts are those of ``include/uapi/linux/videodev2.h`` on 64-bit Linux (x86_64, aarch64);
:func:`check_abi` asserts their sizes and the field offsets the code depends on at import.
"""
from __future__ import annotations

import ctypes
import errno
import logging
import math
import mmap
import os
import select
import time
from fractions import Fraction

import numpy as np

from common.errors import DeviceError, InputError

log = logging.getLogger(__name__)

_u8, _u32, _s32 = ctypes.c_uint8, ctypes.c_uint32, ctypes.c_int32

# --------------------------------------------------------------------------
# ioctl request numbers (asm-generic/ioctl.h)
# --------------------------------------------------------------------------
_IOC_NONE, _IOC_WRITE, _IOC_READ = 0, 1, 2


def _IOC(direction: int, typ: str, nr: int, size: int) -> int:
    return (direction << 30) | (size << 16) | (ord(typ) << 8) | nr


def _IOR(typ, nr, struct):
    return _IOC(_IOC_READ, typ, nr, ctypes.sizeof(struct))


def _IOW(typ, nr, struct):
    return _IOC(_IOC_WRITE, typ, nr, ctypes.sizeof(struct))


def _IOWR(typ, nr, struct):
    return _IOC(_IOC_READ | _IOC_WRITE, typ, nr, ctypes.sizeof(struct))


def ioc_size(request: int) -> int:
    """The argument size encoded in an ioctl request number."""
    return (request >> 16) & 0x3FFF


def ioc_dir(request: int) -> int:
    """The direction bits (``_IOC_READ``/``_IOC_WRITE``) of an ioctl request number."""
    return (request >> 30) & 3


def fourcc(code: str) -> int:
    """``v4l2_fourcc(a, b, c, d)`` of a 4-character code."""
    if len(code) != 4:
        raise ValueError(f"fourcc {code!r} is not 4 characters")
    a, b, c, d = (ord(ch) for ch in code)
    return a | (b << 8) | (c << 16) | (d << 24)


def fourcc_str(value: int) -> str:
    return "".join(chr((value >> (8 * i)) & 0xFF) for i in range(4))


# --------------------------------------------------------------------------
# structs (videodev2.h, 64-bit)
# --------------------------------------------------------------------------
class v4l2_capability(ctypes.Structure):
    _fields_ = [("driver", _u8 * 16), ("card", _u8 * 32), ("bus_info", _u8 * 32),
                ("version", _u32), ("capabilities", _u32), ("device_caps", _u32),
                ("reserved", _u32 * 3)]


class v4l2_pix_format(ctypes.Structure):
    _fields_ = [("width", _u32), ("height", _u32), ("pixelformat", _u32), ("field", _u32),
                ("bytesperline", _u32), ("sizeimage", _u32), ("colorspace", _u32),
                ("priv", _u32), ("flags", _u32), ("ycbcr_enc", _u32), ("quantization", _u32),
                ("xfer_func", _u32)]


class _v4l2_format_union(ctypes.Union):
    # the kernel's union holds struct v4l2_window (pointers): 8-byte aligned, 200 bytes
    _fields_ = [("pix", v4l2_pix_format), ("raw_data", _u8 * 200),
                ("_align", ctypes.c_void_p * 25)]


class v4l2_format(ctypes.Structure):
    _fields_ = [("type", _u32), ("fmt", _v4l2_format_union)]


class v4l2_fmtdesc(ctypes.Structure):
    _fields_ = [("index", _u32), ("type", _u32), ("flags", _u32), ("description", _u8 * 32),
                ("pixelformat", _u32), ("mbus_code", _u32), ("reserved", _u32 * 3)]


class v4l2_fract(ctypes.Structure):
    _fields_ = [("numerator", _u32), ("denominator", _u32)]


class v4l2_captureparm(ctypes.Structure):
    _fields_ = [("capability", _u32), ("capturemode", _u32), ("timeperframe", v4l2_fract),
                ("extendedmode", _u32), ("readbuffers", _u32), ("reserved", _u32 * 4)]


class _v4l2_streamparm_union(ctypes.Union):
    _fields_ = [("capture", v4l2_captureparm), ("raw_data", _u8 * 200)]


class v4l2_streamparm(ctypes.Structure):
    _fields_ = [("type", _u32), ("parm", _v4l2_streamparm_union)]


class v4l2_requestbuffers(ctypes.Structure):
    _fields_ = [("count", _u32), ("type", _u32), ("memory", _u32), ("capabilities", _u32),
                ("flags", _u8), ("reserved", _u8 * 3)]


class timeval(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_usec", ctypes.c_long)]


class v4l2_timecode(ctypes.Structure):
    _fields_ = [("type", _u32), ("flags", _u32), ("frames", _u8), ("seconds", _u8),
                ("minutes", _u8), ("hours", _u8), ("userbits", _u8 * 4)]


class _v4l2_buffer_m(ctypes.Union):
    _fields_ = [("offset", _u32), ("userptr", ctypes.c_ulong), ("planes", ctypes.c_void_p),
                ("fd", _s32)]


class v4l2_buffer(ctypes.Structure):
    _fields_ = [("index", _u32), ("type", _u32), ("bytesused", _u32), ("flags", _u32),
                ("field", _u32), ("timestamp", timeval), ("timecode", v4l2_timecode),
                ("sequence", _u32), ("memory", _u32), ("m", _v4l2_buffer_m), ("length", _u32),
                ("reserved2", _u32), ("request_fd", _s32)]


class v4l2_control(ctypes.Structure):
    _fields_ = [("id", _u32), ("value", _s32)]


class v4l2_queryctrl(ctypes.Structure):
    _fields_ = [("id", _u32), ("type", _u32), ("name", _u8 * 32), ("minimum", _s32),
                ("maximum", _s32), ("step", _s32), ("default_value", _s32), ("flags", _u32),
                ("reserved", _u32 * 2)]


VIDIOC_QUERYCAP = _IOR("V", 0, v4l2_capability)
VIDIOC_ENUM_FMT = _IOWR("V", 2, v4l2_fmtdesc)
VIDIOC_G_FMT = _IOWR("V", 4, v4l2_format)
VIDIOC_S_FMT = _IOWR("V", 5, v4l2_format)
VIDIOC_REQBUFS = _IOWR("V", 8, v4l2_requestbuffers)
VIDIOC_QUERYBUF = _IOWR("V", 9, v4l2_buffer)
VIDIOC_QBUF = _IOWR("V", 15, v4l2_buffer)
VIDIOC_DQBUF = _IOWR("V", 17, v4l2_buffer)
VIDIOC_STREAMON = _IOW("V", 18, ctypes.c_int)
VIDIOC_STREAMOFF = _IOW("V", 19, ctypes.c_int)
VIDIOC_G_PARM = _IOWR("V", 21, v4l2_streamparm)
VIDIOC_S_PARM = _IOWR("V", 22, v4l2_streamparm)
VIDIOC_G_CTRL = _IOWR("V", 27, v4l2_control)
VIDIOC_S_CTRL = _IOWR("V", 28, v4l2_control)
VIDIOC_QUERYCTRL = _IOWR("V", 36, v4l2_queryctrl)

V4L2_BUF_TYPE_VIDEO_CAPTURE = 1
V4L2_MEMORY_MMAP = 1
V4L2_FIELD_ANY, V4L2_FIELD_NONE = 0, 1
V4L2_CAP_VIDEO_CAPTURE = 0x00000001
V4L2_CAP_VIDEO_CAPTURE_MPLANE = 0x00001000
V4L2_CAP_STREAMING = 0x04000000
V4L2_CAP_DEVICE_CAPS = 0x80000000
V4L2_CAP_TIMEPERFRAME = 0x1000
V4L2_BUF_FLAG_MAPPED = 0x00000001
V4L2_BUF_FLAG_QUEUED = 0x00000002
V4L2_BUF_FLAG_DONE = 0x00000004
V4L2_BUF_FLAG_ERROR = 0x00000040
V4L2_BUF_FLAG_TIMESTAMP_MASK = 0x0000E000
V4L2_BUF_FLAG_TIMESTAMP_UNKNOWN = 0x00000000
V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC = 0x00002000
V4L2_BUF_FLAG_TIMESTAMP_COPY = 0x00004000
V4L2_BUF_FLAG_TSTAMP_SRC_SOE = 0x00010000
V4L2_CTRL_FLAG_DISABLED = 0x0001
V4L2_CTRL_FLAG_READ_ONLY = 0x0004

V4L2_CID_BASE = 0x00980900
V4L2_CID_AUTOGAIN = V4L2_CID_BASE + 18
V4L2_CID_GAIN = V4L2_CID_BASE + 19
V4L2_CID_EXPOSURE = V4L2_CID_BASE + 17
V4L2_CID_CAMERA_CLASS_BASE = 0x009A0900
V4L2_CID_EXPOSURE_AUTO = V4L2_CID_CAMERA_CLASS_BASE + 1
V4L2_CID_EXPOSURE_ABSOLUTE = V4L2_CID_CAMERA_CLASS_BASE + 2
V4L2_CID_EXPOSURE_AUTO_PRIORITY = V4L2_CID_CAMERA_CLASS_BASE + 3
V4L2_CID_ANALOGUE_GAIN = 0x009E0900 + 3
V4L2_EXPOSURE_MANUAL = 1

PIXEL_FORMATS = {"GREY": fourcc("GREY"), "YUYV": fourcc("YUYV"), "MJPG": fourcc("MJPG")}

#: field offsets the code (and the tests' fake driver) rely on, from videodev2.h on 64-bit Linux
ABI_64 = {
    "sizeof v4l2_capability": 104, "sizeof v4l2_format": 208, "sizeof v4l2_pix_format": 48,
    "sizeof v4l2_fmtdesc": 64, "sizeof v4l2_streamparm": 204, "sizeof v4l2_captureparm": 40,
    "sizeof v4l2_requestbuffers": 20, "sizeof v4l2_buffer": 88, "sizeof v4l2_control": 8,
    "sizeof v4l2_queryctrl": 68,
    "v4l2_format.fmt": 8, "v4l2_buffer.timestamp": 24, "v4l2_buffer.timecode": 40,
    "v4l2_buffer.sequence": 56, "v4l2_buffer.memory": 60, "v4l2_buffer.m": 64,
    "v4l2_buffer.length": 72, "v4l2_streamparm.parm": 4,
}


def abi() -> dict[str, int]:
    """The sizes and offsets of this module's structs, keyed like :data:`ABI_64`."""
    out = {}
    for k in ABI_64:
        if k.startswith("sizeof "):
            out[k] = ctypes.sizeof(globals()[k[7:]])
        else:
            s, f = k.split(".")
            out[k] = getattr(globals()[s], f).offset
    return out


def check_abi() -> None:
    """Raise if the struct layouts are not the kernel's (only 64-bit Linux is supported)."""
    if ctypes.sizeof(ctypes.c_void_p) != 8:
        raise ImportError("capture_node.v4l2 supports 64-bit Linux only (struct layouts)")
    got = abi()
    bad = {k: (got[k], v) for k, v in ABI_64.items() if got[k] != v}
    if bad:
        raise ImportError(f"V4L2 struct layout differs from videodev2.h: {bad}")


check_abi()


# --------------------------------------------------------------------------
# the system-call boundary
# --------------------------------------------------------------------------
POLLIN, POLLPRI, POLLERR, POLLHUP = select.POLLIN, select.POLLPRI, select.POLLERR, select.POLLHUP


class LinuxSys:
    """The real system calls (the tests put a fake driver in its place)."""

    def __init__(self):
        self._polls: dict[int, select.poll] = {}

    def open(self, path: str) -> int:
        return os.open(path, os.O_RDWR | os.O_NONBLOCK | os.O_CLOEXEC)

    def close(self, fd: int) -> None:
        self._polls.pop(fd, None)
        os.close(fd)

    def ioctl(self, fd: int, request: int, arg) -> None:
        import fcntl

        while True:
            try:
                fcntl.ioctl(fd, request, arg, True)
                return
            except InterruptedError:
                continue

    def mmap(self, fd: int, length: int, offset: int):
        return mmap.mmap(fd, length, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE,
                         offset=offset)

    def poll(self, fd: int, timeout_s: float) -> int:
        """The poll events of ``fd`` (0 on timeout)."""
        p = self._polls.get(fd)
        if p is None:
            p = self._polls[fd] = select.poll()
            p.register(fd, POLLIN | POLLPRI | POLLERR | POLLHUP)
        ev = p.poll(max(0, int(math.ceil(timeout_s * 1000))))
        return ev[0][1] if ev else 0


def _cstr(arr) -> str:
    return bytes(arr).split(b"\0", 1)[0].decode("utf-8", "replace")


# --------------------------------------------------------------------------
# clocks
# --------------------------------------------------------------------------
class Clocks:
    """CLOCK_MONOTONIC and CLOCK_REALTIME readers (injectable for tests)."""

    def __init__(self, monotonic_ns=None, realtime_ns=None):
        self.monotonic_ns = monotonic_ns or (lambda: time.clock_gettime_ns(time.CLOCK_MONOTONIC))
        self.realtime_ns = realtime_ns or time.time_ns

    def offset_ns(self) -> int:
        """CLOCK_REALTIME − CLOCK_MONOTONIC now (the realtime read bracketed by two monotonic)."""
        m0 = self.monotonic_ns()
        r = self.realtime_ns()
        m1 = self.monotonic_ns()
        return r - (m0 + m1) // 2


#: a converted buffer timestamp further than this before now (or any amount after) is not trusted
MAX_TIMESTAMP_AGE_NS = 10_000_000_000


def buffer_time_to_realtime(ts_ns: int, flags: int, clocks: Clocks) -> int | None:
    """CLOCK_REALTIME ns of a buffer timestamp, or None when it cannot be trusted.

    ``V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC``: shifted by REALTIME − MONOTONIC now.
    ``UNKNOWN`` (old drivers): whichever of the two clocks it is recent on.  ``COPY`` (mem-to-mem
    devices) or a zero / future / stale timestamp: None (the caller uses the time of arrival).
    """
    if ts_ns <= 0:
        return None
    kind = flags & V4L2_BUF_FLAG_TIMESTAMP_MASK
    if kind == V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC:
        candidates = [(ts_ns, clocks.monotonic_ns(), True)]
    elif kind == V4L2_BUF_FLAG_TIMESTAMP_UNKNOWN:
        candidates = [(ts_ns, clocks.monotonic_ns(), True), (ts_ns, clocks.realtime_ns(), False)]
    else:
        return None
    for ts, now, mono in candidates:
        age = now - ts
        if 0 <= age < MAX_TIMESTAMP_AGE_NS:
            return ts + clocks.offset_ns() if mono else ts
    return None


# --------------------------------------------------------------------------
# the camera
# --------------------------------------------------------------------------
_OPEN_ERRORS = {
    errno.ENOENT: "no such device",
    errno.ENODEV: "no such device",
    errno.ENXIO: "no such device",
    errno.EACCES: "permission denied (is the user in group video? see `ls -l {path}`)",
    errno.EPERM: "permission denied (is the user in group video? see `ls -l {path}`)",
    errno.EBUSY: "device busy (in use by another process? see `fuser {path}`)",
}
_GONE = (errno.ENODEV, errno.ENXIO, errno.ENOENT, errno.EBADF)


class V4L2Camera:
    """A V4L2 capture device streaming through mmap buffers.

    Parameters
    ----------
    path : str
        ``/dev/videoN`` (or a ``/dev/v4l/by-id/...`` link).
    width, height : int
    fps : float
        Frame rate asked with VIDIOC_S_PARM; a driver that gives another rate (more than 2 %
        off) is refused.
    pixel_format : "GREY", "YUYV" (the Y plane) or "MJPG" (``cv2.imdecode``)
    exposure : float
        ≥ 0: manual exposure (``V4L2_CID_EXPOSURE_AUTO`` = manual) with
        ``V4L2_CID_EXPOSURE_ABSOLUTE`` (100 µs units) or ``V4L2_CID_EXPOSURE`` (driver units)
        set to it; < 0: leave the driver's setting.
    gain : float
        ≥ 0: autogain off and ``V4L2_CID_GAIN`` (or ``ANALOGUE_GAIN``) set; < 0: leave it.
    buffers : int
        mmap buffers asked with VIDIOC_REQBUFS (the driver may give more or fewer, at least 2).
    timeout_s : float
        How long ``read`` waits in poll() for a frame (the caller decides what a stall is).
    color : bool or None
        Also return a BGR image (None: for YUYV and MJPG, like the OpenCV path).
    sys, clocks : the system-call and clock objects (fakes in the tests)
    """

    def __init__(self, path: str, width: int, height: int, fps: float,
                 pixel_format: str = "GREY", exposure: float = -1.0, gain: float = -1.0,
                 buffers: int = 4, timeout_s: float = 0.1, color: bool | None = None,
                 sys=None, clocks: Clocks | None = None):
        if pixel_format not in PIXEL_FORMATS:
            raise InputError(f"pixel_format {pixel_format!r} not one of {list(PIXEL_FORMATS)}")
        if not (fps > 0 and math.isfinite(fps)):
            raise InputError(f"v4l2:{path}: fps must be positive, got {fps}")
        if int(width) <= 0 or int(height) <= 0:
            raise InputError(f"v4l2:{path}: size must be positive, got {width}x{height}")
        if not 2 <= int(buffers) <= 32:
            raise InputError(f"v4l2:{path}: buffers must be in [2, 32], got {buffers}")
        self.path = path
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.pixel_format = pixel_format
        self.exposure, self.gain = float(exposure), float(gain)
        self.n_buffers = int(buffers)
        self.timeout_s = float(timeout_s)
        self.color = (pixel_format != "GREY") if color is None else bool(color)
        self.sys = sys if sys is not None else LinuxSys()
        self.clocks = clocks or Clocks()
        self.fd = None
        self.maps: list = []
        self.views: list[np.ndarray] = []
        self.streaming = False
        # what the driver gave
        self.driver = self.card = ""
        self.bytesperline = 0
        self.sizeimage = 0
        self.actual_fps = None
        self.timestamp_source = ""
        self.warnings: list[str] = []
        # counts
        self.frames = 0
        self.bad_buffers = 0
        self.last_error = ""

    # ---------------------------------------------------------------- helpers
    def _err(self, what: str) -> DeviceError:
        return DeviceError(f"v4l2:{self.path}: {what}")

    def _warn(self, what: str) -> None:
        self.warnings.append(what)
        log.warning("v4l2:%s: %s", self.path, what)

    def _ioctl(self, request: int, arg, what: str) -> None:
        try:
            self.sys.ioctl(self.fd, request, arg)
        except OSError as e:
            if e.errno in _GONE:
                raise self._err(f"{what}: device vanished ({os.strerror(e.errno)})") from None
            if e.errno == errno.EBUSY:
                raise self._err(f"{what}: device busy (in use by another process? see "
                                f"`fuser {self.path}`)") from None
            raise

    # ---------------------------------------------------------------- open
    def open(self) -> None:
        """Open, configure and start streaming; raises :class:`DeviceError` naming the problem."""
        if self.fd is not None:
            self.close()
        try:
            self.fd = self.sys.open(self.path)
        except OSError as e:
            msg = _OPEN_ERRORS.get(e.errno, f"cannot open ({os.strerror(e.errno or 0)})")
            raise self._err(msg.format(path=self.path)) from None
        try:
            self._configure()
            self._start()
        except BaseException:
            self.close()
            raise

    def _configure(self) -> None:
        cap = v4l2_capability()
        try:
            self._ioctl(VIDIOC_QUERYCAP, cap, "VIDIOC_QUERYCAP")
        except OSError as e:
            if e.errno in (errno.ENOTTY, errno.EINVAL):
                raise self._err("not a V4L2 device (VIDIOC_QUERYCAP refused)") from None
            raise self._err(f"VIDIOC_QUERYCAP failed ({os.strerror(e.errno)})") from None
        self.driver, self.card = _cstr(cap.driver), _cstr(cap.card)
        caps = cap.device_caps if cap.capabilities & V4L2_CAP_DEVICE_CAPS else cap.capabilities
        if not caps & V4L2_CAP_VIDEO_CAPTURE and caps & V4L2_CAP_VIDEO_CAPTURE_MPLANE:
            raise self._err(f"{self.card or self.driver} has only the multi-planar capture API, "
                            "which this backend does not speak; use v4l2cv:" + self.path)
        if not caps & V4L2_CAP_VIDEO_CAPTURE:
            raise self._err(f"{self.card or self.driver} is not a video capture device "
                            "(a metadata or output node? try the other /dev/video of the camera)")
        if not caps & V4L2_CAP_STREAMING:
            raise self._err(f"{self.card or self.driver} does not support streaming I/O")
        self._set_format()
        self._set_frame_rate()
        self._set_controls()

    def _formats(self) -> list[str]:
        out = []
        for i in range(64):
            d = v4l2_fmtdesc(index=i, type=V4L2_BUF_TYPE_VIDEO_CAPTURE)
            try:
                self._ioctl(VIDIOC_ENUM_FMT, d, "VIDIOC_ENUM_FMT")
            except OSError:
                break
            out.append(fourcc_str(d.pixelformat))
        return out

    def _set_format(self) -> None:
        f = v4l2_format(type=V4L2_BUF_TYPE_VIDEO_CAPTURE)
        p = f.fmt.pix
        p.width, p.height = self.width, self.height
        p.pixelformat = PIXEL_FORMATS[self.pixel_format]
        p.field = V4L2_FIELD_ANY
        try:
            self._ioctl(VIDIOC_S_FMT, f, "VIDIOC_S_FMT")
        except OSError as e:
            raise self._err(f"format {self.pixel_format} {self.width}x{self.height} refused "
                            f"({os.strerror(e.errno)}); the driver offers {self._formats()}"
                            ) from None
        got = fourcc_str(p.pixelformat)
        if p.pixelformat != PIXEL_FORMATS[self.pixel_format]:
            raise self._err(f"format {self.pixel_format} refused: the driver chose {got!r} "
                            f"(it offers {self._formats()}; set pixel_format to one of those "
                            f"in {sorted(PIXEL_FORMATS)})")
        if (p.width, p.height) != (self.width, self.height):
            raise self._err(f"the driver gives {p.width}x{p.height} in {got}, "
                            f"configured {self.width}x{self.height}")
        if p.field not in (V4L2_FIELD_NONE, V4L2_FIELD_ANY):
            self._warn(f"interlaced field order {p.field} (frames are used as they come)")
        bpp = 1 if self.pixel_format == "GREY" else 2
        self.bytesperline = int(p.bytesperline) or self.width * bpp
        self.sizeimage = int(p.sizeimage)
        if self.pixel_format != "MJPG" and self.bytesperline < self.width * bpp:
            raise self._err(f"bytesperline {self.bytesperline} < {self.width * bpp}")

    def _set_frame_rate(self) -> None:
        s = v4l2_streamparm(type=V4L2_BUF_TYPE_VIDEO_CAPTURE)
        try:
            self._ioctl(VIDIOC_G_PARM, s, "VIDIOC_G_PARM")
        except OSError as e:
            self._warn(f"frame rate not settable (VIDIOC_G_PARM: {os.strerror(e.errno)}); "
                       f"assuming {self.fps:g} fps")
            return
        if not s.parm.capture.capability & V4L2_CAP_TIMEPERFRAME:
            self._warn(f"the driver cannot set the frame rate; assuming {self.fps:g} fps")
            return
        q = Fraction(1 / self.fps).limit_denominator(100000)
        s.parm.capture.timeperframe.numerator = q.numerator
        s.parm.capture.timeperframe.denominator = q.denominator
        try:
            self._ioctl(VIDIOC_S_PARM, s, "VIDIOC_S_PARM")
        except OSError as e:
            raise self._err(f"frame rate {self.fps:g} fps refused (VIDIOC_S_PARM: "
                            f"{os.strerror(e.errno)})") from None
        tpf = s.parm.capture.timeperframe
        if tpf.numerator and tpf.denominator:
            self.actual_fps = tpf.denominator / tpf.numerator
            if abs(self.actual_fps - self.fps) > 0.02 * self.fps:
                raise self._err(f"the driver gives {self.actual_fps:g} fps at "
                                f"{self.width}x{self.height} {self.pixel_format}, "
                                f"configured {self.fps:g}")

    def _query(self, cid: int) -> v4l2_queryctrl | None:
        q = v4l2_queryctrl(id=cid)
        try:
            self._ioctl(VIDIOC_QUERYCTRL, q, "VIDIOC_QUERYCTRL")
        except OSError:
            return None
        if q.flags & V4L2_CTRL_FLAG_DISABLED:
            return None
        return q

    def _set(self, q: v4l2_queryctrl, value: int, what: str) -> None:
        name = _cstr(q.name) or hex(q.id)
        if q.flags & V4L2_CTRL_FLAG_READ_ONLY:
            raise self._err(f"{what}: control {name!r} is read-only")
        if not q.minimum <= value <= q.maximum:
            raise self._err(f"{what} {value} outside [{q.minimum}, {q.maximum}] "
                            f"of control {name!r}")
        c = v4l2_control(id=q.id, value=int(value))
        try:
            self._ioctl(VIDIOC_S_CTRL, c, "VIDIOC_S_CTRL")
        except OSError as e:
            raise self._err(f"{what}: setting control {name!r} to {value} failed "
                            f"({os.strerror(e.errno)})") from None

    def _set_controls(self) -> None:
        # the frame rate must not drop in low light (UVC "exposure, auto priority")
        q = self._query(V4L2_CID_EXPOSURE_AUTO_PRIORITY)
        if q is not None and not q.flags & V4L2_CTRL_FLAG_READ_ONLY:
            try:
                self._set(q, 0, "exposure auto priority")
            except DeviceError as e:
                self._warn(str(e))
        if self.exposure >= 0:
            q = self._query(V4L2_CID_EXPOSURE_AUTO)
            if q is not None:
                self._set(q, V4L2_EXPOSURE_MANUAL, "manual exposure mode")
            q = self._query(V4L2_CID_EXPOSURE_ABSOLUTE) or self._query(V4L2_CID_EXPOSURE)
            if q is None:
                self._warn(f"no exposure control: exposure {self.exposure:g} not set")
            else:
                self._set(q, int(round(self.exposure)), "exposure")
        if self.gain >= 0:
            q = self._query(V4L2_CID_AUTOGAIN)
            if q is not None and not q.flags & V4L2_CTRL_FLAG_READ_ONLY:
                self._set(q, 0, "autogain off")
            q = self._query(V4L2_CID_GAIN) or self._query(V4L2_CID_ANALOGUE_GAIN)
            if q is None:
                self._warn(f"no gain control: gain {self.gain:g} not set")
            else:
                self._set(q, int(round(self.gain)), "gain")

    def _start(self) -> None:
        rb = v4l2_requestbuffers(count=self.n_buffers, type=V4L2_BUF_TYPE_VIDEO_CAPTURE,
                                 memory=V4L2_MEMORY_MMAP)
        try:
            self._ioctl(VIDIOC_REQBUFS, rb, "VIDIOC_REQBUFS")
        except OSError as e:
            raise self._err(f"mmap streaming refused (VIDIOC_REQBUFS: "
                            f"{os.strerror(e.errno)})") from None
        if rb.count < 2:
            raise self._err(f"the driver gave {rb.count} buffers (out of memory?)")
        self._requested = True
        for i in range(rb.count):
            b = v4l2_buffer(index=i, type=V4L2_BUF_TYPE_VIDEO_CAPTURE, memory=V4L2_MEMORY_MMAP)
            try:
                self._ioctl(VIDIOC_QUERYBUF, b, "VIDIOC_QUERYBUF")
                m = self.sys.mmap(self.fd, int(b.length), int(b.m.offset))
            except OSError as e:
                raise self._err(f"buffer {i}: {os.strerror(e.errno)}") from None
            self.maps.append(m)
            self.views.append(np.frombuffer(m, np.uint8, count=int(b.length)))
        for i in range(len(self.maps)):
            self._queue(i)
        t = ctypes.c_int(V4L2_BUF_TYPE_VIDEO_CAPTURE)
        try:
            self._ioctl(VIDIOC_STREAMON, t, "VIDIOC_STREAMON")
        except OSError as e:
            raise self._err(f"VIDIOC_STREAMON failed ({os.strerror(e.errno)})") from None
        self.streaming = True

    def _queue(self, index: int) -> None:
        b = v4l2_buffer(index=index, type=V4L2_BUF_TYPE_VIDEO_CAPTURE, memory=V4L2_MEMORY_MMAP)
        try:
            self._ioctl(VIDIOC_QBUF, b, "VIDIOC_QBUF")
        except OSError as e:
            raise self._err(f"VIDIOC_QBUF of buffer {index} failed "
                            f"({os.strerror(e.errno)})") from None

    # ---------------------------------------------------------------- frames
    def read(self):
        """``(ok, gray, t_ns, sequence, colour)`` of the next frame (``colour``: None or a
        zero-argument callable making the BGR image, see :meth:`_decode`).

        ``ok`` False (everything else None) when no frame came within ``timeout_s`` or the
        buffer was corrupt (``V4L2_BUF_FLAG_ERROR``, short or undecodable: requeued, counted in
        ``bad_buffers``; the sequence gap at the next frame counts it as dropped).  ``t_ns`` is
        CLOCK_REALTIME (None when the driver's timestamp cannot be used).

        Raises
        ------
        DeviceError
            The device vanished (ENODEV and the like) or failed (EIO).
        """
        none = (False, None, None, None, None)
        if self.fd is None or not self.streaming:
            return none
        ev = self.sys.poll(self.fd, self.timeout_s)
        if not ev:
            return none
        b = v4l2_buffer(type=V4L2_BUF_TYPE_VIDEO_CAPTURE, memory=V4L2_MEMORY_MMAP)
        try:
            self._ioctl(VIDIOC_DQBUF, b, "VIDIOC_DQBUF")
        except OSError as e:
            if e.errno == errno.EAGAIN:
                if ev & (POLLERR | POLLHUP):
                    raise self._err("poll reports an error and no buffer is ready "
                                    "(stream stopped?)") from None
                return none
            self.last_error = f"VIDIOC_DQBUF: {os.strerror(e.errno)}"
            raise self._err(f"VIDIOC_DQBUF failed ({os.strerror(e.errno)})") from None
        i = int(b.index)
        if not 0 <= i < len(self.views):
            raise self._err(f"VIDIOC_DQBUF returned buffer {i} of {len(self.views)}")
        try:
            if b.flags & V4L2_BUF_FLAG_ERROR:
                gray = None
                self.last_error = f"buffer {i} (sequence {b.sequence}) flagged corrupt"
            else:
                gray, color = self._decode(self.views[i], int(b.bytesused))
        finally:
            self._queue(i)
        if gray is None:
            self.bad_buffers += 1
            log.warning("v4l2:%s: %s", self.path, self.last_error)
            return none
        ts = int(b.timestamp.tv_sec) * 1_000_000_000 + int(b.timestamp.tv_usec) * 1000
        self.timestamp_source = ("start of exposure" if b.flags & V4L2_BUF_FLAG_TSTAMP_SRC_SOE
                                 else "end of frame")
        t_ns = buffer_time_to_realtime(ts, int(b.flags), self.clocks)
        self.frames += 1
        return True, gray, t_ns, int(b.sequence), color

    def _decode(self, view: np.ndarray, used: int):
        """(gray, colour) of a buffer's bytes, copied out; (None, None) if corrupt.

        The colour image (BGR) is None without ``color``, else a zero-argument callable that
        makes it from a private copy of the buffer: the node needs it only for the frames it
        publishes on ``frame/<cam>`` (decimated), so the conversion is not paid on every frame.
        """
        import cv2

        w, h, bpl = self.width, self.height, self.bytesperline
        if self.pixel_format == "MJPG":
            data = view[:used].copy() if 0 < used <= len(view) else None
            img = None if data is None else cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
            if img is None or img.shape != (h, w):
                self.last_error = (f"undecodable MJPG frame ({used} bytes)" if img is None else
                                   f"MJPG frame of {img.shape[1]}x{img.shape[0]}, configured "
                                   f"{w}x{h}")
                return None, None
            return img, ((lambda: cv2.imdecode(data, cv2.IMREAD_COLOR)) if self.color else None)
        row = w * (1 if self.pixel_format == "GREY" else 2)
        need = bpl * (h - 1) + row
        if used < need or len(view) < need:
            self.last_error = f"short frame: {used} bytes, need {need}"
            return None, None
        # (h, row) view of the buffer with the driver's line stride (reads < need bytes)
        rows = view[:h * row].reshape(h, row) if bpl == row else \
            np.lib.stride_tricks.as_strided(view, (h, row), (bpl, 1), writeable=False)
        if self.pixel_format == "GREY":
            gray = rows.copy()
            return gray, ((lambda: cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)) if self.color
                          else None)
        if not self.color:
            return _y_plane(rows), None
        raw = rows.copy()
        return _y_plane(raw), (lambda: cv2.cvtColor(raw.reshape(h, w, 2),
                                                    cv2.COLOR_YUV2BGR_YUYV))

    # ---------------------------------------------------------------- close
    def close(self) -> None:
        """Stop streaming, unmap and close (quietly: the device may be gone)."""
        if self.fd is None:
            return
        if self.streaming:
            try:
                self.sys.ioctl(self.fd, VIDIOC_STREAMOFF, ctypes.c_int(V4L2_BUF_TYPE_VIDEO_CAPTURE))
            except OSError:
                pass
            self.streaming = False
        self.views.clear()
        for m in self.maps:
            try:
                m.close()
            except (OSError, BufferError, ValueError):
                pass
        self.maps.clear()
        if getattr(self, "_requested", False):
            try:  # release the driver's buffers
                self.sys.ioctl(self.fd, VIDIOC_REQBUFS,
                               v4l2_requestbuffers(count=0, type=V4L2_BUF_TYPE_VIDEO_CAPTURE,
                                                   memory=V4L2_MEMORY_MMAP))
            except OSError:
                pass
            self._requested = False
        try:
            self.sys.close(self.fd)
        except OSError:
            pass
        self.fd = None


def _y_plane(yuyv: np.ndarray) -> np.ndarray:
    """The Y bytes (every other byte) of (H, 2W) YUYV rows, as a new (H, W) uint8 array.

    Each Y U or Y V pair read as a little-endian uint16 and narrowed to its low byte: one
    vectorised cast, ~6x faster than a strided gather."""
    if yuyv.strides[0] % 2 == 0:
        return yuyv.view("<u2").astype(np.uint8)
    return yuyv[:, 0::2].copy()
