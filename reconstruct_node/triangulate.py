"""N-view triangulation (thesis eq. B.28, the SVD formulation).

Letters: C cameras, N points.  Each camera c with projection ``P[c] (3, 4)``
and observation ``(x, y)`` contributes the two rows ``x P3 - P1`` and
``y P3 - P2`` of a homogeneous system ``A X = 0``; X is the right singular
vector of the smallest singular value.  Rows are normalized so that every
camera weighs the same whatever its depth.
"""
from __future__ import annotations

import numpy as np


def triangulate_nview(P: np.ndarray, xy: np.ndarray, mask: np.ndarray | None = None
                      ) -> np.ndarray:
    """3-D points (N, 3) from C views.

    Parameters
    ----------
    P : (C, 3, 4) ndarray
        Projection matrices mapping world points to the coordinates of ``xy``
        (``[R|t]`` for undistorted normalized coordinates, ``K[R|t]`` for
        undistorted pixels).
    xy : (C, N, 2) ndarray
        Undistorted observations; NaN where a camera did not see a point.
    mask : (C, N) bool ndarray, optional
        Which observations to use (default: the finite ones).

    Returns
    -------
    (N, 3) ndarray
        NaN for points with fewer than two usable views.
    """
    P = np.asarray(P, float)
    xy = np.asarray(xy, float)
    if P.ndim != 3 or P.shape[1:] != (3, 4):
        raise ValueError(f"P must be (C, 3, 4), got {P.shape}")
    if xy.ndim != 3 or xy.shape[0] != P.shape[0] or xy.shape[2] != 2:
        raise ValueError(f"xy must be (C, N, 2) with C={P.shape[0]}, got {xy.shape}")
    C, N, _ = xy.shape
    ok = np.isfinite(xy).all(axis=2)
    if mask is not None:
        ok &= np.asarray(mask, bool)
    x = np.where(ok[..., None], xy, 0.0)
    # rows (N, C, 2, 4)
    r1 = x[:, :, 0, None] * P[:, None, 2, :] - P[:, None, 0, :]
    r2 = x[:, :, 1, None] * P[:, None, 2, :] - P[:, None, 1, :]
    A = np.stack([r1, r2], axis=2)  # (C, N, 2, 4)
    A = A / np.maximum(np.linalg.norm(A, axis=3, keepdims=True), 1e-300)
    A = np.where(ok[:, :, None, None], A, 0.0)
    A = A.transpose(1, 0, 2, 3).reshape(N, 2 * C, 4)
    _, _, vt = np.linalg.svd(A)
    X = vt[:, -1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = X[:, :3] / X[:, 3:4]
    out[ok.sum(axis=0) < 2] = np.nan
    return out


def triangulate_cameras(cameras, uv_px: np.ndarray, mask: np.ndarray | None = None
                        ) -> np.ndarray:
    """3-D points (N, 3) from distorted pixels ``uv_px (C, N, 2)`` of ``cameras`` (C)."""
    uv_px = np.asarray(uv_px, float)
    xy = np.stack([c.undistort(uv_px[i]) for i, c in enumerate(cameras)])
    P = np.stack([np.hstack([c.R, c.tvec[:, None]]) for c in cameras])
    return triangulate_nview(P, xy, mask)


def ray_residuals(cameras, uv_px: np.ndarray, xyz_m: np.ndarray) -> np.ndarray:
    """Distance (C, N) in metres from each point to each camera's ray (NaN where unseen).

    The thesis's 'local' calibration figure is the RMS of these.
    """
    out = np.full(np.asarray(uv_px).shape[:2], np.nan)
    for i, c in enumerate(cameras):
        o, d = c.rays(uv_px[i])
        v = xyz_m - o
        perp = v - (v * d).sum(axis=1, keepdims=True) * d
        out[i] = np.linalg.norm(perp, axis=1)
    return out
