"""Tests of capture_node.v4l2 (the ioctl V4L2 backend) and LiveSource's frame accounting.

The fake V4L2 capture driver below sits at the system-call boundary of ``capture_node.v4l2``.

It stands in for :class:`capture_node.v4l2.LinuxSys` (``open``, ``close``, ``ioctl``, ``mmap``,
``poll``).  It knows the request numbers as the literal values of 64-bit Linux, checks that the
argument's size is the one encoded in the request, and reads and writes the arguments at the
kernel's byte offsets with ``struct`` (not through the module's ctypes fields), so a wrong struct
layout or request number in the module fails the tests.
"""
from __future__ import annotations

import ctypes
import errno
import mmap
import struct
import time

import numpy as np
import pytest

from capture_node import v4l2
from capture_node.sources import LiveSource, open_source
from common.errors import DeviceError, InputError

# literal request numbers of 64-bit Linux (videodev2.h _IO* macros)
QUERYCAP, ENUM_FMT, G_FMT, S_FMT = 0x80685600, 0xC0405602, 0xC0D05604, 0xC0D05605
REQBUFS, QUERYBUF, QBUF, DQBUF = 0xC0145608, 0xC0585609, 0xC058560F, 0xC0585611
STREAMON, STREAMOFF, G_PARM, S_PARM = 0x40045612, 0x40045613, 0xC0CC5615, 0xC0CC5616
G_CTRL, S_CTRL, QUERYCTRL = 0xC008561B, 0xC008561C, 0xC0445624

NAMES = {QUERYCAP: "QUERYCAP", ENUM_FMT: "ENUM_FMT", G_FMT: "G_FMT", S_FMT: "S_FMT",
         REQBUFS: "REQBUFS", QUERYBUF: "QUERYBUF", QBUF: "QBUF", DQBUF: "DQBUF",
         STREAMON: "STREAMON", STREAMOFF: "STREAMOFF", G_PARM: "G_PARM", S_PARM: "S_PARM",
         G_CTRL: "G_CTRL", S_CTRL: "S_CTRL", QUERYCTRL: "QUERYCTRL"}

FOURCC = {"GREY": 0x59455247, "YUYV": 0x56595559, "MJPG": 0x47504A4D}
TS_MONOTONIC, TS_UNKNOWN, TS_COPY = 0x2000, 0x0000, 0x4000
FLAG_MAPPED, FLAG_QUEUED, FLAG_DONE, FLAG_ERROR = 0x1, 0x2, 0x4, 0x40
PAGE = mmap.PAGESIZE

CID_EXPOSURE_AUTO, CID_EXPOSURE_ABSOLUTE, CID_EXPOSURE_AUTO_PRIORITY = (
    0x009A0901, 0x009A0902, 0x009A0903)
CID_AUTOGAIN, CID_GAIN = 0x00980912, 0x00980913

#: the realtime clock of the fake machine is its monotonic clock plus this
REALTIME_OFFSET_NS = 1_765_000_000_000_000_000


class FakeClock:
    """Monotonic seconds; sleeping advances it."""

    def __init__(self, t=100.0):
        self.t = float(t)

    def __call__(self):
        return self.t

    def sleep(self, s):
        self.t += s

    def mono_ns(self):
        return int(round(self.t * 1e9))

    def real_ns(self):
        return self.mono_ns() + REALTIME_OFFSET_NS


def pattern(seq: int, h: int, w: int) -> np.ndarray:
    """The gray frame number ``seq`` of the fake camera."""
    r = np.arange(h)[:, None]
    c = np.arange(w)[None, :]
    return ((seq * 7 + r * 3 + c) % 251).astype(np.uint8)


class FakeDriver:
    """One camera node, ``/dev/video0`` by default."""

    def __init__(self, clock: FakeClock, path="/dev/video0", formats=("GREY", "YUYV", "MJPG"),
                 sizes=((64, 48), (32, 24)), fps_choices=(100.0, 50.0), pad=8,
                 ts_flag=TS_MONOTONIC, timeperframe=True, controls=None, caps=None):
        self.clock, self.path = clock, path
        self.formats, self.sizes, self.fps_choices = list(formats), list(sizes), list(fps_choices)
        self.pad, self.ts_flag, self.timeperframe = pad, ts_flag, timeperframe
        self.caps = 0x84000001 if caps is None else caps  # DEVICE_CAPS | STREAMING | CAPTURE
        self.controls = controls if controls is not None else {
            CID_EXPOSURE_AUTO: dict(name=b"Auto Exposure", min=0, max=3, value=3, flags=0),
            CID_EXPOSURE_ABSOLUTE: dict(name=b"Exposure Time, Absolute", min=1, max=5000,
                                        value=156, flags=0x10),
            CID_EXPOSURE_AUTO_PRIORITY: dict(name=b"Exposure, Dynamic Framerate", min=0, max=1,
                                             value=1, flags=0),
            CID_AUTOGAIN: dict(name=b"Gain, Automatic", min=0, max=1, value=1, flags=0),
            CID_GAIN: dict(name=b"Gain", min=0, max=255, value=32, flags=0),
        }
        self.fmt = ("GREY", 64, 48)
        self.fps = 100.0
        self.present = True
        self.permission = True
        self.busy = False
        self.log: list[tuple[str, tuple]] = []
        self.fds: set[int] = set()
        self._next_fd = 10
        self.bufs: list[dict] = []
        self.streaming = False
        self.seq = 0
        self.skip: dict[int, int] = {}     # seq -> frames lost by the driver just before it
        self.corrupt: set[int] = set()     # seqs delivered with V4L2_BUF_FLAG_ERROR
        self.short: set[int] = set()       # seqs delivered with too few bytes
        self.stall_until = None            # monotonic s: no frame before then
        self.seq_reset_at = None           # seq after which the counter restarts (no reopen)
        self.next_t = None                 # monotonic s of the next frame
        self.timestamp_of = None           # optional callable(seq, mono_ns) -> buffer ns

    # -------------------------------------------------------------- controls of the test
    def unplug(self):
        self.present = False

    def replug(self):
        self.present = True

    def calls(self, name):
        return [args for n, args in self.log if n == name]

    # -------------------------------------------------------------- system calls
    def open(self, path):
        if path != self.path or not self.present:
            raise FileNotFoundError(errno.ENOENT, "No such file or directory", path)
        if not self.permission:
            raise PermissionError(errno.EACCES, "Permission denied", path)
        fd = self._next_fd
        self._next_fd += 1
        self.fds.add(fd)
        return fd

    def close(self, fd):
        if fd not in self.fds:
            raise OSError(errno.EBADF, "Bad file descriptor")
        self.fds.discard(fd)
        if not self.fds:
            self.streaming = False
            self._free()

    def mmap(self, fd, length, offset):
        self._check_fd(fd)
        for b in self.bufs:
            if b["offset"] == offset and b["length"] == length:
                b["map"] = mmap.mmap(-1, length)
                return b["map"]
        raise OSError(errno.EINVAL, "Invalid argument")

    def poll(self, fd, timeout_s):
        self._check_fd(fd)
        if not self.present:
            return 0x8 | 0x10  # POLLERR | POLLHUP
        if not self.streaming or not any(b["queued"] for b in self.bufs):
            self.clock.t += timeout_s
            return 0
        if self.stall_until is not None:
            if self.clock.t < self.stall_until:  # the camera sends nothing
                self.clock.t += timeout_s
                return 0
            self.stall_until = None
            self.next_t = None
        if self.next_t is None:  # the first frame comes one period after STREAMON / the stall
            self.next_t = self.clock.t + 1.0 / self.fps
        late = int((self.clock.t - self.next_t) * self.fps + 1e-9)
        if late > 0:  # frames the camera sent while nobody read: lost, counted by the driver
            self.seq += late
            self.next_t += late / self.fps
        lost = self.skip.pop(self.seq, 0)
        if lost:  # frames the driver lost (USB bandwidth...): a sequence and time gap
            self.seq += lost
            self.next_t += lost / self.fps
        wait = self.next_t - self.clock.t
        if wait > timeout_s:
            self.clock.t += timeout_s
            return 0
        self.clock.t = max(self.clock.t, self.next_t)
        return 0x1  # POLLIN

    def ioctl(self, fd, request, arg):
        self._check_fd(fd)
        size = (request >> 16) & 0x3FFF
        if ctypes.sizeof(arg) != size:
            raise AssertionError(f"ioctl {NAMES.get(request, hex(request))}: argument of "
                                 f"{ctypes.sizeof(arg)} bytes, the request says {size}")
        name = NAMES.get(request)
        if name is None:
            raise OSError(errno.ENOTTY, "Inappropriate ioctl for device")
        if not self.present:
            raise OSError(errno.ENODEV, "No such device")
        mv = memoryview(arg).cast("B")
        return getattr(self, "_" + name.lower())(mv)

    # -------------------------------------------------------------- ioctls
    def _querycap(self, mv):
        mv[:104] = bytes(104)
        struct.pack_into("16s32s32sIII", mv, 0, b"fakecam", b"Fake Camera", b"usb-0000:00:14.0-1",
                         0x060800, self.caps | 0x80000000, self.caps)
        self.log.append(("QUERYCAP", ()))

    def _enum_fmt(self, mv):
        index, typ = struct.unpack_from("II", mv, 0)
        if typ != 1 or index >= len(self.formats):
            raise OSError(errno.EINVAL, "Invalid argument")
        struct.pack_into("I32sI", mv, 8, 0, self.formats[index].encode(), 0)
        struct.pack_into("I", mv, 44, FOURCC[self.formats[index]])

    def _fill_fmt(self, mv):
        f, w, h = self.fmt
        bpp = {"GREY": 1, "YUYV": 2, "MJPG": 0}[f]
        bpl = w * bpp + (self.pad if bpp else 0)
        size = bpl * h if bpp else w * h * 2
        struct.pack_into("IIIIIIII", mv, 8, w, h, FOURCC[f], 1, bpl, size, 8, 0)

    def _g_fmt(self, mv):
        self._fill_fmt(mv)

    def _s_fmt(self, mv):
        typ, = struct.unpack_from("I", mv, 0)
        w, h, pf = struct.unpack_from("III", mv, 8)
        if typ != 1:
            raise OSError(errno.EINVAL, "Invalid argument")
        if self.busy or self.bufs:
            raise OSError(errno.EBUSY, "Device or resource busy")
        names = {v: k for k, v in FOURCC.items()}
        f = names.get(pf) if names.get(pf) in self.formats else self.formats[0]
        # like drivers: the nearest size, never an error
        w2, h2 = min(self.sizes, key=lambda s: abs(s[0] - w) + abs(s[1] - h))
        self.fmt = (f, w2, h2)
        self._fill_fmt(mv)
        self.log.append(("S_FMT", (pf, w, h)))

    def _g_parm(self, mv):
        typ, = struct.unpack_from("I", mv, 0)
        if typ != 1:
            raise OSError(errno.EINVAL, "Invalid argument")
        if not self.timeperframe:
            struct.pack_into("IIII", mv, 4, 0, 0, 0, 0)
            return
        struct.pack_into("IIII", mv, 4, 0x1000, 0, 1000, int(round(self.fps * 1000)))

    def _s_parm(self, mv):
        typ, _cap, _mode, num, den = struct.unpack_from("IIIII", mv, 0)
        if typ != 1:
            raise OSError(errno.EINVAL, "Invalid argument")
        want = den / num if num else self.fps
        self.fps = min(self.fps_choices, key=lambda r: abs(r - want))
        struct.pack_into("IIII", mv, 4, 0x1000, 0, 1000, int(round(self.fps * 1000)))
        self.log.append(("S_PARM", (num, den)))

    def _queryctrl(self, mv):
        cid, = struct.unpack_from("I", mv, 0)
        c = self.controls.get(cid)
        if c is None:
            raise OSError(errno.EINVAL, "Invalid argument")
        struct.pack_into("II32siiiiI", mv, 0, cid, 1, c["name"], c["min"], c["max"], 1,
                         c["value"], c["flags"])

    def _g_ctrl(self, mv):
        cid, = struct.unpack_from("I", mv, 0)
        if cid not in self.controls:
            raise OSError(errno.EINVAL, "Invalid argument")
        struct.pack_into("i", mv, 4, self.controls[cid]["value"])

    def _s_ctrl(self, mv):
        cid, value = struct.unpack_from("Ii", mv, 0)
        c = self.controls.get(cid)
        if c is None:
            raise OSError(errno.EINVAL, "Invalid argument")
        if not c["min"] <= value <= c["max"]:
            raise OSError(errno.ERANGE, "Numerical result out of range")
        c["value"] = value
        self.log.append(("S_CTRL", (cid, value)))

    def _reqbufs(self, mv):
        count, typ, memory = struct.unpack_from("III", mv, 0)
        if typ != 1 or memory != 1:
            raise OSError(errno.EINVAL, "Invalid argument")
        if self.streaming:
            raise OSError(errno.EBUSY, "Device or resource busy")
        self._free()
        f, w, h = self.fmt
        length = -(-max(w * h * 2 + self.pad * h, PAGE) // PAGE) * PAGE
        count = min(count, 8)
        self.bufs = [dict(offset=i * length, length=length, queued=False, map=None)
                     for i in range(count)]
        struct.pack_into("I", mv, 0, count)
        self.log.append(("REQBUFS", (count,)))

    def _querybuf(self, mv):
        index, typ = struct.unpack_from("II", mv, 0)
        if typ != 1 or index >= len(self.bufs):
            raise OSError(errno.EINVAL, "Invalid argument")
        b = self.bufs[index]
        struct.pack_into("I", mv, 12, FLAG_MAPPED | self.ts_flag)
        struct.pack_into("II", mv, 60, 1, b["offset"])
        struct.pack_into("I", mv, 72, b["length"])

    def _qbuf(self, mv):
        index, typ = struct.unpack_from("II", mv, 0)
        memory, = struct.unpack_from("I", mv, 60)
        if typ != 1 or memory != 1 or index >= len(self.bufs) or self.bufs[index]["queued"]:
            raise OSError(errno.EINVAL, "Invalid argument")
        self.bufs[index]["queued"] = True

    def _streamon(self, mv):
        typ, = struct.unpack_from("i", mv, 0)
        if typ != 1 or not self.bufs:
            raise OSError(errno.EINVAL, "Invalid argument")
        self.streaming = True
        self.seq = 0  # drivers restart the counter with the stream
        self.next_t = None
        self.log.append(("STREAMON", ()))

    def _streamoff(self, mv):
        self.streaming = False
        for b in self.bufs:
            b["queued"] = False
        self.log.append(("STREAMOFF", ()))

    def _dqbuf(self, mv):
        typ, = struct.unpack_from("I", mv, 4)
        memory, = struct.unpack_from("I", mv, 60)
        if typ != 1 or memory != 1:
            raise OSError(errno.EINVAL, "Invalid argument")
        queued = [b for b in self.bufs if b["queued"]]
        if not self.streaming or not queued or self.next_t is None \
                or self.clock.t < self.next_t - 1e-9:
            raise OSError(errno.EAGAIN, "Resource temporarily unavailable")
        b = queued[0]
        b["queued"] = False
        seq = self.seq
        mono_ns = int(round(self.next_t * 1e9))
        self.next_t += 1.0 / self.fps
        f, w, h = self.fmt
        img = pattern(seq, h, w)
        m = b["map"]
        if f == "GREY":
            bpl = w + self.pad
            rows = np.full((h, bpl), 0xEE, np.uint8)
            rows[:, :w] = img
            data = rows.tobytes()
        elif f == "YUYV":
            bpl = 2 * w + self.pad
            rows = np.full((h, bpl), 0xEE, np.uint8)
            rows[:, 0:2 * w:2] = img
            rows[:, 1:2 * w:2] = 128
            data = rows.tobytes()
        else:
            import cv2

            data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 100])[1].tobytes()
        if seq in self.short:
            data = data[:len(data) // 2]
        m[:len(data)] = data
        flags = FLAG_MAPPED | FLAG_DONE | self.ts_flag | (FLAG_ERROR if seq in self.corrupt else 0)
        ts = self.timestamp_of(seq, mono_ns) if self.timestamp_of else mono_ns
        struct.pack_into("III", mv, 0, self.bufs.index(b), 1, len(data))
        struct.pack_into("II", mv, 12, flags, 1)
        struct.pack_into("qq", mv, 24, ts // 1_000_000_000, (ts % 1_000_000_000) // 1000)
        struct.pack_into("III", mv, 56, seq, 1, b["offset"])
        struct.pack_into("I", mv, 72, b["length"])
        self.seq += 1
        if self.seq_reset_at is not None and seq == self.seq_reset_at:
            self.seq = 0
            self.seq_reset_at = None
        self.log.append(("DQBUF", (seq,)))

    # -------------------------------------------------------------- helpers
    def _check_fd(self, fd):
        if fd not in self.fds:
            raise OSError(errno.EBADF, "Bad file descriptor")

    def _free(self):
        self.bufs = []


# ==========================================================================
# the tests
# ==========================================================================

def camera(drv, clock, fmt="GREY", w=64, h=48, fps=100.0, **kw):
    return v4l2.V4L2Camera(drv.path, w, h, fps, fmt, sys=drv,
                           clocks=v4l2.Clocks(clock.mono_ns, clock.real_ns), **kw)


def live(drv, clock, stall_s=0.2, **kw):
    return LiveSource("v4l2:" + drv.path, camera(drv, clock, **kw), 100.0, stall_s=stall_s,
                      backoff_s=(0.1, 0.2, 0.4), clock=clock, now_ns=clock.real_ns,
                      sleep=clock.sleep, raise_on_first=False)


def frames(src, n, limit=5000):
    out = []
    for _ in range(limit):
        f = src.read()
        if f is not None:
            out.append(f)
            if len(out) >= n:
                break
    return out


def test_request_numbers_and_struct_layouts_are_the_64bit_kernel_abi():
    known = {"VIDIOC_QUERYCAP": QUERYCAP, "VIDIOC_ENUM_FMT": ENUM_FMT, "VIDIOC_G_FMT": G_FMT,
             "VIDIOC_S_FMT": S_FMT, "VIDIOC_REQBUFS": REQBUFS, "VIDIOC_QUERYBUF": QUERYBUF,
             "VIDIOC_QBUF": QBUF, "VIDIOC_DQBUF": DQBUF, "VIDIOC_STREAMON": STREAMON,
             "VIDIOC_STREAMOFF": STREAMOFF, "VIDIOC_G_PARM": G_PARM, "VIDIOC_S_PARM": S_PARM,
             "VIDIOC_G_CTRL": G_CTRL, "VIDIOC_S_CTRL": S_CTRL, "VIDIOC_QUERYCTRL": QUERYCTRL}
    assert {k: getattr(v4l2, k) for k in known} == known
    assert v4l2.abi() == v4l2.ABI_64
    assert v4l2.ABI_64["sizeof v4l2_buffer"] == 88 and v4l2.ABI_64["v4l2_buffer.sequence"] == 56
    assert v4l2.fourcc("GREY") == FOURCC["GREY"] and v4l2.fourcc("MJPG") == FOURCC["MJPG"]
    assert v4l2.fourcc_str(FOURCC["YUYV"]) == "YUYV"
    assert v4l2.ioc_size(v4l2.VIDIOC_DQBUF) == 88 and v4l2.ioc_dir(v4l2.VIDIOC_DQBUF) == 3


def test_format_rate_and_controls_negotiated_then_frames_with_stride():
    clock = FakeClock()
    drv = FakeDriver(clock, pad=8)
    cam = camera(drv, clock, exposure=50, gain=3, buffers=4)
    cam.open()
    assert drv.calls("S_FMT") == [(FOURCC["GREY"], 64, 48)]
    assert drv.calls("S_PARM") == [(1, 100)]  # timeperframe 1/100 s
    assert cam.actual_fps == 100.0 and cam.bytesperline == 72 and cam.card == "Fake Camera"
    ctrls = dict(drv.calls("S_CTRL"))
    assert ctrls == {CID_EXPOSURE_AUTO_PRIORITY: 0, CID_EXPOSURE_AUTO: 1,
                     CID_EXPOSURE_ABSOLUTE: 50, CID_AUTOGAIN: 0, CID_GAIN: 3}
    assert drv.calls("REQBUFS") == [(4,)] and drv.streaming
    assert all(b["queued"] for b in drv.bufs)
    for k in range(6):  # more frames than buffers: each is requeued
        ok, img, t_ns, seq, color = cam.read()
        assert ok and seq == k and color is None
        assert img.shape == (48, 64) and img.dtype == np.uint8
        assert np.array_equal(img, pattern(k, 48, 64))  # the padding bytes are not in it
    maps = list(cam.maps)
    cam.close()
    assert len(maps) == 4 and all(m.closed for m in maps)  # unmapped (no view left behind)
    assert drv.calls("STREAMOFF") and drv.fds == set() and not drv.bufs
    assert drv.calls("REQBUFS")[-1] == (0,)
    cam = camera(drv, clock, color=True)  # a BGR copy on request (the frame/ stream)
    cam.open()
    ok, img, _, _, make_color = cam.read()
    color = make_color()
    assert ok and color.shape == (48, 64, 3) and all(np.array_equal(color[:, :, k], img)
                                                    for k in range(3))
    cam.close()


def test_no_controls_touched_when_exposure_and_gain_are_left_to_the_driver():
    clock = FakeClock()
    drv = FakeDriver(clock)
    cam = camera(drv, clock)
    cam.open()
    assert dict(drv.calls("S_CTRL")) == {CID_EXPOSURE_AUTO_PRIORITY: 0}
    assert drv.controls[CID_EXPOSURE_AUTO]["value"] == 3  # still automatic
    cam.close()


@pytest.mark.parametrize("fmt", ["YUYV", "MJPG"])
def test_yuyv_gives_the_y_plane_and_mjpg_is_decoded(fmt):
    clock = FakeClock()
    drv = FakeDriver(clock)
    cam = camera(drv, clock, fmt=fmt)
    cam.open()
    assert drv.calls("S_FMT") == [(FOURCC[fmt], 64, 48)]
    ok, img, t_ns, seq, make_color = cam.read()
    second = cam.read()[1]  # the buffer is reused: the colour comes from the frame's own copy
    color = make_color()
    assert ok and img.shape == (48, 64) and color.shape == (48, 64, 3)
    assert not np.array_equal(second, img)
    want = pattern(0, 48, 64).astype(int)
    if fmt == "YUYV":
        assert np.array_equal(img, want)  # exactly the Y bytes
        assert np.abs(color.astype(int).mean(axis=2) - want).max() <= 25  # neutral chroma
    else:
        assert np.abs(img.astype(int) - want).mean() < 2
    cam.close()
    gray_only = camera(drv, clock, fmt=fmt, color=False)
    gray_only.open()
    ok, img, _, _, color = gray_only.read()
    assert ok and color is None and img.shape == (48, 64)
    gray_only.close()


def test_live_frames_carry_a_lazy_colour_image_made_only_when_used():
    from capture_node.pipeline import encode_frame, make_state
    from capture_node.sources import LazyColorFrame
    from common.messages import decode

    clock = FakeClock()
    drv = FakeDriver(clock)
    src = live(drv, clock, fmt="YUYV")
    f = frames(src, 1)[0]
    assert isinstance(f, LazyColorFrame) and callable(f.__dict__["_color"])
    assert np.array_equal(f.image, pattern(0, 48, 64))
    st = make_state("c1", 64, 48, threshold=20.0, background=8.0, frames="ycrcb8")
    m = decode(encode_frame(st, f), "frame")
    ycrcb = np.frombuffer(m["data"], np.uint8).reshape(48, 64, 3)
    assert f.color.shape == (48, 64, 3) and not callable(f.__dict__["_color"])  # made once
    # YUYV is video range (Y 16..235, like OpenCV's own V4L2 path); neutral chroma stays neutral
    y = np.clip(np.round((f.image.astype(float) - 16) * 255 / 219), 0, 255)
    assert np.abs(ycrcb[:, :, 0] - y).max() <= 2
    assert np.abs(ycrcb[:, :, 1:].astype(int) - 128).max() <= 2
    src.close()
    g = frames(live(FakeDriver(clock), clock), 1)[0]  # GREY: no colour at all
    assert type(g).__name__ == "Frame" and g.color is None


def test_refused_format_size_rate_and_control_values_are_clear_errors():
    clock = FakeClock()
    cam = camera(FakeDriver(clock, formats=("YUYV", "MJPG")), clock, fmt="GREY")
    with pytest.raises(DeviceError, match=r"GREY refused: the driver chose 'YUYV'.*"
                                          r"\['YUYV', 'MJPG'\]"):
        cam.open()
    drv = FakeDriver(clock, sizes=((640, 480),))
    with pytest.raises(DeviceError, match="gives 640x480 in GREY, configured 64x48"):
        camera(drv, clock).open()
    assert drv.fds == set()  # closed after the failure
    drv = FakeDriver(clock, fps_choices=(30.0,))
    with pytest.raises(DeviceError, match="gives 30 fps .* configured 100"):
        camera(drv, clock).open()
    drv = FakeDriver(clock)
    with pytest.raises(DeviceError, match=r"exposure 9000 outside \[1, 5000\].*Exposure Time"):
        camera(drv, clock, exposure=9000).open()
    drv.busy = True
    with pytest.raises(DeviceError, match="busy"):
        camera(drv, clock).open()
    with pytest.raises(DeviceError, match="not a video capture device"):
        camera(FakeDriver(clock, caps=0x04000000), clock).open()
    with pytest.raises(DeviceError, match="multi-planar .* use v4l2cv:/dev/video0"):
        camera(FakeDriver(clock, caps=0x04001000), clock).open()
    with pytest.raises(InputError, match="pixel_format"):
        camera(FakeDriver(clock), clock, fmt="RGB3")
    # a driver that cannot set the rate: a warning, frames still come
    drv = FakeDriver(clock, timeperframe=False)
    cam = camera(drv, clock, fps=100.0)
    cam.open()
    assert any("cannot set the frame rate" in w for w in cam.warnings)
    assert cam.read()[0]
    cam.close()
    src = LiveSource("v4l2:" + drv.path, camera(drv, clock), 100.0, clock=clock,
                     now_ns=clock.real_ns, sleep=clock.sleep)
    assert "cannot set the frame rate" in src.last_error  # shown in the node's status
    src.close()


def test_missing_device_and_permission_denied():
    clock = FakeClock()
    drv = FakeDriver(clock)
    drv.present = False
    with pytest.raises(DeviceError, match="no such device"):
        camera(drv, clock).open()
    drv.present, drv.permission = True, False
    with pytest.raises(DeviceError, match="permission denied .*group video"):
        camera(drv, clock).open()
    # the node: not a crash, a lost camera retried with backoff; it comes once allowed
    src = live(drv, clock)
    assert src.state == "lost" and "permission denied" in src.last_error
    assert src.read() is None and src.state == "lost"
    drv.permission = True
    got = frames(src, 3)
    assert src.state == "ok" and [f.index for f in got] == [0, 1, 2]
    src.close()


def test_real_syscalls_on_files_that_are_not_cameras(tmp_path):
    with pytest.raises(DeviceError, match="no such device"):
        open_source(f"v4l2:{tmp_path}/video9")
    f = tmp_path / "video0"
    f.write_bytes(b"")
    with pytest.raises(DeviceError, match="not a V4L2 device"):
        open_source(f"v4l2:{f}")
    with pytest.raises(InputError, match="unknown scheme"):
        open_source("v4l3:/dev/video0")
    from capture_node.sources import V4L2Device, make_v4l2_device

    assert isinstance(make_v4l2_device("v4l2:/dev/video0", 64, 48, 30.0), v4l2.V4L2Camera)
    assert isinstance(make_v4l2_device("v4l2cv:/dev/video0", 64, 48, 30.0), V4L2Device)
    with pytest.raises(InputError, match="no device path"):
        make_v4l2_device("v4l2:", 64, 48, 30.0)


def test_buffer_timestamps_converted_to_realtime():
    clock = FakeClock()
    clocks = v4l2.Clocks(clock.mono_ns, clock.real_ns)
    now = clock.mono_ns()
    mono = v4l2.V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC
    assert v4l2.buffer_time_to_realtime(now - 2_000_000, mono, clocks) == \
        now - 2_000_000 + REALTIME_OFFSET_NS
    # unknown clock (old drivers): recognised as realtime or monotonic by how recent it is
    unknown = v4l2.V4L2_BUF_FLAG_TIMESTAMP_UNKNOWN
    real = clock.real_ns() - 5_000_000
    assert v4l2.buffer_time_to_realtime(real, unknown, clocks) == real
    assert v4l2.buffer_time_to_realtime(now - 5_000_000, unknown, clocks) == \
        now - 5_000_000 + REALTIME_OFFSET_NS
    # copied (mem-to-mem), zero, future or stale: not used
    assert v4l2.buffer_time_to_realtime(now, v4l2.V4L2_BUF_FLAG_TIMESTAMP_COPY, clocks) is None
    assert v4l2.buffer_time_to_realtime(0, mono, clocks) is None
    assert v4l2.buffer_time_to_realtime(now + 10**9, mono, clocks) is None
    assert v4l2.buffer_time_to_realtime(now - 60 * 10**9, mono, clocks) is None
    # the real clocks: the offset is REALTIME - MONOTONIC within a millisecond
    off = v4l2.Clocks().offset_ns()
    assert abs(off - (time.time_ns() - time.clock_gettime_ns(time.CLOCK_MONOTONIC))) < 10**6
    # through the driver: each frame at its monotonic time + the offset, 10 ms apart
    drv = FakeDriver(clock)
    cam = camera(drv, clock)
    cam.open()
    t = [cam.read()[2] for _ in range(3)]
    assert t[1] - t[0] == 10_000_000 and t[2] - t[1] == 10_000_000
    assert t[2] == clock.real_ns()
    cam.close()
    drv = FakeDriver(clock, ts_flag=TS_COPY)
    cam = camera(drv, clock)
    cam.open()
    assert cam.read()[2] is None
    cam.close()


def test_sequence_gaps_are_counted_as_dropped():
    clock = FakeClock()
    drv = FakeDriver(clock)
    drv.skip = {3: 2, 8: 5}
    src = live(drv, clock)
    got = frames(src, 6)
    assert [f.dropped for f in got] == [0, 0, 0, 2, 0, 0]
    assert [f.index for f in got] == [0, 1, 2, 5, 6, 7]
    got = frames(src, 2)
    assert [f.dropped for f in got] == [5, 0] and got[0].index == 13
    assert src.seq_drops == 7 and src.time_drops == 0
    # timestamps 10 ms apart from the driver's clock, in CLOCK_REALTIME
    assert got[1].t_ns - got[0].t_ns == 10_000_000
    src.close()


def test_sequence_wins_over_unusable_timestamps():
    # copied timestamps: arrival times are used; the arrival jitter would fool a timestamp
    # count (a 17 ms gap at 10 ms is "one lost"), the sequence numbers do not
    clock = FakeClock()
    drv = FakeDriver(clock, ts_flag=TS_COPY)
    drv.skip = {4: 1}
    src = live(drv, clock)
    jitter = iter([0, 7_000_000, 0, 0, 0, 0, 0, 0] * 10)
    src.now_ns = lambda: clock.real_ns() + next(jitter)
    got = frames(src, 6)
    assert [f.dropped for f in got] == [0, 0, 0, 0, 1, 0]
    src.close()


def test_corrupt_and_short_buffers_are_requeued_and_counted_by_the_sequence_gap():
    clock = FakeClock()
    drv = FakeDriver(clock)
    drv.corrupt = {2}
    drv.short = {4}
    src = live(drv, clock)
    got = frames(src, 5)
    assert [f.dropped for f in got] == [0, 0, 1, 1, 0]
    assert [f.index for f in got] == [0, 1, 3, 5, 6]
    assert src.device.bad_buffers == 2 and "short frame" in src.device.last_error
    assert "short frame" in src.last_error  # shown in the node's status
    assert all(b["queued"] for b in drv.bufs)  # the bad buffers went back to the driver too
    src.close()


def test_a_counter_that_goes_back_is_a_restarted_stream_counted_from_timestamps():
    clock = FakeClock()
    drv = FakeDriver(clock)
    drv.seq_reset_at = 3  # after frame 3 the driver restarts its counter at 0
    drv.skip = {0: 0}
    src = live(drv, clock)
    got = frames(src, 7)
    assert [f.dropped for f in got] == [0] * 7
    assert [f.index for f in got] == list(range(7))
    assert src.seq_restarts == 1
    src.close()


def test_a_sequence_jump_the_clock_cannot_explain_is_counted_from_timestamps():
    clock = FakeClock()
    drv = FakeDriver(clock)
    src = live(drv, clock)
    frames(src, 2)
    drv.seq += 1000  # the counter leaps, the frame times do not
    got = frames(src, 2)
    assert [f.dropped for f in got] == [0, 0]
    src.close()


def test_a_big_sequence_gap_with_arrival_times_is_trusted():
    # no driver timestamps: queued buffers read late arrive back to back, so arrival times
    # cannot vouch against a long sequence gap
    clock = FakeClock()
    drv = FakeDriver(clock, ts_flag=TS_COPY)
    src = live(drv, clock)
    frames(src, 2)
    drv.seq += 40
    got = frames(src, 1)
    assert got[0].dropped == 40 and src.seq_drops == 40
    src.close()


def _dots(src, n, step_state):
    from capture_node.pipeline import step
    from common.messages import decode

    st, msgs, states = step_state, [], []
    for _ in range(20000):
        f = src.read()
        states.append(src.state)
        if f is not None:
            st, m = step(st, f)
            msgs += [decode(p, "dots") for t, p in m if t.startswith("dots/")]
            if len(msgs) >= n:
                break
    return msgs, states


def test_stall_goes_lost_then_resumes_with_consecutive_seq_and_dropped():
    from capture_node.pipeline import make_state

    clock = FakeClock()
    drv = FakeDriver(clock)
    src = live(drv, clock, stall_s=0.2)
    st = make_state("c1", 64, 48, threshold=20.0, background=8.0)
    m1, s1 = _dots(src, 5, st)
    drv.stall_until = clock.t + 1.0  # the camera stops sending for 1 s
    t0 = clock.t
    m2, s2 = _dots(src, 5, st)
    assert "lost" in s2 and s2[-1] == "ok"
    # one outage; the camera opens again at once but stays dark: lost until a frame comes,
    # reopened with a growing backoff (0.1, 0.2, 0.4 s) rather than every 0.3 s
    assert src.lost_events == 1 and src.reopens >= 2
    runs = [x for i, x in enumerate(s2) if i == 0 or s2[i - 1] != x]
    assert runs == ["ok", "lost", "ok"]
    assert "no frame for 0.2 s" in src.last_error
    msgs = m1 + m2
    assert [m["seq"] for m in msgs] == list(range(10))
    gap = [m for m in msgs if m["dropped"]]
    assert len(gap) == 1 and msgs.index(gap[0]) == 5
    # about the stall (1 s) at 100 Hz, counted from the timestamps (the stream was restarted)
    dt = gap[0]["t_ns"] - msgs[4]["t_ns"]
    assert gap[0]["dropped"] == round(dt / 10_000_000) - 1 and gap[0]["dropped"] >= 95
    assert dt < (clock.t - t0) * 1e9
    assert gap[0]["frame"] - msgs[4]["frame"] == gap[0]["dropped"] + 1
    assert len(drv.calls("STREAMON")) == src.reopens + 1 and len(drv.fds) == 1
    src.close()


def test_unplugged_mid_stream_is_lost_at_once_then_retried_until_replugged():
    from capture_node.pipeline import make_state

    clock = FakeClock()
    drv = FakeDriver(clock)
    src = live(drv, clock, stall_s=5.0)  # a long stall limit: ENODEV must not wait for it
    st = make_state("c1", 64, 48, threshold=20.0, background=8.0)
    m1, _ = _dots(src, 4, st)
    drv.unplug()
    t0 = clock.t
    assert src.read() is None
    assert src.state == "lost" and "vanished" in src.last_error and clock.t - t0 < 0.05
    for _ in range(30):  # retried with backoff: the node is not busy-looping or crashing
        assert src.read() is None
    assert src.state == "lost" and "no such device" in src.last_error
    drv.replug()
    m2, s2 = _dots(src, 4, st)
    assert s2[-1] == "ok" and src.reopens == 1
    msgs = m1 + m2
    assert [m["seq"] for m in msgs] == list(range(8))
    assert msgs[4]["dropped"] >= 50 and sum(m["dropped"] for m in msgs) == msgs[4]["dropped"]
    assert msgs[4]["frame"] == msgs[3]["frame"] + msgs[4]["dropped"] + 1
    src.close()
    assert drv.fds == set()


def test_bench_of_the_read_path_runs_on_its_null_driver():
    from capture_node import v4l2_bench

    rows = v4l2_bench.bench(64, 48, repeats=1)
    assert [(r["format"], r["color"]) for r in rows] == [
        (f, c) for f in ("GREY", "YUYV", "MJPG") for c in (False, True)]
    assert all(r["read_us_min"] > 0 for r in rows)
    assert all(r["colour_us_min"] > 0 for r in rows if r["color"])


def test_linux_syscalls_write_back_into_ctypes_structs_poll_and_mmap(tmp_path):
    import os
    import termios

    sysc = v4l2.LinuxSys()
    r, w = os.pipe()
    try:
        assert sysc.poll(r, 0.01) == 0  # nothing to read: timeout
        os.write(w, b"12345")
        n = ctypes.c_int(-1)
        sysc.ioctl(r, termios.FIONREAD, n)  # the kernel writes into the ctypes object
        assert n.value == 5
        assert sysc.poll(r, 0.01) & v4l2.POLLIN
    finally:
        os.close(r)
        os.close(w)
    f = tmp_path / "buf"
    f.write_bytes(bytes(mmap.PAGESIZE) + b"\x07" * mmap.PAGESIZE)
    fd = sysc.open(str(f))
    try:
        m = sysc.mmap(fd, mmap.PAGESIZE, mmap.PAGESIZE)  # a buffer at its QUERYBUF offset
        assert m[:4] == b"\x07" * 4 and len(m) == mmap.PAGESIZE
        m.close()
        with pytest.raises(OSError):  # a regular file has no V4L2 ioctls
            sysc.ioctl(fd, v4l2.VIDIOC_QUERYCAP, v4l2.v4l2_capability())
    finally:
        sysc.close(fd)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_frame_accounting_over_a_long_run_with_random_losses(seed):
    """Random driver losses, corrupt and short buffers and a reader that falls behind: every frame
    the source misses is counted exactly once, and the counter jumps by as much."""
    rng = np.random.default_rng(seed)
    clock = FakeClock()
    drv = FakeDriver(clock)
    n = 1500
    drv.skip = {int(k): int(rng.integers(1, 6)) for k in rng.choice(np.arange(5, 3 * n), 40,
                                                                     replace=False)}
    drv.corrupt = {int(k) for k in rng.choice(np.arange(5, 3 * n), 15, replace=False)}
    drv.short = {int(k) for k in rng.choice(np.arange(5, 3 * n), 15, replace=False)} - drv.corrupt
    src = live(drv, clock, stall_s=1.0)
    got = []
    for _ in range(50 * n):
        if rng.random() < 0.01:
            clock.t += rng.uniform(0.0, 0.05)  # the reader is busy: frames pass unread
        f = src.read()
        if f is not None:
            got.append(f)
            if len(got) >= n:
                break
    assert len(got) == n and src.lost_events == 0
    delivered = [a for n_, a in drv.log if n_ == "DQBUF"]
    seqs = [s[0] for s in delivered if s[0] not in drv.corrupt and s[0] not in drv.short]
    assert len(seqs) == n
    # the frame counter is the driver's sequence number; dropped = the gap before each frame
    assert [f.index for f in got] == seqs
    assert [f.dropped for f in got] == [0] + [b - a - 1 for a, b in zip(seqs, seqs[1:])]
    assert sum(f.dropped for f in got) == seqs[-1] + 1 - n > 50
    assert src.seq_drops == sum(f.dropped for f in got) and src.time_drops == 0
