"""``python -m capture_node.v4l2_bench``: the per-frame cost of :class:`V4L2Camera.read` itself.

The camera runs against a system-call object whose ``poll``/``ioctl`` only fill in the
``v4l2_buffer`` (no kernel, no device), so the figure is the Python side of a frame: the
``v4l2_buffer`` round trip, timestamp conversion and the copy/decode of a 640×480 buffer (and the
lazy colour image, timed separately because the node makes it only for published frames).  Add
≈ 3 system calls per frame (poll, DQBUF, QBUF: a few µs each) for a real camera.
"""
from __future__ import annotations

import argparse
import mmap
import statistics
import time

import numpy as np

from . import v4l2


class NullSys:
    """Fills in buffers like a driver, without one."""

    def __init__(self, fmt: str, width: int, height: int, n: int = 4):
        import cv2

        self.fmt, self.w, self.h, self.n, self.seq = fmt, width, height, n, 0
        self.length = -(-width * height * 2 // mmap.PAGESIZE) * mmap.PAGESIZE
        from .spots import render

        # a motion-capture frame: dark, noisy background and 40 bright dots; colour: a tint
        y = render((height, width), max(1, min(40, width * height // 6000)),
                   np.random.default_rng(0))[0]
        bgr = np.dstack([y, np.clip(y.astype(int) + 10, 0, 255).astype(np.uint8), y])
        if fmt == "GREY":
            self.data = y.tobytes()
        elif fmt == "YUYV":
            b = np.full((height, 2 * width), 128, np.uint8)
            b[:, 0::2] = y
            self.data = b.tobytes()
        else:  # a colour JPEG like a camera's (YCbCr 4:2:0 here)
            self.data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()

    def open(self, path):
        return 3

    def close(self, fd):
        pass

    def poll(self, fd, timeout_s):
        return 1

    def mmap(self, fd, length, offset):
        m = mmap.mmap(-1, length)
        m[:len(self.data)] = self.data
        return m

    def ioctl(self, fd, req, a):
        if req == v4l2.VIDIOC_QUERYCAP:
            a.capabilities = v4l2.V4L2_CAP_VIDEO_CAPTURE | v4l2.V4L2_CAP_STREAMING
        elif req == v4l2.VIDIOC_S_FMT:
            a.fmt.pix.bytesperline = {"GREY": self.w, "YUYV": 2 * self.w, "MJPG": 0}[self.fmt]
        elif req in (v4l2.VIDIOC_G_PARM, v4l2.VIDIOC_S_PARM):
            a.parm.capture.capability = v4l2.V4L2_CAP_TIMEPERFRAME
        elif req == v4l2.VIDIOC_QUERYCTRL:
            raise OSError(22, "no such control")
        elif req == v4l2.VIDIOC_QUERYBUF:
            a.length, a.m.offset = self.length, a.index * self.length
        elif req == v4l2.VIDIOC_DQBUF:
            a.index, a.bytesused, a.sequence = self.seq % self.n, len(self.data), self.seq
            a.flags = v4l2.V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC | v4l2.V4L2_BUF_FLAG_DONE
            t = time.clock_gettime_ns(time.CLOCK_MONOTONIC) - 3_000_000
            a.timestamp.tv_sec, a.timestamp.tv_usec = t // 10**9, t % 10**9 // 1000
            self.seq += 1


def bench(width=640, height=480, repeats=9) -> list[dict]:
    rows = []
    for fmt in ("GREY", "YUYV", "MJPG"):
        for color in (False, True):
            cam = v4l2.V4L2Camera("/dev/null-camera", width, height, 120.0, fmt, color=color,
                                  sys=NullSys(fmt, width, height))
            cam.open()
            n = 50 if fmt == "MJPG" else 300
            runs = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                for _ in range(n):
                    r = cam.read()
                runs.append((time.perf_counter() - t0) / n * 1e6)
            assert r[0] and r[1].shape == (height, width)
            row = dict(format=fmt, color=color, read_us_min=min(runs),
                       read_us_median=statistics.median(runs))
            if color:
                ts = []
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    r[4]()
                    ts.append((time.perf_counter() - t0) * 1e6)
                row.update(colour_us_min=min(ts), colour_us_median=statistics.median(ts))
            cam.close()
            rows.append(row)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m capture_node.v4l2_bench", description=__doc__)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--repeats", type=int, default=9)
    a = p.parse_args(argv)
    print("| format | colour | read() µs (min / median) | colour image when used µs (min / median) |")
    print("| --- | --- | --- | --- |")
    for r in bench(a.width, a.height, a.repeats):
        c = (f"{r['colour_us_min']:.0f} / {r['colour_us_median']:.0f}" if r["color"] else "—")
        print(f"| {r['format']} | {'yes' if r['color'] else 'no'} | "
              f"{r['read_us_min']:.0f} / {r['read_us_median']:.0f} | {c} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
