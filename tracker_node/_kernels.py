"""numba kernels of the arm tracker; :mod:`tracker_node.segment` holds the numpy references.

All kernels take C-contiguous arrays of pinned dtypes (the public wrappers
coerce): frames ``uint8 (H, W, 3)`` YCrCb, statistics ``float32 (H, W, 3)``,
images ``float32 (H, W)``, sample positions ``float64 (S, 2)``.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, fastmath=True)
def segment_update(frame, mean, var, k_sigma, alpha, var_floor, fg, i0, i1, j0, j1, istep,
                   ioff, ex0, ex1, ey0, ey1):
    """Thesis §2.2.3 foreground test, then the adaptive background update, on part of a frame.

    A pixel is foreground (``fg = 1``) when |Cr − μ| or |Cb − μ| exceeds
    ``k_sigma`` σ, or when Y − μ exceeds ``k_sigma`` σ (one-sided: a shadow only
    darkens).  Background pixels move their mean and variance towards the
    frame by ``alpha`` (exponential forgetting; 0 disables the update);
    variances are kept >= ``var_floor``.

    Visits rows ``i0 <= i < i1`` with ``(i - ioff) % istep == 0`` and columns
    ``j0 <= j < j1``, skipping the box ``ex0 <= j < ex1, ey0 <= i < ey1``
    (an empty box skips nothing).  Returns the foreground count.
    """
    k2 = np.float32(k_sigma * k_sigma)
    a = np.float32(alpha)
    b = np.float32(1.0) - a
    vf = np.float32(var_floor)
    n = 0
    for i in range(i0, i1):
        if (i - ioff) % istep != 0:
            continue
        in_rows = ey0 <= i < ey1
        for j in range(j0, j1):
            if in_rows and ex0 <= j < ex1:
                continue
            dy = np.float32(frame[i, j, 0]) - mean[i, j, 0]
            dcr = np.float32(frame[i, j, 1]) - mean[i, j, 1]
            dcb = np.float32(frame[i, j, 2]) - mean[i, j, 2]
            is_fg = ((dcr * dcr > k2 * var[i, j, 1]) | (dcb * dcb > k2 * var[i, j, 2])
                     | ((dy > 0) & (dy * dy > k2 * var[i, j, 0])))
            if is_fg:
                fg[i, j] = 1.0
                n += 1
            else:
                fg[i, j] = 0.0
                if a > 0:
                    mean[i, j, 0] += a * dy
                    mean[i, j, 1] += a * dcr
                    mean[i, j, 2] += a * dcb
                    var[i, j, 0] = max(b * var[i, j, 0] + a * dy * dy, vf)
                    var[i, j, 1] = max(b * var[i, j, 1] + a * dcr * dcr, vf)
                    var[i, j, 2] = max(b * var[i, j, 2] + a * dcb * dcb, vf)
    return n


@njit(cache=True)
def bilinear_grad(img, uv, out_val, out_grad):
    """Bilinear values (S,) and their exact gradients (S, 2) of ``img`` at pixel positions uv (S, 2).

    Positions outside ``[0, W-1] × [0, H-1]`` get NaN.  The gradient is the
    derivative of the bilinear interpolant (∂/∂u, ∂/∂v).
    """
    h, w = img.shape
    for s in range(uv.shape[0]):
        u = uv[s, 0]
        v = uv[s, 1]
        if not (u >= 0.0 and v >= 0.0 and u <= w - 1 and v <= h - 1):
            out_val[s] = np.nan
            out_grad[s, 0] = 0.0
            out_grad[s, 1] = 0.0
            continue
        j = min(int(u), w - 2)
        i = min(int(v), h - 2)
        fu = u - j
        fv = v - i
        a = img[i, j]
        b = img[i, j + 1]
        c = img[i + 1, j]
        d = img[i + 1, j + 1]
        out_val[s] = (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv
        out_grad[s, 0] = (b - a) * (1 - fv) + (d - c) * fv
        out_grad[s, 1] = (c - a) * (1 - fu) + (d - b) * fu


@njit(cache=True)
def accumulate_stats(frame, s1, s2):
    """Add a frame (H, W, 3) uint8 to running sums s1, s2 (float64) of values and squares."""
    h, w, c = frame.shape
    for i in range(h):
        for j in range(w):
            for k in range(c):
                x = np.float64(frame[i, j, k])
                s1[i, j, k] += x
                s2[i, j, k] += x * x
