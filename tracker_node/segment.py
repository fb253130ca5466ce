"""Foreground/background segmentation of thesis §2.2.3 and the blurred silhouette.

Per pixel, the mean and variance of Y, Cr, Cb are learned from frames of the
empty scene (:class:`BackgroundModel`).  A pixel of a new frame is
foreground when its Cr or Cb is more than ``k_sigma`` (3) standard
deviations from the background mean, or when its Y is more than ``k_sigma``
σ *above* it: the one-sided Y rule keeps shadows (darker, same chroma) in
the background.  The thesis proposes, and we implement, an adaptive
background: pixels classified as background pull their statistics towards
the new frame by ``alpha`` per frame, following slow lighting change.  The
binary silhouette is then blurred with a Gaussian of ``sigma_px``, so that a
cross-section of a boundary reads 0 outside, 0.5 on the boundary and 1
inside: ``Φ(−d/σ)`` at signed distance d (+ outside).

``impl="numba"`` runs :mod:`tracker_node._kernels` and OpenCV's blur;
``impl="numpy"`` runs the plain-numpy references below (the tests pin one on
the other, the benchmark times both).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _kernels

K_SIGMA = 3.0
ALPHA = 0.02
VAR_FLOOR = 1.0
SIGMA_PX = 3.0
BG_STRIDE = 4


@dataclass
class BackgroundModel:
    """Per-pixel YCrCb statistics.

    Attributes
    ----------
    mean, var : (H, W, 3) float32 ndarray
        Channel order Y, Cr, Cb.
    n_frames : int
    """

    mean: np.ndarray
    var: np.ndarray
    n_frames: int

    @property
    def shape(self) -> tuple[int, int]:
        return self.mean.shape[:2]

    @classmethod
    def from_frames(cls, frames, var_floor: float = VAR_FLOOR) -> "BackgroundModel":
        """Statistics of an iterable of YCrCb frames (H, W, 3) uint8 (at least 2)."""
        s1 = s2 = None
        n = 0
        for f in frames:
            f = _check_frame(f, None if s1 is None else s1.shape[:2])
            if s1 is None:
                s1 = np.zeros(f.shape, np.float64)
                s2 = np.zeros(f.shape, np.float64)
            _kernels.accumulate_stats(f, s1, s2)
            n += 1
        if n < 2:
            raise ValueError(f"background: need at least 2 frames of the empty scene, got {n}")
        mean = s1 / n
        var = np.maximum(s2 / n - mean ** 2, 0) * (n / (n - 1))
        return cls(mean.astype(np.float32), np.maximum(var, var_floor).astype(np.float32), n)

    def copy(self) -> "BackgroundModel":
        return BackgroundModel(self.mean.copy(), self.var.copy(), self.n_frames)


def _check_frame(frame, shape=None) -> np.ndarray:
    f = np.asarray(frame)
    if f.ndim != 3 or f.shape[2] != 3 or f.dtype != np.uint8:
        raise ValueError(f"frame must be (H, W, 3) uint8 YCrCb, got {f.shape} {f.dtype}")
    if shape is not None and f.shape[:2] != tuple(shape):
        raise ValueError(f"frame is {f.shape[1]}x{f.shape[0]}, the background model is "
                         f"{shape[1]}x{shape[0]}")
    return np.ascontiguousarray(f)


# --------------------------------------------------------------------------
# numpy references
# --------------------------------------------------------------------------
def segment_update_numpy(frame, mean, var, k_sigma, alpha, var_floor, fg) -> int:
    """Plain-numpy twin of :func:`tracker_node._kernels.segment_update` on a whole frame."""
    d = frame.astype(np.float32) - mean
    k2 = np.float32(k_sigma * k_sigma)
    is_fg = ((d[..., 1] ** 2 > k2 * var[..., 1]) | (d[..., 2] ** 2 > k2 * var[..., 2])
             | ((d[..., 0] > 0) & (d[..., 0] ** 2 > k2 * var[..., 0])))
    fg[...] = is_fg
    if alpha > 0:
        bg = ~is_fg
        a = np.float32(alpha)
        mean[bg] += a * d[bg]
        var[bg] = np.maximum((1 - a) * var[bg] + a * d[bg] ** 2, np.float32(var_floor))
    return int(is_fg.sum())


def gaussian_kernel(sigma_px: float) -> np.ndarray:
    r = int(np.ceil(3 * sigma_px))
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma_px) ** 2)
    return (k / k.sum()).astype(np.float32)


def blur_numpy(img: np.ndarray, sigma_px: float) -> np.ndarray:
    """Separable Gaussian blur (H, W) float32, borders reflected like OpenCV's default."""
    k = gaussian_kernel(sigma_px)
    r = len(k) // 2
    p = np.pad(img, r, mode="reflect")
    tmp = np.zeros((p.shape[0], img.shape[1]), np.float32)
    for i, kv in enumerate(k):
        tmp += kv * p[:, i:i + img.shape[1]]
    out = np.zeros(img.shape, np.float32)
    for i, kv in enumerate(k):
        out += kv * tmp[i:i + img.shape[0]]
    return out


def blur_cv2(img: np.ndarray, sigma_px: float) -> np.ndarray:
    import cv2

    k = gaussian_kernel(sigma_px)
    return cv2.sepFilter2D(img, cv2.CV_32F, k, k, borderType=cv2.BORDER_REFLECT_101)


def bilinear_grad_numpy(img: np.ndarray, uv: np.ndarray):
    """Plain-numpy twin of :func:`tracker_node._kernels.bilinear_grad`: values (S,), gradients (S, 2)."""
    h, w = img.shape
    u, v = uv[:, 0], uv[:, 1]
    ok = (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1)
    uc, vc = np.where(ok, u, 0), np.where(ok, v, 0)
    j = np.minimum(uc.astype(int), w - 2)
    i = np.minimum(vc.astype(int), h - 2)
    fu, fv = uc - j, vc - i
    a, b = img[i, j], img[i, j + 1]
    c, d = img[i + 1, j], img[i + 1, j + 1]
    val = (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv
    g = np.stack([(b - a) * (1 - fv) + (d - c) * fv, (c - a) * (1 - fu) + (d - b) * fu], axis=1)
    val = np.where(ok, val, np.nan)
    g[~ok] = 0
    return val, g


def bilinear_grad(img: np.ndarray, uv: np.ndarray, impl: str = "numba"):
    """Bilinear values (S,) and gradients (S, 2) of ``img`` (H, W) at ``uv`` (S, 2) pixels."""
    uv = np.ascontiguousarray(uv, np.float64)
    if impl == "numpy":
        return bilinear_grad_numpy(img, uv)
    val = np.empty(len(uv))
    g = np.empty((len(uv), 2))
    _kernels.bilinear_grad(np.ascontiguousarray(img, np.float32), uv, val, g)
    return val, g


# --------------------------------------------------------------------------
# the segmenter
# --------------------------------------------------------------------------
class Segmenter:
    """Background statistics, the 3σ tests, the adaptive update and the blurred silhouette.

    Parameters
    ----------
    background : BackgroundModel
        Learned from frames of the empty scene; copied (the segmenter adapts its own copy).
    k_sigma : float
        Threshold in standard deviations (thesis: 3).
    alpha : float
        Adaptive-background learning rate per frame (0: the thesis's fixed statistics).
    sigma_px : float
        Gaussian blur of the silhouette, pixels.
    impl : {"numba", "numpy"}
    """

    def __init__(self, background: BackgroundModel, *, k_sigma: float = K_SIGMA,
                 alpha: float = ALPHA, sigma_px: float = SIGMA_PX, var_floor: float = VAR_FLOOR,
                 impl: str = "numba"):
        if background is None:
            raise ValueError("background model is missing: learn one from frames of the empty "
                             "scene (--background)")
        if impl not in ("numba", "numpy"):
            raise ValueError(f"impl must be 'numba' or 'numpy', got {impl!r}")
        if not (k_sigma > 0 and 0 <= alpha < 1 and sigma_px > 0):
            raise ValueError("k_sigma and sigma_px must be positive, alpha in [0, 1)")
        self.bg = background.copy()
        self.k_sigma, self.alpha, self.sigma_px = float(k_sigma), float(alpha), float(sigma_px)
        self.var_floor = float(var_floor)
        self.impl = impl
        h, w = self.bg.shape
        self.fg = np.zeros((h, w), np.float32)
        self._out = np.zeros((h, w), np.float32)
        self._pad = len(gaussian_kernel(self.sigma_px))  # blur support beyond the box
        self._tick = 0
        self.fg_count = 0

    @property
    def shape(self) -> tuple[int, int]:
        return self.bg.shape

    def __call__(self, frame, roi=None) -> np.ndarray:
        """Blurred silhouette (H, W) float32 in [0, 1] of a YCrCb frame (H, W, 3) uint8.

        ``roi = (x0, y0, x1, y1)`` (pixels, half-open) segments and blurs only
        that box (numba implementation): the rest of the returned image is 0,
        and the background outside the box is refreshed on every
        ``BG_STRIDE``-th row, in turn, so that slow lighting change is still
        followed.  Without ``roi`` the whole frame is processed.
        """
        f = _check_frame(frame, self.shape)
        h, w = self.shape
        self._tick += 1
        if self.impl == "numpy":
            self.fg_count = segment_update_numpy(f, self.bg.mean, self.bg.var, self.k_sigma,
                                                 self.alpha, self.var_floor, self.fg)
            return blur_numpy(self.fg, self.sigma_px)
        if roi is None:
            self.fg_count = _kernels.segment_update(f, self.bg.mean, self.bg.var, self.k_sigma,
                                                    self.alpha, self.var_floor, self.fg,
                                                    0, h, 0, w, 1, 0, 0, 0, 0, 0)
            return blur_cv2(self.fg, self.sigma_px)
        r = self._pad
        x0, y0 = max(int(roi[0]) - r, 0), max(int(roi[1]) - r, 0)
        x1, y1 = min(int(roi[2]) + r, w), min(int(roi[3]) + r, h)
        if x1 - x0 < 2 or y1 - y0 < 2:
            self.fg_count = 0
            self._out[:] = 0
            return self._out
        self.fg_count = _kernels.segment_update(f, self.bg.mean, self.bg.var, self.k_sigma,
                                                self.alpha, self.var_floor, self.fg,
                                                y0, y1, x0, x1, 1, 0, 0, 0, 0, 0)
        _kernels.segment_update(f, self.bg.mean, self.bg.var, self.k_sigma, self.alpha,
                                self.var_floor, self.fg, 0, h, 0, w, BG_STRIDE,
                                self._tick % BG_STRIDE, x0, x1, y0, y1)
        self._out[:] = 0
        self._out[y0:y1, x0:x1] = blur_cv2(np.ascontiguousarray(self.fg[y0:y1, x0:x1]),
                                           self.sigma_px)
        return self._out
