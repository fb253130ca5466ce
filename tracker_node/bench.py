"""``lumocap bench track``: frames/s of segmentation + measurements + filter.

Per image size (320×240, 640×480) the tracker steps through rendered frames
of a reach, in the ``tracking`` state, with three implementations:

* ``numba`` — the default path: numba segmentation of a box around the
  predicted arm (+ the interleaved background refresh), OpenCV blur, numba
  bilinear sampling;
* ``numba-full`` — the same on the whole frame every frame;
* ``numpy`` — the plain-numpy references (the same-run baseline).

Targets (issue 6): ≥ 300 frames/s at 320×240 and ≥ 150 at 640×480 on one core.
"""
from __future__ import annotations

import itertools

import numpy as np

from common.bench import time_median_ms, with_speedup

SIZES = ((320, 240), (640, 480))


def _frames(w: int, h: int, n: int):
    from . import armsim
    from .segment import BackgroundModel

    arm = armsim.default_arm()
    cam = armsim.thesis_camera(w, h)
    rng = np.random.default_rng(0)
    sc = armsim.make_scene(arm, cam, rng=rng)
    bg = BackgroundModel.from_frames([armsim.render_frame(sc, arm.theta0_rad, 0.0, person=False,
                                                          rng=rng) for _ in range(10)])
    t = 0.5 + np.arange(n) / 30.0
    th = armsim.trajectory(arm, "reach", t)
    frames = [armsim.render_frame(sc, th[i], t[i], rng=rng) for i in range(n)]
    return arm, cam, bg, frames + frames[::-1]  # ping-pong: continuous motion when cycled


def run(quick: bool) -> list[dict]:
    from .tracker import ArmTracker, TrackerConfig

    rows = []
    repeat, number = (5, 10) if quick else (15, 20)
    for w, h in SIZES:
        arm, cam, bg, frames = _frames(w, h, 8 if quick else 20)
        res = {}
        for impl, roi in (("numpy", False), ("numba-full", False), ("numba", True)):
            tr = ArmTracker(arm, cam, bg, 30.0,
                            TrackerConfig(impl="numpy" if impl == "numpy" else "numba", roi=roi))
            it = itertools.cycle(frames)
            for _ in range(len(frames)):  # warm up (jit, tracking state)
                tr.step(next(it))
            states = []

            def step():
                states.append(tr.step(next(it)).state)

            ms = time_median_ms(step, repeat=repeat, number=number, warmup=0)
            res[impl] = ms
            row = {"bench": "track", "case": f"{w}x{h}", "impl": impl, "ms": ms,
                   "per_s": 1000.0 / ms,
                   "tracking_fraction": states.count("tracking") / max(len(states), 1)}
            rows.append(row)
        for row in rows[-3:]:
            if row["impl"] != "numpy":
                with_speedup(row, "numpy", res["numpy"])
    return rows
