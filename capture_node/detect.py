"""Dot detection (thesis B.2.2): [1 2 1] blur, 8-neighbour local maxima, subpixel refinement.

:class:`Detector` is the fast path (numba kernel in :mod:`capture_node._kernels`, one fused pass
that only looks closely at the neighbourhoods of pixels above a raw threshold);
:func:`detect_reference` is a plain-numpy implementation of the same definition that the tests
compare it with.

Definition
----------
``B = (k^T k) * I / 16`` with ``k = [1 2 1]`` (edge pixels replicated).  A dot is a pixel
(row ``y``, column ``x``, ``1 <= y <= H-2``, ``1 <= x <= W-2``) whose ``B`` is greater than that of
its 8 neighbours, or an 8-connected plateau of equal ``B`` with no greater neighbour (one dot,
tested at its first pixel in raster order and refined there when the plateau has at most 4
pixels — accidental ties of the integer blur — else placed at the plateau centroid), with ``B - bg > threshold``,
inside the mask, and whose blob passes the shape test: the full width at half maximum of ``B``
along the rows, columns and both diagonals is at most ``max_width_px`` and the largest over the
smallest of those widths at most ``max_elongation``.  Rejected blobs are counted in
:attr:`Detector.last_rejected`.

Returned rows are ``[u, v, peak]``: ``u`` column and ``v`` row in distorted pixel coordinates,
pixel (0, 0) being the centre of the top-left pixel (SPEC §5), and ``peak = B - bg`` at the dot
pixel in source units (DN).  Rows are sorted in raster order of the dot pixel.  When more than
``max_dots`` dots are found, the ``max_dots`` brightest are kept and the rest counted in
:attr:`Detector.overflow`.

Estimators (``estimator=``): ``"paraboloid"`` — the thesis's least-squares quadratic on the 3x3
block of ``B``; ``"logparabola"`` — log-parabola through the centre row and column of the 3x3 block
of ``B`` (exact for a sampled Gaussian); ``"gauss2d"`` — least-squares quadratic of ``log(B - bg)``
on the 3x3 block; ``"gauss"`` (default) — weighted Gauss-Newton fits of a 1-D pixel-integrated
Gaussian (free amplitude and width) to the row and column sums of the raw 7x7 block, started from
``"logparabola"``; ``"precise"`` — weighted Gauss-Newton fit of a pixel-integrated 2-D Gaussian
(free amplitude and width, known background) to the raw 7x7 block, started from
``"logparabola"``.  Their measured bias, pixel locking and noise are in docs/capture.md.
"""
from __future__ import annotations

import math

import numpy as np

ESTIMATORS = {"paraboloid": 0, "logparabola": 1, "gauss2d": 2, "precise": 3, "gauss": 4}
DEFAULT_MAX_WIDTH_PX = 12.0
DEFAULT_MAX_ELONGATION = 3.0
#: automatic threshold: AUTO_K standard deviations of the blurred background noise, at least AUTO_MIN_DN
AUTO_K = 10.0
AUTO_MIN_DN = 6.0
#: the [1 2 1] x [1 2 1] / 16 blur scales white noise by sqrt(36) / 16
BLUR_NOISE_GAIN = 6.0 / 16.0
#: automatic background: re-estimated every BACKGROUND_EVERY frames from a strided sample
BACKGROUND_EVERY = 30
BACKGROUND_STRIDE = 8
_STORE_FACTOR = 4
_U8 = np.dtype(np.uint8)
_U16 = np.dtype(np.uint16)


def _check_frame(frame, width, height):
    if not isinstance(frame, np.ndarray):
        raise ValueError(f"frame must be a numpy array, got {type(frame).__name__}")
    if frame.ndim != 2:
        raise ValueError(f"frame must be (H, W) grayscale, got shape {frame.shape}")
    if frame.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"frame dtype must be uint8 or uint16, got {frame.dtype}")
    if width is not None and frame.shape != (height, width):
        raise ValueError(f"frame shape {frame.shape} does not match the detector's "
                         f"(height, width) = ({height}, {width})")
    if frame.shape[0] < 3 or frame.shape[1] < 3:
        raise ValueError(f"frame of shape {frame.shape} is smaller than 3x3")
    return np.ascontiguousarray(frame)


def estimate_background(frame: np.ndarray, stride: int = BACKGROUND_STRIDE) -> tuple[float, float]:
    """Background level and raw noise sigma (DN) from a strided sample: median and 1.4826 MAD.

    Returns
    -------
    bg_dn, sigma_dn : float
    """
    s = np.asarray(frame[::stride, ::stride], dtype=np.float32).ravel()
    med = float(np.median(s))
    mad = float(np.median(np.abs(s - med)))
    sigma = 1.4826 * mad
    if sigma == 0.0:  # quantised, nearly noiseless background: use the standard deviation
        sigma = float(np.std(s[s <= med + 3.0])) if s.size else 0.0
    return med, sigma


def auto_threshold(sigma_dn: float) -> float:
    """Automatic threshold (DN above background in the blurred image) for a raw noise sigma."""
    return max(AUTO_K * BLUR_NOISE_GAIN * float(sigma_dn), AUTO_MIN_DN)


def _prepare_background(background, width, height):
    """(bg array (1,1)|(H,W) float64, min level) of a background argument."""
    if background is None:
        return None, None
    if np.isscalar(background):
        b = float(background)
        if not math.isfinite(b):
            raise ValueError(f"background must be finite, got {background!r}")
        return np.full((1, 1), b), b
    arr = np.asarray(background, dtype=np.float64)
    if arr.shape != (height, width):
        raise ValueError(f"background image shape {arr.shape} != (height, width) "
                         f"({height}, {width})")
    if not np.isfinite(arr).all():
        raise ValueError("background image has non-finite values")
    # the threshold compares the blurred frame with the background: blur the background too
    arr = blur_reference(arr) / 16.0
    return np.ascontiguousarray(arr), float(arr.min())


def _prepare_mask(mask, width, height):
    if mask is None:
        return np.ones((1, 1), np.uint8), False
    m = np.asarray(mask)
    if m.shape != (height, width):
        raise ValueError(f"mask shape {m.shape} != (height, width) ({height}, {width})")
    return np.ascontiguousarray(m != 0, dtype=np.uint8), True


def _select(rows: np.ndarray, max_dots: int) -> tuple[np.ndarray, int]:
    """Keep the max_dots brightest rows (ties: raster order), return them in raster order."""
    order = np.argsort(rows[:, 3], kind="stable")
    rows = rows[order]
    n = rows.shape[0]
    if n <= max_dots:
        return rows, 0
    keep = np.argsort(-rows[:, 2], kind="stable")[:max_dots]
    keep.sort()
    return rows[keep], n - max_dots


class Detector:
    """Real-time dot detector for one camera.

    Parameters
    ----------
    width, height : int
        Frame size in pixels.
    threshold : float or None
        Minimum ``B - bg`` of a dot in DN; None or 0 = automatic (:func:`auto_threshold` of the
        background noise, re-estimated with the background).
    estimator : str
        One of :data:`ESTIMATORS` (default ``"gauss"``).
    mask : (H, W) array or None
        Region of interest; pixels where it is 0 hold no dots (static lamps, reflections).
    max_dots : int
        Cap on the dots returned per frame (the brightest are kept).
    background : None, float or (H, W) array
        Background level in DN; None = estimated from the frames (median of a strided sample,
        every :data:`BACKGROUND_EVERY` frames).
    max_width_px, max_elongation : float
        Blob shape limits (see module docstring).
    read_noise_dn, gain_dn_per_e : float
        Noise model used to weight the ``"precise"`` fit.

    Attributes
    ----------
    overflow : int
        Dots dropped by the ``max_dots`` cap in the last call.
    last_rejected : int
        Blobs rejected as too big or too elongated in the last call.
    background_level, threshold_level : float
        Background (minimum, for an image) and threshold in use.
    """

    def __init__(self, width: int, height: int, threshold: float | None = None,
                 estimator: str = "gauss", mask=None, max_dots: int = 256, background=None,
                 max_width_px: float = DEFAULT_MAX_WIDTH_PX,
                 max_elongation: float = DEFAULT_MAX_ELONGATION,
                 read_noise_dn: float = 2.0, gain_dn_per_e: float = 1.0):
        from . import _kernels  # numba import is lazy

        self._k = _kernels
        if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer))
                and width >= 3 and height >= 3):
            raise ValueError(f"width and height must be integers >= 3, got {width!r}, {height!r}")
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {sorted(ESTIMATORS)}, got {estimator!r}")
        if threshold is not None and not (math.isfinite(threshold) and threshold >= 0):
            raise ValueError(f"threshold must be a non-negative number or None, got {threshold!r}")
        if not (isinstance(max_dots, (int, np.integer)) and max_dots >= 1):
            raise ValueError(f"max_dots must be a positive integer, got {max_dots!r}")
        if not max_width_px > 0 or not max_elongation >= 1:
            raise ValueError("max_width_px must be > 0 and max_elongation >= 1")
        self.width, self.height = int(width), int(height)
        self.estimator = estimator
        self.max_dots = int(max_dots)
        self.max_width_px = float(max_width_px)
        self.max_elongation = float(max_elongation)
        self.read_var = float(read_noise_dn) ** 2
        self.gain = float(gain_dn_per_e)
        self._auto_thr = threshold is None or threshold == 0
        self.threshold_level = None if self._auto_thr else float(threshold)
        self._bg, self.background_level = _prepare_background(background, self.width, self.height)
        self._auto_bg = self._bg is None
        self._mask, self._use_mask = _prepare_mask(mask, self.width, self.height)
        shape = (self.height, self.width)
        self._visit = np.zeros(shape, np.int32)
        self._out = np.zeros((max(_STORE_FACTOR * self.max_dots, 1024), 4), np.float64)
        # [thr, raw_thr, estimator, max_width, max_elong, read_var, gain, max_dots, vid, min_bg,
        #  vid_limit, word_path, use_mask] (see _kernels.detect_frame / detect_select)
        self._params = np.zeros(13, np.float64)
        self._params[2:8] = (ESTIMATORS[estimator], self.max_width_px, self.max_elongation,
                             self.read_var, self.gain, self.max_dots)
        # visit stamps: at most 2 W H per call; the kernel clears them before they could
        # overflow int32
        self._params[10] = 2**31 - 2 * self.width * self.height
        self._shape = (self.height, self.width)
        self._word_path = self.width % 8 == 0
        self._params[11] = float(self._word_path)  # the word path for uint8 frames
        self._frames = 0
        self._bg_ahead = False  # refresh_background ran the estimate the next call is due for
        self.overflow = 0
        self.last_rejected = 0
        self.last_found = 0
        self._params[12] = float(self._use_mask)
        # the kernel writes the kept dots here (no allocation per call for them; detect
        # returns a copy or, with copy=False, a view)
        self._dots = np.zeros((self.max_dots, 3), np.float32)
        self._views = [None] * (self.max_dots + 1)  # self._dots[:k] once made
        self._auto = self._auto_bg or self._auto_thr
        self._entry = {}
        self._fn8 = self._fn16 = None  # self._entry's uint8 and uint16 entry points
        if not self._auto:
            self._set_levels()

    def restart_background(self) -> None:
        """Estimate the automatic background and threshold again on the next frame.

        For a warm-up call on a blank frame (which would otherwise stand as the estimate for
        ``BACKGROUND_EVERY`` frames: level 0, threshold at its floor, every noise maximum a dot)
        and for a camera re-opened with another exposure or gain.
        """
        self._frames = 0
        self._bg_ahead = False

    @property
    def background_due(self) -> bool:
        """Whether :meth:`refresh_background` has the periodic estimate to run now (every
        ``BACKGROUND_EVERY`` frames after the first, automatic background or threshold only,
        not already run ahead)."""
        return bool(self._auto and self._frames and not self._frames % BACKGROUND_EVERY
                    and not self._bg_ahead)

    def refresh_background(self, frame: np.ndarray) -> bool:
        """Run the periodic automatic background and threshold estimate now, from ``frame``,
        if the next :meth:`detect` call is due for it (every ``BACKGROUND_EVERY`` frames after
        the first); that call then uses this estimate instead of making one.

        For a caller that can do the estimate after a frame is published, off the next frame's
        path (the capture node: the estimate takes 0.4-0.6 ms on a cold cache, which every 30th
        frame's capture->publish carried).  The first frame (and the first after
        :meth:`restart_background`) is still estimated inside :meth:`detect`.  Returns whether
        the estimate ran.
        """
        if not self.background_due:
            return False
        self._update_background(_check_frame(frame, self.width, self.height))
        self._set_levels()
        self._bg_ahead = True
        return True

    def set_mask(self, mask) -> None:
        """Replace the region-of-interest mask (None = whole frame)."""
        self._mask, self._use_mask = _prepare_mask(mask, self.width, self.height)
        self._params[12] = float(self._use_mask)
        self._entry = {}
        self._fn8 = self._fn16 = None

    def _set_levels(self):
        p = self._params
        p[0] = self.threshold_level
        p[1] = math.floor(self.background_level + self.threshold_level)
        p[9] = self.background_level

    def _entry_point(self, key, args):
        """numba's typed entry point of ``detect_select`` for frames of dtype number ``key``.

        The frame is typed read-only and unaligned (so is the uint64 word view the kernel makes of
        it): a writeable or read-only (replayed) frame, aligned or not, is then one
        specialisation per dtype (each costs ~20 s of cold numba compilation), and numba's
        argument type dispatch runs once per dtype.  A read-only, unaligned array type only
        promises less: the entry point takes any array of that dtype and dimension (the kernel
        never writes to the frame), of any layout too (the kernel checks the contiguity)."""
        k = self._k.detect_select
        if not hasattr(k, "overloads"):  # NUMBA_DISABLE_JIT
            fn = k
        else:
            from numba import typeof, types

            tys = [typeof(a) for a in args]
            t = tys[0]  # the frame
            tys[0] = types.Array(t.dtype, t.ndim, t.layout, readonly=True, aligned=False)
            sig = tuple(tys)
            if sig not in k.overloads:
                k.compile(sig)  # or loads it from numba's cache
            fn = k.overloads[sig].entry_point
        self._entry[key] = fn
        if key == _U8.num:
            self._fn8 = fn
        elif key == _U16.num:
            self._fn16 = fn
        return fn

    def _update_background(self, frame):
        bg, sigma = estimate_background(frame)
        if self._auto_bg:
            self._bg = np.full((1, 1), bg)
            self.background_level = bg
        if self._auto_thr:
            self.threshold_level = auto_threshold(sigma)

    def detect(self, frame: np.ndarray, copy: bool = True) -> np.ndarray:
        """Dots of one frame.

        Parameters
        ----------
        frame : (H, W) uint8 or uint16 ndarray
        copy : bool
            True (default): the result is a new array.  False: a view of the detector's own
            (max_dots, 3) buffer, valid until the next call (nothing but that view is
            allocated per call; the caller copies what it keeps).

        Returns
        -------
        dots : (N, 3) float32 ndarray
            ``[u, v, peak]`` rows, raster order of the dot pixel.
        """
        # the fast path: few Python operations (each is a cache miss or more on the cold cache
        # of a live node between frames); the kernel checks the contiguity itself
        dt = frame.dtype if frame.__class__ is np.ndarray else None
        fn = self._fn8 if dt is _U8 else self._fn16 if dt is _U16 else None
        if fn is None or frame.shape != self._shape:
            frame = _check_frame(frame, self.width, self.height)  # raises if it cannot do
            fn = None
        if self._auto and self._frames % BACKGROUND_EVERY == 0:
            if not self._bg_ahead:
                self._update_background(frame)
                self._set_levels()
            self._bg_ahead = False
        self._frames += 1
        if fn is None:  # (after the first background estimate: the kernel's types need it)
            dt = frame.dtype.num
            fn = self._entry.get(dt)
            if fn is None:
                fn = self._entry_point(dt, self._args(frame))
        # (a uint8 frame of a width divisible by 8 takes the word path; the kernel makes the
        # frame's uint64 view itself)
        k, over, rej, n = fn(frame, self._bg, self._mask, self._params, self._visit, self._out,
                             self._dots)
        if k < 0:  # not C-contiguous (the kernel read nothing): a contiguous copy
            frame = np.ascontiguousarray(frame)
            k, over, rej, n = fn(frame, self._bg, self._mask, self._params, self._visit,
                                 self._out, self._dots)
        self.overflow = over
        self.last_rejected = rej
        self.last_found = n
        # the view dots[:k], made once per k (a slice costs about as much as the copy)
        v = self._views[k]
        if v is None:
            v = self._views[k] = self._dots[:k]
        if copy:
            return v.copy()
        return v

    def _args(self, frame):
        """The kernel's arguments for ``frame`` (for its typing)."""
        return (frame, self._bg, self._mask, self._params, self._visit, self._out, self._dots)

    __call__ = detect


# --------------------------------------------------------------------------
# plain-numpy reference
# --------------------------------------------------------------------------
def blur_reference(img: np.ndarray) -> np.ndarray:
    """``16 * B``: the [1 2 1] x [1 2 1] blur of ``img`` with replicated edges (int64 or float64)."""
    a = img.astype(np.int64) if img.dtype.kind in "ui" else img.astype(np.float64)
    p = np.pad(a, 1, mode="edge")
    r = p[:, :-2] + 2 * p[:, 1:-1] + p[:, 2:]
    return r[:-2] + 2 * r[1:-1] + r[2:]


_NEIGHBOURS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]


def _half_width_ref(B16, yc, xc, dy, dx, half16, max_r):
    H, W = B16.shape
    prev = float(B16[yc, xc])
    for k in range(1, max_r + 1):
        y, x = yc + k * dy, xc + k * dx
        if not (0 <= y < H and 0 <= x < W):
            return float(k)
        f = float(B16[y, x])
        if f < half16:
            return (k - 1) + (prev - half16) / (prev - f)
        prev = f
    return float(max_r + 1)


def _shape_ok_ref(B16, yc, xc, bg16, peak16, max_width, max_elong):
    half16 = bg16 + 0.5 * peak16
    max_r = int(math.ceil(max_width)) + 1
    ws = []
    for dy, dx, step in ((0, 1, 1.0), (1, 0, 1.0), (1, 1, math.sqrt(2.0)), (1, -1, math.sqrt(2.0))):
        ws.append(step * (_half_width_ref(B16, yc, xc, dy, dx, half16, max_r)
                          + _half_width_ref(B16, yc, xc, -dy, -dx, half16, max_r)))
    wmin, wmax = min(ws), max(ws)
    return wmax <= max_width and wmin > 0 and wmax / wmin <= max_elong


def paraboloid_offsets(f: np.ndarray) -> np.ndarray:
    """Peak offsets (dx, dy) of least-squares quadratics on 3x3 blocks.

    Parameters
    ----------
    f : (N, 3, 3) float64, ``f[n, dy+1, dx+1]``

    Returns
    -------
    (N, 2) float64 offsets, clamped to [-1, 1]; 0 where the quadratic has no maximum.
    """
    x = np.array([-1.0, 0.0, 1.0])[None, :]
    y = np.array([-1.0, 0.0, 1.0])[:, None]
    b = (f * x).sum(axis=(1, 2)) / 6.0
    c = (f * y).sum(axis=(1, 2)) / 6.0
    e = (f * x * y).sum(axis=(1, 2)) / 4.0
    a2 = (f * (x * x - 2.0 / 3.0)).sum(axis=(1, 2)) / 2.0
    c2 = (f * (y * y - 2.0 / 3.0)).sum(axis=(1, 2)) / 2.0
    det = 4.0 * a2 * c2 - e * e
    ok = (det > 0) & (a2 < 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        dx = np.where(ok, (-b * 2.0 * c2 + c * e) / det, 0.0)
        dy = np.where(ok, (-c * 2.0 * a2 + b * e) / det, 0.0)
    return np.clip(np.stack([dx, dy], axis=1), -1.0, 1.0)


def _logpar_ref(lm, l0, lp):
    den = lm - 2.0 * l0 + lp
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den < 0, 0.5 * (lm - lp) / den, 0.0)


def refine_offsets(f: np.ndarray, estimator: str) -> np.ndarray:
    """Subpixel offsets (dx, dy) of 3x3 blocks of background-subtracted ``B`` (N, 3, 3)."""
    from ._kernels import LOG_FLOOR

    if estimator == "paraboloid":
        return paraboloid_offsets(f)
    lf = np.log(np.maximum(f, LOG_FLOOR))
    if estimator == "gauss2d":
        return paraboloid_offsets(lf)
    dx = _logpar_ref(lf[:, 1, 0], lf[:, 1, 1], lf[:, 1, 2])
    dy = _logpar_ref(lf[:, 0, 1], lf[:, 1, 1], lf[:, 2, 1])
    return np.clip(np.stack([dx, dy], axis=1), -1.0, 1.0)


def _int_gauss_ref(x, u, s):
    from scipy.special import erf

    r2s = 1.0 / (math.sqrt(2.0) * s)
    a = (x + 0.5 - u) * r2s
    b = (x - 0.5 - u) * r2s
    val = 0.5 * (erf(a) - erf(b))
    c = 1.0 / math.sqrt(2.0 * math.pi) / s
    ga, gb = c * np.exp(-a * a), c * np.exp(-b * b)
    return val, -(ga - gb), -(ga * (x + 0.5 - u) - gb * (x - 0.5 - u)) / s


def precise_fit_reference(img, bg, yc, xc, u0, v0, amp0, read_var=4.0, gain=1.0):
    """numpy twin of the kernel's Gauss-Newton pixel-integrated Gaussian fit; returns (u, v)."""
    from ._kernels import PRECISE_ITERS, PRECISE_RADIUS as R

    H, W = img.shape
    u, v, s = u0, v0, 1.2
    A = amp0 * 2.0 * math.pi * s * s
    if A <= 0:
        return u0, v0
    y0, y1 = max(yc - R, 0), min(yc + R, H - 1)
    x0, x1 = max(xc - R, 0), min(xc + R, W - 1)
    xs = np.arange(x0, x1 + 1, dtype=np.float64)
    ys = np.arange(y0, y1 + 1, dtype=np.float64)
    block = img[y0:y1 + 1, x0:x1 + 1].astype(np.float64)
    b = bg[y0:y1 + 1, x0:x1 + 1] if bg.shape != (1, 1) else np.full(block.shape, bg[0, 0])
    for _ in range(PRECISE_ITERS):
        gx, gxu, gxs = _int_gauss_ref(xs, u, s)
        gy, gyv, gys = _int_gauss_ref(ys, v, s)
        m = A * gy[:, None] * gx[None, :]
        r = block - b - m
        mv = m + b
        w = 1.0 / (read_var + np.maximum(mv, 0.0) / gain)
        J = np.stack([A * gy[:, None] * gxu[None, :], A * gyv[:, None] * gx[None, :],
                      gy[:, None] * gx[None, :],
                      A * (gy[:, None] * gxs[None, :] + gys[:, None] * gx[None, :])], axis=-1)
        J = J.reshape(-1, 4)
        wr = (w * r).ravel()
        JTJ = (J * w.reshape(-1, 1)).T @ J
        JTJ[np.diag_indices(4)] *= 1.0 + 1e-6
        delta = np.linalg.solve(JTJ, J.T @ wr)
        u, v, A, s = u + delta[0], v + delta[1], A + delta[2], s + delta[3]
        if not (abs(u - u0) < 1.5 and abs(v - v0) < 1.5 and A > 0 and 0.3 < s < 5.0):
            return u0, v0
    return u, v


def _fit_profile_ref(p, x0, u0, var0, gain):
    from ._kernels import MARGINAL_ITERS

    xs = x0 + np.arange(p.size, dtype=np.float64)
    u, s = u0, 1.2
    g, _, _ = _int_gauss_ref(xs, u, s)
    num, den = float((g * p).sum()), float((g * g).sum())
    if not num > 0:
        return u0
    A = num / den
    for _ in range(MARGINAL_ITERS):
        g, du, ds = _int_gauss_ref(xs, u, s)
        m = A * g
        w = 1.0 / (var0 + np.maximum(m, 0.0) / gain)
        J = np.stack([A * du, g, A * ds], axis=1)
        a = (J * w[:, None]).T @ J
        det = np.linalg.det(a)
        if not abs(det) > 1e-300:
            return u0
        d = np.linalg.solve(a, J.T @ (w * (p - m)))
        u, A, s = u + d[0], A + d[1], s + d[2]
        if not (abs(u - u0) < 1.0 and A > 0 and 0.3 < s < 5.0):
            return u0
    return u


def marginal_fit_reference(img, bg, yc, xc, u0, v0, read_var=4.0, gain=1.0):
    """numpy twin of the kernel's fits to the row and column sums of the raw 7x7 block."""
    from ._kernels import MARGINAL_RADIUS as R

    H, W = img.shape
    y0, y1 = max(yc - R, 0), min(yc + R, H - 1)
    x0, x1 = max(xc - R, 0), min(xc + R, W - 1)
    blk_bg = (bg[y0:y1 + 1, x0:x1 + 1] if bg.shape != (1, 1)
              else np.full((y1 - y0 + 1, x1 - x0 + 1), bg[0, 0]))
    blk = img[y0:y1 + 1, x0:x1 + 1].astype(np.float64) - blk_bg
    bmean = float(blk_bg.mean())
    ny, nx = blk.shape
    u = _fit_profile_ref(blk.sum(axis=0), x0, u0, ny * (read_var + bmean / gain), gain)
    v = _fit_profile_ref(blk.sum(axis=1), y0, v0, nx * (read_var + bmean / gain), gain)
    return u, v


def detect_reference(frame: np.ndarray, threshold: float, background, estimator: str = "gauss",
                     mask=None, max_dots: int = 256, max_width_px: float = DEFAULT_MAX_WIDTH_PX,
                     max_elongation: float = DEFAULT_MAX_ELONGATION, read_noise_dn: float = 2.0,
                     gain_dn_per_e: float = 1.0, return_counts: bool = False):
    """Plain-numpy dot detection with the same definition and result as :class:`Detector`.

    ``threshold`` and ``background`` (float or (H, W) array) must be given explicitly.
    Returns the (N, 3) float32 dots, or ``(dots, overflow, rejected)`` with ``return_counts``.
    """
    frame = _check_frame(frame, None, None)
    H, W = frame.shape
    bg, _ = _prepare_background(background, W, H)
    bgfull = np.broadcast_to(bg, (H, W))
    m, use_mask = _prepare_mask(mask, W, H)
    B16 = blur_reference(frame)
    P = np.pad(B16, 1, mode="constant", constant_values=np.iinfo(np.int64).min)
    ge = np.ones((H, W), bool)
    gt = np.ones((H, W), bool)
    for dy, dx in _NEIGHBOURS:
        nb = P[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
        ge &= B16 >= nb
        gt &= B16 > nb
    region = np.zeros((H, W), bool)
    region[1:H - 1, 1:W - 1] = True
    if use_mask:
        region &= m != 0
    peak = B16 / 16.0 - bgfull
    passes = region & (peak > threshold)
    cands = []  # (y, x, n, my, mx)
    for y, x in zip(*np.nonzero(gt & passes)):
        cands.append((int(y), int(x), 1, float(y), float(x)))
    # plateaus: weak maxima with an equal neighbour; flood fill each once
    seen = np.zeros((H, W), bool)
    from ._kernels import MAX_PLATEAU, PLATEAU_REFINE_MAX

    for y0, x0 in zip(*np.nonzero(ge & ~gt)):
        if seen[y0, x0]:
            continue
        v16 = B16[y0, x0]
        stack, members, is_max = [(int(y0), int(x0))], [], True
        seen[y0, x0] = True
        while stack:
            y, x = stack.pop()
            members.append((y, x))
            for dy, dx in _NEIGHBOURS:
                yy, xx = y + dy, x + dx
                if not (0 <= yy < H and 0 <= xx < W):
                    continue
                if B16[yy, xx] > v16:
                    is_max = False
                elif B16[yy, xx] == v16 and not seen[yy, xx]:
                    seen[yy, xx] = True
                    stack.append((yy, xx))
        if not is_max:
            continue
        fy, fx = min(members, key=lambda p: p[0] * W + p[1])
        if passes[fy, fx]:
            my = float(np.mean([p[0] for p in members]))
            mx = float(np.mean([p[1] for p in members]))
            n = len(members) if len(members) <= MAX_PLATEAU else MAX_PLATEAU + 1
            cands.append((fy, fx, n, my, mx))
    rows, rejected = [], 0
    strict = []
    for (y, x, n, my, mx) in cands:
        bgc = float(bgfull[y, x])
        pk = float(peak[y, x])
        if n > MAX_PLATEAU or not _shape_ok_ref(B16, y, x, bgc * 16.0, pk * 16.0, max_width_px,
                                                max_elongation):
            rejected += 1
            continue
        if n <= PLATEAU_REFINE_MAX:
            strict.append((y, x, bgc, pk))
        else:
            rows.append((mx, my, pk, y * W + x))
    if strict:
        ys = np.array([s[0] for s in strict])
        xs = np.array([s[1] for s in strict])
        bgs = np.array([s[2] for s in strict])
        f = np.empty((len(strict), 3, 3))
        for j in range(3):
            for i in range(3):
                f[:, j, i] = B16[ys + j - 1, xs + i - 1] / 16.0 - bgs
        off = refine_offsets(f, "logparabola" if estimator in ("precise", "gauss") else estimator)
        for k, (y, x, bgc, pk) in enumerate(strict):
            u, v = x + off[k, 0], y + off[k, 1]
            if estimator == "precise":
                u, v = precise_fit_reference(frame, bg, y, x, u, v, pk,
                                             float(read_noise_dn) ** 2, float(gain_dn_per_e))
            elif estimator == "gauss":
                u, v = marginal_fit_reference(frame, bg, y, x, u, v,
                                              float(read_noise_dn) ** 2, float(gain_dn_per_e))
            rows.append((u, v, pk, y * W + x))
    arr = np.array(rows, dtype=np.float64).reshape(-1, 4)
    arr, over = _select(arr, int(max_dots))
    dots = np.ascontiguousarray(arr[:, :3], dtype=np.float32)
    if return_counts:
        return dots, over, rejected
    return dots
