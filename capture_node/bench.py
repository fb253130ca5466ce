"""``lumocap bench detect``: speed and accuracy of the dot detector (issue 3).

Speed rows (``impl`` = the numba detector with the default estimator, ``baseline_impl`` = an
OpenCV pipeline measured in the same run: ``cv2.sepFilter2D`` [1 2 1] blur, ``cv2.dilate`` 3x3,
compare, ``np.nonzero`` and a numpy log-parabola refinement): 320x240, 640x480 and 1280x720 with 18
and 40 markers, and a 4-camera tick (four 640x480 frames with 18 markers).  Frames rotate through a
pool bigger than the L2 cache but inside the L3 (8 MB), so each frame is read from the L3;
``floor_ms`` is one vectorised read of the same frames (the memory floor of that pool, an L3
read), ``floor_x`` the detector time over it.  ``*_min`` fields are the fastest pass (least
disturbed on a shared machine), the others the median pass.

DRAM case (``dram_*`` fields, 640x480 and 1280x720): a freshly captured frame arrives by DMA in
DRAM, not in the L3, so the same detector and the same floor are also timed on a pool bigger than
the L3 (96 MB: every frame comes from DRAM), their passes alternated (detector, floor, detector,
...) so that both see the same disturbance: ``dram_ms``, ``dram_floor_ms`` and ``dram_floor_x`` =
``dram_ms / dram_floor_ms`` (median passes; ``*_min`` the fastest).  The L3 columns keep their
meaning.

Accuracy rows (``bench = detect-accuracy``): per estimator, RMS and max error per axis against
the ground truth of rendered spots (pixel-integrated Gaussians, FWHM 3 px, peaks 120-220 DN,
background 8 DN, read noise 2 DN, shot noise), the Cramér-Rao bound for that noise, their ratio,
the pixel-locking ("sawtooth") amplitude measured on noise-free frames over a sweep of subpixel
phases, the detection rate and the false positives on noise-only frames.

Detection row (``bench = detect-detection``): the default estimator with the automatic
background and threshold on 750 fresh 640x480 frames of 40 markers (30,000 markers): markers
missed, the detection rate and its one-sided 95 % lower bound (Clopper-Pearson; with none missed
it is 99.990 %), dots matched to no marker, and the false positives per frame on 300 noise-only
frames.
"""
from __future__ import annotations

import math
import sys
import time

import numpy as np

from . import spots
from .detect import ESTIMATORS, Detector

POOL_BYTES = 8 << 20  # > L2, < L3 (32 MB here): frames come from the L3
SIZES = ((320, 240), (640, 480), (1280, 720))
DRAM_POOL_BYTES = 96 << 20  # > L3: frames come from DRAM, as a frame just captured by DMA
DRAM_SIZES = ((640, 480), (1280, 720))


def _pool(width, height, n_markers, rng, min_frames=4, pool_bytes=None):
    nbytes = POOL_BYTES if pool_bytes is None else pool_bytes
    n = max(min_frames, int(math.ceil(nbytes / (width * height))))
    base = [spots.render((height, width), n_markers, rng)[0] for _ in range(4)]
    # distinct frames (memory) from a few renders: rolled copies keep the spots' statistics
    return [np.ascontiguousarray(np.roll(base[i % 4], 7 * i, axis=1)) for i in range(n)]


def _time_pool(fn, pool, repeat, with_min=False):
    """Median (and min) over ``repeat`` passes of the ms per frame of fn(frame) over the pool.

    The minimum pass is the figure least disturbed by other processes on a shared machine.
    """
    for f in pool[:4]:
        fn(f)
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for f in pool:
            fn(f)
        runs.append((time.perf_counter() - t0) / len(pool) * 1e3)
    if with_min:
        return float(np.median(runs)), float(np.min(runs))
    return float(np.median(runs))


def _time_pool_alternated(fns, pool, repeat):
    """(median, min) ms per frame of each fn over the pool, their passes alternated."""
    for fn in fns:
        for f in pool[:4]:
            fn(f)
    runs = [[] for _ in fns]
    for _ in range(repeat):
        for fn, r in zip(fns, runs):
            t0 = time.perf_counter()
            for f in pool:
                fn(f)
            r.append((time.perf_counter() - t0) / len(pool) * 1e3)
    return [(float(np.median(r)), float(np.min(r))) for r in runs]


class OpenCVBaseline:
    """Separable [1 2 1] blur, 3x3 dilation, compare, nonzero, numpy log-parabola refinement."""

    def __init__(self, threshold_dn, background_dn):
        import cv2

        self.cv2 = cv2
        self.k = np.array([1.0, 2.0, 1.0])
        self.thr16 = 16.0 * (background_dn + threshold_dn)
        self.bg = background_dn
        self.kernel = np.ones((3, 3), np.uint8)

    def detect(self, frame):
        cv2 = self.cv2
        b = cv2.sepFilter2D(frame, cv2.CV_16U, self.k, self.k, borderType=cv2.BORDER_REPLICATE)
        d = cv2.dilate(b, self.kernel)
        ys, xs = np.nonzero((b == d) & (b > self.thr16))
        H, W = frame.shape
        ok = (ys > 0) & (ys < H - 1) & (xs > 0) & (xs < W - 1)
        ys, xs = ys[ok], xs[ok]
        f = np.log(np.maximum(b.astype(np.float32) / 16.0 - self.bg, 0.05))
        c, l, r = f[ys, xs], f[ys, xs - 1], f[ys, xs + 1]
        u, dn = f[ys - 1, xs], f[ys + 1, xs]
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = np.nan_to_num(0.5 * (l - r) / (l - 2 * c + r))
            dy = np.nan_to_num(0.5 * (u - dn) / (u - 2 * c + dn))
        return np.stack([xs + dx, ys + dy, np.exp(c)], axis=1).astype(np.float32)


def speed_rows(quick: bool) -> list[dict]:
    rng = np.random.default_rng(7)
    repeat = 5 if quick else 15
    from ._kernels import frame_max

    rows = []
    cases = [(w, h, n) for (w, h) in SIZES for n in (18, 40)]
    for (w, h, n) in cases:
        pool = _pool(w, h, n, rng)
        det = Detector(w, h, threshold=20.0, background=spots.BACKGROUND_DN)
        fast = Detector(w, h, threshold=20.0, background=spots.BACKGROUND_DN,
                        estimator="logparabola")
        cvb = OpenCVBaseline(20.0, spots.BACKGROUND_DN)
        floor, floor_min = _time_pool(frame_max, pool, repeat, True)
        base, base_min = _time_pool(cvb.detect, pool, repeat, True)
        for impl, d in (("numba-gauss", det), ("numba-logparabola", fast)):
            ms, ms_min = _time_pool(d.detect, pool, repeat, True)
            rows.append({"bench": "detect", "case": f"{w}x{h} n={n}", "impl": impl, "ms": ms,
                         "baseline_impl": "opencv", "baseline_ms": base,
                         "speedup": base / ms, "floor_ms": floor, "floor_x": ms / floor,
                         "per_s": 1e3 / ms, "ms_min": ms_min, "baseline_ms_min": base_min,
                         "floor_ms_min": floor_min, "speedup_min": base_min / ms_min,
                         "floor_x_min": ms_min / floor_min})
        if (w, h) in DRAM_SIZES:
            del pool
            # its own generator: the L3 pools of the later cases stay the frames they were
            dpool = _pool(w, h, n, np.random.default_rng((w, h, n)), pool_bytes=DRAM_POOL_BYTES)
            (dms, dms_min), (dlms, dlms_min), (dfl, dfl_min) = _time_pool_alternated(
                (det.detect, fast.detect, frame_max), dpool, repeat)
            del dpool
            for r, m, m_min in ((rows[-2], dms, dms_min), (rows[-1], dlms, dlms_min)):
                r.update({"dram_ms": m, "dram_floor_ms": dfl, "dram_floor_x": m / dfl,
                          "dram_ms_min": m_min, "dram_floor_ms_min": dfl_min,
                          "dram_floor_x_min": m_min / dfl_min})
        print(f"detect {w}x{h} n={n}: done", file=sys.stderr, flush=True)
    # a 4-camera tick: four different 640x480 frames, 18 markers each
    pool = _pool(640, 480, 18, rng, min_frames=16)
    dets = [Detector(640, 480, threshold=20.0, background=spots.BACKGROUND_DN) for _ in range(4)]
    cvb = OpenCVBaseline(20.0, spots.BACKGROUND_DN)
    ticks = [pool[i:i + 4] for i in range(0, len(pool) - 3, 4)]

    def tick(fr, ds=dets):
        for d, f in zip(ds, fr):
            d.detect(f)

    def tick_cv(fr):
        for f in fr:
            cvb.detect(f)

    def tick_floor(fr):
        for f in fr:
            frame_max(f)

    ms, ms_min = _time_pool(tick, ticks, repeat, True)
    base, base_min = _time_pool(tick_cv, ticks, repeat, True)
    floor, floor_min = _time_pool(tick_floor, ticks, repeat, True)
    rows.append({"bench": "detect", "case": "4-camera tick 640x480 n=18", "impl": "numba-gauss",
                 "ms": ms, "baseline_impl": "opencv", "baseline_ms": base, "speedup": base / ms,
                 "floor_ms": floor, "floor_x": ms / floor, "per_s": 1e3 / ms, "ms_min": ms_min,
                 "baseline_ms_min": base_min, "floor_ms_min": floor_min,
                 "speedup_min": base_min / ms_min, "floor_x_min": ms_min / floor_min})
    return rows


def _match(dots, uv, tol=1.5):
    """Greedy nearest matching; returns (errors (M, 2) for matched truths, n matched)."""
    if len(dots) == 0:
        return np.zeros((0, 2)), np.zeros(len(uv), bool), np.zeros(0, int)
    dist = np.linalg.norm(dots[:, None, :2].astype(np.float64) - uv[None], axis=2)
    j = dist.argmin(axis=0)
    ok = dist[j, np.arange(len(uv))] < tol
    return dots[j[ok], :2] - uv[ok], ok, j[ok]


def sawtooth_px(estimator: str, n_phase: int = 21, scale: float = 64.0) -> float:
    """Max |mean error| over subpixel phases on noise-free frames (pixel locking), px.

    The frames are uint16 with the intensities scaled by ``scale`` so that quantisation does
    not mask the estimator's own bias.
    """
    H, W = 48, 64
    worst = 0.0
    phases = np.linspace(-0.5, 0.5, n_phase)
    det = Detector(W, H, threshold=20.0 * scale, background=spots.BACKGROUND_DN * scale,
                   estimator=estimator, read_noise_dn=spots.READ_NOISE_DN * scale,
                   gain_dn_per_e=scale)
    for py in (0.0, 0.25):
        for axis in (0, 1):
            for ph in phases:
                uv = np.array([[32.0 + (ph if axis == 0 else py), 24.0 + (py if axis == 0 else ph)]])
                exp = spots.spot_expectation((H, W), uv, [170.0]) * scale
                img = np.clip(np.rint(exp), 0, 65535).astype(np.uint16)
                dots = det.detect(img)
                e, ok, _ = _match(dots, uv)
                if ok.all():
                    worst = max(worst, float(np.abs(e[0, axis])))
    return worst


def accuracy_rows(quick: bool) -> list[dict]:
    rng = np.random.default_rng(3)
    n_frames = 10 if quick else 60
    W, H, n = 640, 480, 40
    frames = [spots.render((H, W), n, rng) for _ in range(n_frames)]
    noise = [spots.add_noise(np.full((H, W), spots.BACKGROUND_DN), rng)
             for _ in range(5 if quick else 30)]
    rows = []
    for est in ("paraboloid", "logparabola", "gauss2d", "gauss", "precise"):
        det = Detector(W, H, estimator=est)  # automatic background and threshold
        errs, crb2, found, total = [], [], 0, 0
        t_det = 0.0
        for img, uv, peaks in frames:
            t0 = time.perf_counter()
            dots = det.detect(img)
            t_det += time.perf_counter() - t0
            e, ok, _ = _match(dots, uv)
            errs.append(e)
            found += int(ok.sum())
            total += len(uv)
            crb2 += [spots.cramer_rao_px(p, n_phase=8) ** 2 for p in peaks[ok]]
        ms = t_det / n_frames * 1e3  # includes first-call compilation only if not cached
        fp = sum(len(det.detect(f)) for f in noise)
        e = np.concatenate(errs)
        rms = np.sqrt((e ** 2).mean(axis=0))
        crb = float(np.sqrt(np.mean(crb2)))
        rows.append({"bench": "detect-accuracy", "case": f"{W}x{H} n={n} x{n_frames}",
                     "impl": est, "ms": ms, "rms_u_px": float(rms[0]), "rms_v_px": float(rms[1]),
                     "max_err_px": float(np.abs(e).max()), "crb_px": crb,
                     "rms_over_crb": float(rms.max() / crb), "sawtooth_px": sawtooth_px(est),
                     "detection_rate": found / total,
                     "false_pos_per_frame": fp / len(noise)})
        print(f"accuracy {est}: done", file=sys.stderr, flush=True)
    return rows


#: frames of the detection-rate row: 750 x 40 = 30,000 markers, enough for a 95 % lower bound
#: above 99.99 % when none is missed (quick mode: 25 frames)
DETECTION_FRAMES = 750
NOISE_FRAMES = 300


def _rate_lower_bound(k: int, n: int, conf: float = 0.95) -> float:
    """One-sided Clopper-Pearson lower bound on a rate after k successes in n trials."""
    if n == 0 or k == 0:
        return 0.0
    from scipy.stats import beta

    return float(beta.ppf(1.0 - conf, k, n - k + 1))


def detection_rows(quick: bool) -> list[dict]:
    """The detection rate on enough markers to bound it near 100 %, and false positives.

    The default estimator with the automatic background and threshold (as a node runs it) on
    fresh noisy 640x480 frames of 40 markers; a marker counts as detected when a dot lies within
    1.5 px of its true centre.  ``rate_lo95`` is the one-sided 95 % Clopper-Pearson lower bound
    of the rate; ``false_pos_per_frame`` is over ``noise_frames`` noise-only frames.
    """
    rng = np.random.default_rng(17)
    W, H, n = 640, 480, 40
    n_frames = 25 if quick else DETECTION_FRAMES
    n_noise = 10 if quick else NOISE_FRAMES
    det = Detector(W, H)
    found = total = extra = 0
    for i in range(n_frames):
        img, uv, _ = spots.render((H, W), n, rng)
        dots = det.detect(img)
        _, ok, j = _match(dots, uv)
        found += int(ok.sum())
        total += len(uv)
        extra += len(dots) - len(np.unique(j))  # dots matched to no marker
        if (i + 1) % 250 == 0:
            print(f"detection: {i + 1}/{n_frames} frames", file=sys.stderr, flush=True)
    fp = 0
    for _ in range(n_noise):
        fp += len(det.detect(spots.add_noise(np.full((H, W), spots.BACKGROUND_DN), rng)))
    return [{"bench": "detect-detection", "case": f"{W}x{H} n={n} x{n_frames}",
             "impl": det.estimator, "markers": total, "missed": total - found,
             "detection_rate": found / total, "rate_lo95": _rate_lower_bound(found, total),
             "unmatched_dots": extra, "noise_frames": n_noise,
             "false_pos_per_frame": fp / n_noise}]


def run(quick: bool) -> list[dict]:
    """Rows of ``lumocap bench detect`` (see the module docstring)."""
    assert set(ESTIMATORS) >= {"paraboloid", "logparabola", "gauss2d", "gauss", "precise"}
    return speed_rows(quick) + accuracy_rows(quick) + detection_rows(quick)


if __name__ == "__main__":
    from common.bench import format_table

    print(format_table(run("--quick" in sys.argv)))
