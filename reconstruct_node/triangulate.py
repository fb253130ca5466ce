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
    X0 = _solve(np.broadcast_to(P[:, None], (C, N, 3, 4)), x, ok)
    # The homogeneous solve depends on where the world origin is (row scaling
    # weighs the 4th coordinate against the others).  Solving again with the
    # origin moved to each point's first estimate (Hartley's conditioning)
    # makes the result independent of the frame the cameras are given in.
    X0 = np.where(np.isfinite(X0), X0, 0.0)
    Pn = np.broadcast_to(P[:, None], (C, N, 3, 4)).copy()
    Pn[..., 3] += np.einsum("cij,nj->cni", P[:, :, :3], X0)
    out = _solve(Pn, x, ok) + X0
    out[ok.sum(axis=0) < 2] = np.nan
    return out


def _solve(P: np.ndarray, x: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Least-squares homogeneous solve (N, 3) with per-observation P (C, N, 3, 4)."""
    C, N = ok.shape
    r1 = x[:, :, 0, None] * P[:, :, 2, :] - P[:, :, 0, :]
    r2 = x[:, :, 1, None] * P[:, :, 2, :] - P[:, :, 1, :]
    A = np.stack([r1, r2], axis=2)  # (C, N, 2, 4)
    A = A / np.maximum(np.linalg.norm(A, axis=3, keepdims=True), 1e-300)
    A = np.where(ok[:, :, None, None], A, 0.0)
    A = A.transpose(1, 0, 2, 3).reshape(N, 2 * C, 4)
    _, _, vt = np.linalg.svd(A)
    X = vt[:, -1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        return X[:, :3] / X[:, 3:4]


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


def refine_nview(P: np.ndarray, xy: np.ndarray, xyz0: np.ndarray, mask: np.ndarray | None = None,
                 weight: np.ndarray | None = None, iterations: int = 3) -> np.ndarray:
    """Gauss-Newton refinement of points ``xyz0 (N, 3)`` minimizing the reprojection error.

    The nonlinear step after :func:`triangulate_nview`: with ``P = [R | t]`` and
    undistorted normalized ``xy`` the cost is the sum over cameras of
    ``weight[c]**2 * |proj_c(X) - xy[c]|**2``; ``weight = f`` (pixels per unit of
    normalized coordinates) makes it the reprojection error in pixels, which
    is the maximum-likelihood estimate for isotropic pixel noise.

    Parameters
    ----------
    P : (C, 3, 4) ndarray
    xy : (C, N, 2) ndarray, NaN where unseen
    xyz0 : (N, 3) ndarray, starting points (NaN rows stay NaN)
    mask : (C, N) bool ndarray, optional
    weight : (C,) ndarray, optional (default ones)
    iterations : int

    Returns
    -------
    (N, 3) ndarray
    """
    P = np.asarray(P, float)
    xy = np.asarray(xy, float)
    X = np.array(xyz0, float, copy=True)
    C, N, _ = xy.shape
    ok = np.isfinite(xy).all(axis=2)
    if mask is not None:
        ok &= np.asarray(mask, bool)
    good = np.isfinite(X).all(axis=1) & (ok.sum(axis=0) >= 2)
    if not good.any():
        return X
    w2 = np.ones(C) if weight is None else np.asarray(weight, float) ** 2
    wok = np.where(ok, w2[:, None], 0.0)[:, good]  # (C, n)
    obs = np.where(ok[..., None], xy, 0.0)[:, good]  # (C, n, 2)
    Xg = X[good]
    R, t = P[:, :, :3], P[:, :, 3]
    for _ in range(iterations):
        p = np.einsum("cij,nj->cni", R, Xg) + t[:, None, :]  # (C, n, 3)
        z = p[..., 2]
        z = np.where(np.abs(z) < 1e-9, 1e-9, z)
        u = p[..., 0] / z
        v = p[..., 1] / z
        ru = u - obs[..., 0]
        rv = v - obs[..., 1]
        # Jacobians (C, n, 3)
        Ju = (R[:, None, 0, :] - u[..., None] * R[:, None, 2, :]) / z[..., None]
        Jv = (R[:, None, 1, :] - v[..., None] * R[:, None, 2, :]) / z[..., None]
        H = np.einsum("cn,cni,cnj->nij", wok, Ju, Ju) + np.einsum("cn,cni,cnj->nij", wok, Jv, Jv)
        g = np.einsum("cn,cni,cn->ni", wok, Ju, ru) + np.einsum("cn,cni,cn->ni", wok, Jv, rv)
        H += np.eye(3) * 1e-12 * np.trace(H, axis1=1, axis2=2)[:, None, None]
        try:
            dx = np.linalg.solve(H, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            break
        Xg = Xg - dx
        if np.abs(dx).max() < 1e-9:
            break
    X[good] = Xg
    return X


def point_ray_distance(origin_m: np.ndarray, dir_unit: np.ndarray, xyz_m: np.ndarray) -> np.ndarray:
    """Distance (...) from points to rays; arrays broadcast over their leading axes (..., 3)."""
    v = xyz_m - origin_m
    perp = v - (v * dir_unit).sum(axis=-1, keepdims=True) * dir_unit
    return np.linalg.norm(perp, axis=-1)


def two_ray_error(o1: np.ndarray, d1: np.ndarray, o2: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Half the distance (...) between two rays (thesis eq. B.34 and the text after it).

    ``o`` are origins, ``d`` unit directions (..., 3); parallel rays give
    their (half) separation.
    """
    n = np.cross(d1, d2)
    nn = np.linalg.norm(n, axis=-1)
    w = o2 - o1
    with np.errstate(divide="ignore", invalid="ignore"):
        skew = np.abs((w * n).sum(axis=-1)) / nn
    par = np.linalg.norm(w - (w * d1).sum(axis=-1, keepdims=True) * d1, axis=-1)
    return 0.5 * np.where(nn > 1e-12, skew, par)
