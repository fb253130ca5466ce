"""numba kernels of the live per-frame hot spots, each beside its plain-numpy reference.

* :func:`undistort_rays` — distorted pixels → undistorted normalized
  coordinates and world unit rays (reference: :func:`undistort_rays_ref`,
  i.e. ``Camera.undistort`` then ``[x, y, 1] @ R`` normalized).
* :func:`triangulate_nview_nb` — thesis eq. B.28 (null vector of the stacked, row-
  normalized ``x P3 - P1``, ``y P3 - P2`` rows, as the smallest eigenvector of
  their 4x4 normal matrix by Jacobi rotations), same contract as
  :func:`reconstruct_node.triangulate.triangulate_nview` (the reference, SVD).
* :func:`refine_nview_nb` — Gauss-Newton on the weighted reprojection error,
  same contract as :func:`reconstruct_node.triangulate.refine_nview`.

The numpy versions stay the public API (the calibration package uses them);
these kernels are what the grouper calls every frame, where numpy's per-call
overhead on arrays of a few elements dominated the live step.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def _undistort_rays(uv_px, fx, fy, cx, cy, dist, R, iterations):
    n = uv_px.shape[0]
    xy = np.empty((n, 2))
    d = np.empty((n, 3))
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    anyd = (k1 != 0.0) or (k2 != 0.0) or (p1 != 0.0) or (p2 != 0.0) or (k3 != 0.0)
    for i in range(n):
        xd = (uv_px[i, 0] - cx) / fx
        yd = (uv_px[i, 1] - cy) / fy
        x, y = xd, yd
        if anyd:
            for _ in range(iterations):
                r2 = x * x + y * y
                radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
                dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)
                f_x = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
                f_y = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
                a = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
                b = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
                dd = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
                det = a * dd - b * b
                dx = (dd * f_x - b * f_y) / det
                dy = (-b * f_x + a * f_y) / det
                x -= dx
                y -= dy
                if abs(dx) < 1e-15 and abs(dy) < 1e-15:
                    break
        xy[i, 0] = x
        xy[i, 1] = y
        # [x, y, 1] @ R
        s = 0.0
        for j in range(3):
            v = x * R[0, j] + y * R[1, j] + R[2, j]
            d[i, j] = v
            s += v * v
        s = np.sqrt(s)
        for j in range(3):
            d[i, j] /= s
    return xy, d


def undistort_args(cam) -> tuple:
    """The camera's arguments of :func:`_undistort_rays` after the pixels: fx, fy, cx, cy,
    the distortion (5,) and R (3, 3), as the kernel's types (a caller stepping every frame
    takes them once)."""
    return (float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy),
            np.ascontiguousarray(np.asarray(cam.dist, float)),
            np.ascontiguousarray(cam.R, dtype=np.float64))


def undistort_rays(cam, uv_px: np.ndarray, iterations: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Normalized undistorted coordinates (N, 2) and world unit rays (N, 3) of pixels (N, 2)."""
    uv = np.ascontiguousarray(np.asarray(uv_px, float).reshape(-1, 2))
    return _undistort_rays(uv, *undistort_args(cam), int(iterations))


def undistort_rays_ref(cam, uv_px: np.ndarray, iterations: int = 5
                       ) -> tuple[np.ndarray, np.ndarray]:
    """numpy reference of :func:`undistort_rays`."""
    uv = np.asarray(uv_px, float).reshape(-1, 2)
    xy = cam.undistort(uv, iterations=iterations)
    d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ cam.R
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return xy, d


@njit(cache=True, error_model="numpy")
def _null_vector_sym4(M, v):
    """Unit eigenvector ``v`` (4,) of the smallest eigenvalue of the symmetric 4x4 ``M``.

    Cyclic Jacobi rotations (``M`` is overwritten). For the normal matrix ``A^T A``
    of eq. B.28 this is the right singular vector of A's smallest singular value,
    without LAPACK's per-call overhead (an 8x4 ``np.linalg.svd`` costs ~13 us here,
    this ~1 us).
    """
    V = np.eye(4)
    for _ in range(30):
        off = 0.0
        for p in range(3):
            for q in range(p + 1, 4):
                off += M[p, q] * M[p, q]
        diag = 0.0
        for p in range(4):
            diag += M[p, p] * M[p, p]
        if off <= 1e-36 * diag:
            break
        for p in range(3):
            for q in range(p + 1, 4):
                apq = M[p, q]
                if apq == 0.0:
                    continue
                theta = (M[q, q] - M[p, p]) / (2.0 * apq)
                if theta >= 0:
                    t = 1.0 / (theta + np.sqrt(1.0 + theta * theta))
                else:
                    t = -1.0 / (-theta + np.sqrt(1.0 + theta * theta))
                c = 1.0 / np.sqrt(1.0 + t * t)
                s = t * c
                for k in range(4):  # M <- M J (columns p, q)
                    mkp, mkq = M[k, p], M[k, q]
                    M[k, p] = c * mkp - s * mkq
                    M[k, q] = s * mkp + c * mkq
                for k in range(4):  # M <- J^T M (rows p, q)
                    mpk, mqk = M[p, k], M[q, k]
                    M[p, k] = c * mpk - s * mqk
                    M[q, k] = s * mpk + c * mqk
                for k in range(4):
                    vkp, vkq = V[k, p], V[k, q]
                    V[k, p] = c * vkp - s * vkq
                    V[k, q] = s * vkp + c * vkq
    j = 0
    for p in range(1, 4):
        if M[p, p] < M[j, j]:
            j = p
    for k in range(4):
        v[k] = V[k, j]


@njit(cache=True, error_model="numpy")
def _solve_point_nb(P, xy, mask, n, o, A):
    """One point's homogeneous solve with the world origin moved to ``o`` (3,); NaN if < 2 views.

    ``A`` is a (4, 4) work array: the normal matrix of the stacked, row-normalized
    ``x P3 - P1``, ``y P3 - P2`` rows (eq. B.28), whose smallest eigenvector is
    the SVD's null vector of the rows.
    """
    C = xy.shape[0]
    A[:, :] = 0.0
    row = np.empty(4)
    used = 0
    for c in range(C):
        x, y = xy[c, n, 0], xy[c, n, 1]
        if not mask[c, n] or not (np.isfinite(x) and np.isfinite(y)):
            continue
        used += 1
        for r_ in range(2):
            s = 0.0
            for j in range(4):
                p0, p1, p2 = P[c, 0, j], P[c, 1, j], P[c, 2, j]
                if j == 3:  # translated projection: last column + P[:, :3] @ o
                    for k in range(3):
                        p0 += P[c, 0, k] * o[k]
                        p1 += P[c, 1, k] * o[k]
                        p2 += P[c, 2, k] * o[k]
                a = x * p2 - p0 if r_ == 0 else y * p2 - p1
                row[j] = a
                s += a * a
            s = max(s, 1e-300)
            for i in range(4):
                for j in range(i, 4):
                    A[i, j] += row[i] * row[j] / s
    res = np.full(3, np.nan)
    if used < 2:
        return res
    for i in range(4):
        for j in range(i):
            A[i, j] = A[j, i]
    v = np.empty(4)
    _null_vector_sym4(A, v)
    w = v[3]
    for j in range(3):
        res[j] = v[j] / w + o[j]
    return res


@njit(cache=True, error_model="numpy")
def _tri_point(P, xy, mask, n, A, zero):
    """Eq. B.28 of point ``n`` of ``xy (C, N, 2)``: two solves, the second with the origin at
    the first estimate; (x, y, z), NaN with fewer than two views (``A``, ``zero``: scratch)."""
    X0 = _solve_point_nb(P, xy, mask, n, zero, A)
    if not (np.isfinite(X0[0]) and np.isfinite(X0[1]) and np.isfinite(X0[2])):
        if np.isnan(X0[0]):
            return np.nan, np.nan, np.nan  # fewer than two views
        X0 = zero
    X = _solve_point_nb(P, xy, mask, n, X0, A)
    return X[0], X[1], X[2]


@njit(cache=True, error_model="numpy")
def triangulate_nview_nb(P, xy, mask):
    """Kernel of eq. B.28: P (C, 3, 4), xy (C, N, 2), mask (C, N) bool -> (N, 3).

    Two solves per point, the second with the origin at the first estimate,
    as :func:`reconstruct_node.triangulate.triangulate_nview` (origin independence).
    """
    N = xy.shape[1]
    out = np.empty((N, 3))
    A = np.zeros((4, 4))
    zero = np.zeros(3)
    for n in range(N):
        out[n, 0], out[n, 1], out[n, 2] = _tri_point(P, xy, mask, n, A, zero)
    return out


@njit(cache=True, error_model="numpy")
def refine_nview_nb(P, xy, xyz0, mask, w2, iterations):
    """Kernel of the Gauss-Newton refinement: weights ``w2 (C,)`` are squared weights."""
    C, N = xy.shape[0], xy.shape[1]
    X = xyz0.copy()
    H = np.zeros((3, 3))
    g = np.zeros(3)
    for n in range(N):
        if not (np.isfinite(X[n, 0]) and np.isfinite(X[n, 1]) and np.isfinite(X[n, 2])):
            continue
        nok = 0
        for c in range(C):
            if mask[c, n] and np.isfinite(xy[c, n, 0]) and np.isfinite(xy[c, n, 1]):
                nok += 1
        if nok < 2:
            continue
        x0, x1, x2 = X[n, 0], X[n, 1], X[n, 2]
        for _ in range(iterations):
            H[:, :] = 0.0
            g[:] = 0.0
            for c in range(C):
                if not (mask[c, n] and np.isfinite(xy[c, n, 0]) and np.isfinite(xy[c, n, 1])):
                    continue
                p0 = P[c, 0, 0] * x0 + P[c, 0, 1] * x1 + P[c, 0, 2] * x2 + P[c, 0, 3]
                p1 = P[c, 1, 0] * x0 + P[c, 1, 1] * x1 + P[c, 1, 2] * x2 + P[c, 1, 3]
                z = P[c, 2, 0] * x0 + P[c, 2, 1] * x1 + P[c, 2, 2] * x2 + P[c, 2, 3]
                if abs(z) < 1e-9:
                    z = 1e-9
                u = p0 / z
                v = p1 / z
                ru = u - xy[c, n, 0]
                rv = v - xy[c, n, 1]
                for i in range(3):
                    ju_i = (P[c, 0, i] - u * P[c, 2, i]) / z
                    jv_i = (P[c, 1, i] - v * P[c, 2, i]) / z
                    g[i] += w2[c] * (ju_i * ru + jv_i * rv)
                    for j in range(3):
                        ju_j = (P[c, 0, j] - u * P[c, 2, j]) / z
                        jv_j = (P[c, 1, j] - v * P[c, 2, j]) / z
                        H[i, j] += w2[c] * (ju_i * ju_j + jv_i * jv_j)
            tr = H[0, 0] + H[1, 1] + H[2, 2]
            if not (tr > 0.0 and np.isfinite(tr)):
                break
            for i in range(3):
                H[i, i] += 1e-12 * tr
            # 3x3 solve by the adjugate (np.linalg.solve's LAPACK call costs more than this)
            a, b, c_, d, e, f = H[0, 0], H[0, 1], H[0, 2], H[1, 1], H[1, 2], H[2, 2]
            i00 = d * f - e * e
            i01 = c_ * e - b * f
            i02 = b * e - c_ * d
            det = a * i00 + b * i01 + c_ * i02
            if not (det != 0.0 and np.isfinite(det)):
                break
            i11 = a * f - c_ * c_
            i12 = b * c_ - a * e
            i22 = a * d - b * b
            dx0 = (i00 * g[0] + i01 * g[1] + i02 * g[2]) / det
            dx1 = (i01 * g[0] + i11 * g[1] + i12 * g[2]) / det
            dx2 = (i02 * g[0] + i12 * g[1] + i22 * g[2]) / det
            x0 -= dx0
            x1 -= dx1
            x2 -= dx2
            if max(abs(dx0), abs(dx1), abs(dx2)) < 1e-9:
                break
        X[n, 0] = x0
        X[n, 1] = x1
        X[n, 2] = x2
    return X


def warm_up() -> None:
    """Compile (or load from the cache) every kernel now, not on the first live frame."""
    P = np.zeros((2, 3, 4))
    P[:, 0, 0] = P[:, 1, 1] = P[:, 2, 2] = 1.0
    P[1, 0, 3] = -1.0
    P[:, 2, 3] = 5.0
    xy = np.zeros((2, 1, 2))
    m = np.ones((2, 1), bool)
    X = triangulate_nview_nb(P, xy, m)
    refine_nview_nb(P, xy, X, m, np.ones(2), 1)
    _undistort_rays(np.zeros((1, 2)), 1.0, 1.0, 0.0, 0.0, np.full(5, 0.01), np.eye(3), 2)
    two_ray_error_stats(np.zeros(3), np.eye(3), np.ones(3), np.eye(3)[::-1].copy())
    c3 = np.zeros((2, 3))
    D = np.ones((2, 1, 3)) / np.sqrt(3.0)
    check_geometry(c3, P, D, np.ones((1, 3)), m, 0.007)
    ghost_candidates(c3, D, m, np.ones((1, 3)), 0.0035, 0.01)
    lone_ray_distances(c3, np.zeros(1, np.int64), D[0], np.ones((1, 3)))
    match_dots_nb(np.zeros((1, 2)), np.ones(1, np.bool_), np.zeros((2, 2)), 1.5, 6.0, 2.0, 6.0,
                  True)
    drop_outliers_nb(P, xy, m, X, np.ones(2), 0.6)
    attach_choices(c3, np.zeros(1, np.int64), D[0], np.ones((1, 3)), m, 0.007, 0.01)
    track_step_nb(np.zeros(1, np.int64), np.zeros((1, 3, 2)), np.ones(1, np.int64),
                  np.zeros((2, 2)), 1, True, 1.5, 6.0, 2.0, 6.0, True)
    two_ray_error_matrix(np.zeros(3), np.eye(3), np.ones(3), np.eye(3))
    safe_pairs_nb(np.ones((2, 2)), 0.003, 0.01)
    residual_support(m, np.ones((2, 1)))
    triple_candidates(P, c3, np.zeros(1, np.int64), np.zeros((1, 2)), D[0], 0.01)
    any_pair_within(np.ones((2, 3)), 0.01)
    i1 = np.zeros(1, np.int64)
    build_candidates(2, i1, np.zeros(2, np.int64), np.arange(2), np.zeros(2, np.bool_), i1,
                     np.zeros((2, 2)), np.ones((2, 3)), P, np.full((1, 2), -1, np.int64),
                     np.zeros((1, 3)), 0)
    segments_conflict(i1, i1, i1, i1, np.ones(1, np.int64))
    z2 = [np.zeros(2, np.int64) for _ in range(5)]
    pxy, pd = np.zeros((16, 2)), np.zeros((16, 3))
    table_append(i1, 0, 0, np.zeros((1, 2)), np.zeros((1, 3)), *z2, pxy, pd, 0)
    table_compact(i1, *z2[2:], pxy, pd, pxy.copy(), pd.copy())
    rays_point(P, c3, np.arange(2), np.zeros((2, 2)), np.ones((2, 3)))
    predict_claims(np.ones((1, 1)), np.zeros(1, np.int64), np.full(1, -1, np.int64), 0.02, 0.04)
    attach_select(c3, P, np.zeros(1, np.int64), D[0], np.zeros((1, 2)), np.ones((1, 3)),
                  np.zeros((2, 1, 2)), np.ones((2, 1, 3)), m, 0.007, 0.01, 0.0035)


@njit(cache=True, inline="always", error_model="numpy")
def _ray_pair_dist(w0, w1, w2, a0, a1, a2, b0, b1, b2):
    """Distance between the rays ``o1 + s a`` and ``o2 + s b`` (``a``, ``b`` unit,
    ``w = o2 - o1``): ``|w . (a x b)| / |a x b|``, or for parallel rays the distance of
    ``o2`` from the first ray."""
    n0 = a1 * b2 - a2 * b1
    n1 = a2 * b0 - a0 * b2
    n2 = a0 * b1 - a1 * b0
    nn = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    if nn > 1e-12:
        return abs(w0 * n0 + w1 * n1 + w2 * n2) / nn
    p = w0 * a0 + w1 * a1 + w2 * a2
    q0, q1, q2 = w0 - p * a0, w1 - p * a1, w2 - p * a2
    return np.sqrt(q0 * q0 + q1 * q1 + q2 * q2)


@njit(cache=True, error_model="numpy")
def two_ray_error_stats(o1, d1, o2, d2):
    """(max, mean) over frames of half the distance between rays ``o1 + s d1[i]``, ``o2 + s d2[i]``.

    Kernel of :func:`reconstruct_node.triangulate.two_ray_error` (the reference)
    reduced over an overlap window: ``o1, o2 (3,)``, ``d1, d2 (n, 3)`` unit; ``n = 0``
    gives ``(inf, inf)``.
    """
    n = d1.shape[0]
    if n == 0:
        return np.inf, np.inf
    w0, w1, w2 = o2[0] - o1[0], o2[1] - o1[1], o2[2] - o1[2]
    emax = 0.0
    esum = 0.0
    for i in range(n):
        e = 0.5 * _ray_pair_dist(w0, w1, w2, d1[i, 0], d1[i, 1], d1[i, 2],
                                 d2[i, 0], d2[i, 1], d2[i, 2])
        if e > emax or e != e:
            emax = e
        esum += e
    return emax, esum / n


# -- the grouper's per-frame geometry ---------------------------------------------------------
@njit(cache=True, error_model="numpy")
def check_geometry(centers, Rt, D, xyz, mask, match_error_m):
    """Distances (C, P) of every candidate's rays to its point, and which exceed the limit.

    ``centers (C, 3)``, ``Rt (C, 3, 4)``, ``D (C, P, 3)`` unit rays (NaN where unseen),
    ``xyz (P, 3)``, ``mask (C, P)``.  ``dist`` is the point-ray distance, ``inf`` for a
    seen ray whose point is behind its camera; ``bad`` = seen and not within
    ``match_error_m`` (a NaN distance is bad).  Reference: :func:`check_geometry_ref`.
    """
    C, P = D.shape[0], D.shape[1]
    dist = np.empty((C, P))
    bad = np.zeros((C, P), np.bool_)
    for p in range(P):
        x0, x1, x2 = xyz[p, 0], xyz[p, 1], xyz[p, 2]
        # nan_to_num(xyz) for the depth test, as the reference
        z0 = x0 if x0 == x0 else 0.0
        z1 = x1 if x1 == x1 else 0.0
        z2 = x2 if x2 == x2 else 0.0
        for c in range(C):
            v0, v1, v2 = x0 - centers[c, 0], x1 - centers[c, 1], x2 - centers[c, 2]
            d0, d1, d2 = D[c, p, 0], D[c, p, 1], D[c, p, 2]
            s = v0 * d0 + v1 * d1 + v2 * d2
            q0, q1, q2 = v0 - s * d0, v1 - s * d1, v2 - s * d2
            e = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
            if mask[c, p]:
                depth = Rt[c, 2, 0] * z0 + Rt[c, 2, 1] * z1 + Rt[c, 2, 2] * z2 + Rt[c, 2, 3]
                if depth <= 0:
                    e = np.inf
                bad[c, p] = not (e <= match_error_m)
            dist[c, p] = e
    return dist, bad


def check_geometry_ref(centers, Rt, D, xyz, mask, match_error_m):
    """numpy reference of :func:`check_geometry` (the grouper's former inline code)."""
    from .triangulate import point_ray_distance

    dist = point_ray_distance(centers[:, None, :], D, xyz[None])  # (C, P)
    depth = np.einsum("cij,pj->cpi", Rt[:, :, :3], np.nan_to_num(xyz))[..., 2] \
        + Rt[:, None, 2, 3]
    dist = np.where(mask & (depth <= 0), np.inf, dist)
    bad = np.nan_to_num(np.where(mask, dist, 0.0), nan=np.inf) > match_error_m
    return dist, bad


@njit(cache=True, error_model="numpy")
def ghost_candidates(centers, D, mask, xyz, attach_m, ambiguity_m):
    """Two-view candidates (P,) bool whose one ray another candidate explains (Fig. B.4).

    For a candidate p seen by exactly two cameras and each of its cameras c: the
    candidates q with >= 2 views, not seen by c, whose point is within ``attach_m``
    of p's ray of c; exactly one such q farther than ``ambiguity_m`` from p marks p.
    Reference: :func:`ghost_candidates_ref`.
    """
    C, P = mask.shape[0], mask.shape[1]
    n = np.zeros(P, np.int64)
    for p in range(P):
        for c in range(C):
            if mask[c, p]:
                n[p] += 1
    out = np.zeros(P, np.bool_)
    for p in range(P):
        if n[p] != 2:
            continue
        for c in range(C):
            if not mask[c, p]:
                continue
            hits = 0
            h = -1
            for q in range(P):
                if q == p or mask[c, q] or n[q] < 2:
                    continue
                v0 = xyz[q, 0] - centers[c, 0]
                v1 = xyz[q, 1] - centers[c, 1]
                v2 = xyz[q, 2] - centers[c, 2]
                d0, d1, d2 = D[c, p, 0], D[c, p, 1], D[c, p, 2]
                s = v0 * d0 + v1 * d1 + v2 * d2
                q0, q1, q2 = v0 - s * d0, v1 - s * d1, v2 - s * d2
                e = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
                if e < attach_m:
                    hits += 1
                    h = q
            if hits == 1:
                w0 = xyz[h, 0] - xyz[p, 0]
                w1 = xyz[h, 1] - xyz[p, 1]
                w2 = xyz[h, 2] - xyz[p, 2]
                if np.sqrt(w0 * w0 + w1 * w1 + w2 * w2) > ambiguity_m:
                    out[p] = True
                    break
    return out


def ghost_candidates_ref(centers, D, mask, xyz, attach_m, ambiguity_m):
    """numpy reference of :func:`ghost_candidates` (the grouper's former inline loop)."""
    from .triangulate import point_ray_distance

    n = mask.sum(axis=0)
    out = np.zeros(mask.shape[1], bool)
    for p in np.flatnonzero(n == 2):
        for c in np.flatnonzero(mask[:, p]):
            d = point_ray_distance(centers[c], D[c, p], xyz)  # (P,)
            others = (~mask[c]) & (n >= 2)
            others[p] = False
            hit = np.flatnonzero(others & (np.nan_to_num(d, nan=np.inf) < attach_m))
            if len(hit) == 1 and np.linalg.norm(xyz[hit[0]] - xyz[p]) > ambiguity_m:
                out[p] = True
                break
    return out


@njit(cache=True, error_model="numpy")
def lone_ray_distances(centers, cams, D, X):
    """Distances (L, Q) of points ``X (Q, 3)`` to the rays ``D (L, 3)`` of cameras ``cams (L,)``,
    NaN given as ``inf`` (``nan_to_num(point_ray_distance(...), nan=inf)`` of the reference
    :func:`lone_ray_distances_ref`, up to ``inf`` for ``inf``)."""
    L, Q = D.shape[0], X.shape[0]
    out = np.empty((L, Q))
    for i in range(L):
        c = cams[i]
        d0, d1, d2 = D[i, 0], D[i, 1], D[i, 2]
        for q in range(Q):
            v0, v1, v2 = X[q, 0] - centers[c, 0], X[q, 1] - centers[c, 1], X[q, 2] - centers[c, 2]
            s = v0 * d0 + v1 * d1 + v2 * d2
            q0, q1, q2 = v0 - s * d0, v1 - s * d1, v2 - s * d2
            e = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
            out[i, q] = e if e == e else np.inf
    return out


def lone_ray_distances_ref(centers, cams, D, X):
    from .triangulate import point_ray_distance

    d = point_ray_distance(centers[cams][:, None, :], D[:, None, :], X[None, :, :])
    return np.where(np.isnan(d), np.inf, d)


@njit(cache=True, error_model="numpy")
def match_dots_nb(pred_px, has_vel, uv_px, near_px, near_pos_px, second_px, second_pos_px,
                  slow):
    """Kernel of :func:`reconstruct_node.segments.match_dots` (the reference) for finite dots:
    which dot continues each segment (nearest / second-nearest rules, unique claims), -1 none."""
    S, N = pred_px.shape[0], uv_px.shape[0]
    out = np.full(S, -1, np.int64)
    if S == 0 or N == 0:
        return out
    j = np.empty(S, np.int64)
    ok = np.zeros(S, np.bool_)
    for s in range(S):
        d1 = np.inf
        d2 = np.inf
        jj = 0
        for n in range(N):
            dx = pred_px[s, 0] - uv_px[n, 0]
            dy = pred_px[s, 1] - uv_px[n, 1]
            d = np.sqrt(dx * dx + dy * dy)
            if d < d1:
                d2 = d1
                d1 = d
                jj = n
            elif d < d2:
                d2 = d
        j[s] = jj
        if has_vel[s]:
            good = d1 < near_px and d2 > second_px
        else:
            good = d1 < near_pos_px and d2 > second_pos_px
            if slow and d1 < near_px and d2 > 2 * second_px:
                good = True
        ok[s] = good
    claims = np.zeros(N, np.int64)
    for s in range(S):
        if ok[s]:
            claims[j[s]] += 1
    for s in range(S):
        if ok[s] and claims[j[s]] == 1:
            out[s] = j[s]
    return out


# -- the grouper's candidate solve: B.28, Gauss-Newton, one disagreeing ray left out -----------
@njit(cache=True, error_model="numpy")
def _reproj_px(P, xy, X, f, c, n):
    """Reprojection error (undistorted pixels) of point ``X (3,)`` in camera c, observation n."""
    p0 = P[c, 0, 0] * X[0] + P[c, 0, 1] * X[1] + P[c, 0, 2] * X[2] + P[c, 0, 3]
    p1 = P[c, 1, 0] * X[0] + P[c, 1, 1] * X[1] + P[c, 1, 2] * X[2] + P[c, 1, 3]
    p2 = P[c, 2, 0] * X[0] + P[c, 2, 1] * X[1] + P[c, 2, 2] * X[2] + P[c, 2, 3]
    du = p0 / p2 - xy[c, n, 0]
    dv = p1 / p2 - xy[c, n, 1]
    return np.sqrt(du * du + dv * dv) * f[c]


@njit(cache=True, error_model="numpy")
def drop_outliers_nb(P, xy, mask, X, f, outlier_px):
    """Kernel of the grouper's outlier rule (reference :func:`drop_outliers_ref`).

    For every point with >= 3 rays whose worst reprojection error exceeds half of
    ``outlier_px``: leave that ray out (B.28 + Gauss-Newton on the others); when the
    left-out ray is then off by more than ``outlier_px`` and 5 times the RMS of the
    others, the point without it replaces ``X``.  Returns ``(X', n_replaced)``.
    ``mask (C, N)`` are the rays used, ``f (C,)`` pixels per normalized unit.
    """
    C, N = xy.shape[0], xy.shape[1]
    out = X.copy()
    w2 = f * f
    m2 = np.zeros((C, 1), np.bool_)
    xy1 = np.empty((C, 1, 2))
    nbad = 0
    for n in range(N):
        k = 0
        for c in range(C):
            if mask[c, n]:
                k += 1
        if k < 3:
            continue
        emax = -np.inf
        worst = -1
        best_nn = -1.0  # nanargmax(nan_to_num(e, nan=-1)): NaN counts as -1
        for c in range(C):
            if not mask[c, n]:
                continue
            e = _reproj_px(P, xy, X[n], f, c, n)
            if e == e and e > emax:
                emax = e
            v = e if e == e else -1.0
            if worst < 0 or v > best_nn:
                best_nn = v
                worst = c
        if not emax > 0.5 * outlier_px:
            continue
        for c in range(C):
            m2[c, 0] = mask[c, n] and c != worst
            xy1[c, 0, 0] = xy[c, n, 0]
            xy1[c, 0, 1] = xy[c, n, 1]
        ok = np.empty((C, 1), np.bool_)
        for c in range(C):
            ok[c, 0] = m2[c, 0] and np.isfinite(xy1[c, 0, 0]) and np.isfinite(xy1[c, 0, 1])
        Xo = triangulate_nview_nb(P, xy1, ok)
        Xo = refine_nview_nb(P, xy1, Xo, m2, w2, 3)
        e_out = _reproj_px(P, xy1, Xo[0], f, worst, 0)
        s = 0.0
        cnt = 0
        for c in range(C):
            if m2[c, 0]:
                eo = _reproj_px(P, xy1, Xo[0], f, c, 0)
                if eo == eo:
                    s += eo * eo
                    cnt += 1
        rest = np.sqrt(s / cnt) if cnt > 0 else np.nan
        if e_out > outlier_px and e_out > 5 * rest:
            out[n, 0] = Xo[0, 0]
            out[n, 1] = Xo[0, 1]
            out[n, 2] = Xo[0, 2]
            nbad += 1
    return out, nbad


def gather_candidates_ref(C, P, cs, ps, ix, xy_all, d_all):
    """The grouper's candidate arrays (numpy; the former fancy assignment, part of
    :func:`build_candidates_ref`): ``X (C, P, 2)``, ``D (C, P, 3)`` (NaN where unseen), ``mask
    (C, P)`` (finite ``X``), ``held (C, P)`` (a member of that camera), member k being camera
    ``cs[k]`` of candidate ``ps[k]``, dot row ``ix[k]`` of ``xy_all (N, 2)`` / ``d_all (N, 3)``."""
    X = np.full((C, P, 2), np.nan)
    D = np.full((C, P, 3), np.nan)
    held = np.zeros((C, P), bool)
    if len(ix):
        X[cs, ps] = xy_all[ix]
        D[cs, ps] = d_all[ix]
        held[cs, ps] = True
    return X, D, np.isfinite(X[..., 0]), held


@njit(cache=True, inline="always")
def _two_nearest(d, i, n):
    """The smallest and second smallest of ``d[i, :n]`` and the first column of the smallest
    (0 when none is finite)."""
    d1 = np.inf
    d2 = np.inf
    b = 0
    for p in range(n):
        v = d[i, p]
        if v < d1:
            d2 = d1
            d1 = v
            b = p
        elif v < d2:
            d2 = v
    return d1, d2, b


@njit(cache=True, error_model="numpy")
def attach_choices(centers, cams, D, xyz, held, match_error_m, ambiguity_m):
    """Which lone rays may join which candidate (the grouper's attach step, before its
    geometric and overlap tests); reference :func:`attach_choices_ref`.

    ``cams (L,)``, ``D (L, 3)`` the lone rays, ``xyz (P, 3)`` the candidates (P >= 1),
    ``held (C, P)`` whether a candidate already holds a ray of a camera (it cannot take
    another).  Returns ``ok (L,)``, ``best (L,)`` (nearest candidate) and the distances
    ``d (L, P)`` (``inf`` where held or NaN): ok when the nearest is within
    ``match_error_m``, the second farther than ``ambiguity_m``, and no other lone ray of
    that camera passes within ``ambiguity_m`` of the nearest.
    """
    L, P = D.shape[0], xyz.shape[0]
    d = lone_ray_distances(centers, cams, D, xyz)
    for i in range(L):
        for p in range(P):
            if held[cams[i], p]:
                d[i, p] = np.inf
    best = np.zeros(L, np.int64)
    ok = np.zeros(L, np.bool_)
    for i in range(L):
        d1, d2, b = _two_nearest(d, i, P)
        best[i] = b
        ok[i] = d1 < match_error_m and d2 > ambiguity_m
    out = ok.copy()
    for i in range(L):
        if not ok[i]:
            continue
        n = 0
        for k in range(L):
            if cams[k] == cams[i] and d[k, best[i]] < ambiguity_m:
                n += 1
        if n > 1:
            out[i] = False
    return out, best, d


def attach_choices_ref(centers, cams, D, xyz, held, match_error_m, ambiguity_m):
    """numpy reference of :func:`attach_choices` (the grouper's former inline code)."""
    d = lone_ray_distances_ref(centers, cams, D, xyz)
    d[held[cams]] = np.inf
    if d.shape[1] >= 2:
        part = np.partition(d, 1, axis=1)
        d1, d2 = part[:, 0], part[:, 1]
    else:
        d1, d2 = d[:, 0], np.full(len(cams), np.inf)
    best = d.argmin(axis=1)
    ok = (d1 < match_error_m) & (d2 > ambiguity_m)
    for i in np.flatnonzero(ok):
        same = (cams == cams[i]) & (d[:, best[i]] < ambiguity_m)
        if same.sum() > 1:
            ok[i] = False
    return ok, best, d


@njit(cache=True, error_model="numpy")
def track_step_nb(sid, hist, n, uv, next_id, accel, near_px, near_pos_px, second_px,
                  second_pos_px, slow):
    """One frame of :class:`reconstruct_node.segments.SegmentTracker` for finite dots.

    ``sid (S,)``, ``hist (S, 3, 2)`` (last three positions, newest first), ``n (S,)`` (dots so
    far, capped at 3) are the live segments, ``uv (N, 2)`` the new dots, ``next_id`` the first
    free segment id.  Prediction (constant acceleration with ``accel`` for >= 3 dots, velocity
    for 2, position for 1), :func:`match_dots_nb`, ids and the new state in dot order.
    Returns ``(ids (N,), ended (S,) bool, hist' (N, 3, 2), n' (N,), new ids used)``.
    Reference: ``SegmentTracker.step_ref``.
    """
    S, N = hist.shape[0], uv.shape[0]
    pred = np.empty((S, 2))
    has_vel = np.zeros(S, np.bool_)
    for s in range(S):
        for j in range(2):
            h0, h1, h2 = hist[s, 0, j], hist[s, 1, j], hist[s, 2, j]
            if accel and n[s] >= 3:
                pred[s, j] = 3 * h0 - 3 * h1 + h2
            elif n[s] >= 2:
                pred[s, j] = 2 * h0 - h1
            else:
                pred[s, j] = h0
        has_vel[s] = n[s] >= 2
    m = match_dots_nb(pred, has_vel, uv, near_px, near_pos_px, second_px, second_pos_px, slow)
    out = np.full(N, -1, np.int64)
    ended = np.zeros(S, np.bool_)
    hist2 = np.zeros((N, 3, 2))
    n2 = np.ones(N, np.int64)
    for s in range(S):
        if m[s] >= 0:
            k = m[s]
            out[k] = sid[s]
            hist2[k, 1, 0] = hist[s, 0, 0]
            hist2[k, 1, 1] = hist[s, 0, 1]
            hist2[k, 2, 0] = hist[s, 1, 0]
            hist2[k, 2, 1] = hist[s, 1, 1]
            n2[k] = min(n[s] + 1, 3)
        else:
            ended[s] = True
    used = 0
    for k in range(N):
        if out[k] < 0:
            out[k] = next_id + used
            used += 1
        hist2[k, 0, 0] = uv[k, 0]
        hist2[k, 0, 1] = uv[k, 1]
    return out, ended, hist2, n2, used


@njit(cache=True, error_model="numpy")
def two_ray_error_matrix(o1, d1, o2, d2):
    """Half the distance (A, B) between rays ``o1 + s d1[a]`` and ``o2 + s d2[b]``
    (``d1 (A, 3)``, ``d2 (B, 3)`` unit): kernel of
    ``triangulate.two_ray_error(o1, d1[:, None], o2, d2[None])`` (the reference), the same
    arithmetic as :func:`two_ray_error_stats`."""
    A, B = d1.shape[0], d2.shape[0]
    out = np.empty((A, B))
    w0, w1, w2 = o2[0] - o1[0], o2[1] - o1[1], o2[2] - o1[2]
    for i in range(A):
        a0, a1, a2 = d1[i, 0], d1[i, 1], d1[i, 2]
        for j in range(B):
            out[i, j] = 0.5 * _ray_pair_dist(w0, w1, w2, a0, a1, a2, d2[j, 0], d2[j, 1],
                                             d2[j, 2])
    return out


@njit(cache=True, error_model="numpy")
def safe_pairs_nb(M, accept_m, ambiguity_m):
    """Rows/columns ``(K, 2)`` of the error matrix ``M (A, B)`` whose row minimum (first
    index) is below ``accept_m`` while every other entry of its row and column is above
    ``ambiguity_m`` (the thesis's safe selection; NaN as numpy's ``argmin``/``min`` treat it).
    Reference: ``Grouper._safe_pairs_ref``."""
    A, B = M.shape[0], M.shape[1]
    out = np.empty((A, 2), np.int64)
    k = 0
    for i in range(A):
        j = 0
        has_nan = False
        for b in range(B):
            v = M[i, b]
            if v != v:
                has_nan = True
                j = b
                break
            if v < M[i, j]:
                j = b
        if has_nan or not M[i, j] < accept_m:
            continue  # argmin is the first NaN: never below accept_m
        row_bad = False
        for b in range(B):
            if b != j and M[i, b] <= ambiguity_m:
                row_bad = True
        col_nan = False
        col_bad = False
        for a in range(A):
            if a != i:
                v = M[a, j]
                if v != v:
                    col_nan = True
                elif v <= ambiguity_m:
                    col_bad = True
        if row_bad or (col_bad and not col_nan):
            continue
        out[k, 0] = i
        out[k, 1] = j
        k += 1
    return out[:k]


@njit(cache=True, error_model="numpy")
def residual_support(mask, dist):
    """RMS ray distance ``(P,)`` over the rays ``mask (C, P)`` of ``dist (C, P)`` (NaN ones left
    out, NaN with none) and the camera bitmask ``(P,)``; reference :func:`residual_support_ref`
    (``nanmean`` / bit sum, the grouper's former inline code)."""
    C, P = mask.shape[0], mask.shape[1]
    res = np.empty(P)
    sup = np.zeros(P, np.int64)
    for p in range(P):
        s = 0.0
        n = 0
        for c in range(C):
            if mask[c, p]:
                sup[p] += 1 << c
                v = dist[c, p] * dist[c, p]
                if v == v:
                    s += v
                    n += 1
        res[p] = np.sqrt(s / n) if n > 0 else np.nan
    return res, sup


def residual_support_ref(mask, dist):
    """numpy reference of :func:`residual_support`."""
    C = mask.shape[0]
    with np.errstate(invalid="ignore"):
        res = np.sqrt(np.nanmean(np.where(mask, dist, np.nan) ** 2, axis=0))
    return res, (mask * (1 << np.arange(C))[:, None]).sum(axis=0).astype(np.int64)


@njit(cache=True, error_model="numpy")
def _ray_dist(centers, c, d0, d1, d2, X):
    v0, v1, v2 = X[0] - centers[c, 0], X[1] - centers[c, 1], X[2] - centers[c, 2]
    s = v0 * d0 + v1 * d1 + v2 * d2
    q0, q1, q2 = v0 - s * d0, v1 - s * d1, v2 - s * d2
    return np.sqrt(q0 * q0 + q1 * q1 + q2 * q2)


@njit(cache=True, error_model="numpy")
def _two_ray(centers, ca, da, cb, db):
    w0, w1, w2 = (centers[cb, 0] - centers[ca, 0], centers[cb, 1] - centers[ca, 1],
                  centers[cb, 2] - centers[ca, 2])
    a0, a1, a2 = da[0], da[1], da[2]
    b0, b1, b2 = db[0], db[1], db[2]
    n0 = a1 * b2 - a2 * b1
    n1 = a2 * b0 - a0 * b2
    n2 = a0 * b1 - a1 * b0
    nn = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    if nn > 1e-12:
        e = abs(w0 * n0 + w1 * n1 + w2 * n2) / nn
    else:
        p = w0 * a0 + w1 * a1 + w2 * a2
        q0, q1, q2 = w0 - p * a0, w1 - p * a1, w2 - p * a2
        e = np.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
    return 0.5 * e


@njit(cache=True, error_model="numpy")
def triple_candidates(Rt, centers, cam, xy, D, ambiguity_m):
    """Lone dots of three cameras whose rays meet (the grouper's triples step, before its
    uniqueness rules); reference ``Grouper._triple_candidates_ref``.

    ``cam (L,)`` (grouped by camera, cameras ascending), ``xy (L, 2)``, ``D (L, 3)``.  For every
    three cameras ``ca < cb < cc``, every pair (i of ca, j of cb) whose two-ray error is below
    ``ambiguity_m`` and every k of cc: the B.28 point of the three rays, kept when it lies in
    front of the three cameras and within ``ambiguity_m`` of every ray.  Returns the dot
    indices ``(K, 3)`` and the largest ray distance ``(K,)``, in that loop order.
    """
    L = cam.shape[0]
    C = Rt.shape[0]
    # a point within ambiguity_m of all three rays has every two of them within twice that
    # (half-distance: two-ray error within it): the others are not triangulated (slack for
    # rounding)
    lim = ambiguity_m * (1 + 1e-6) + 1e-12
    cap = 16
    idx = np.empty((cap, 3), np.int64)
    dms = np.empty(cap)
    K = 0
    xy1 = np.full((C, 1, 2), np.nan)
    ok = np.zeros((C, 1), np.bool_)
    for ca in range(C):
        for cb in range(ca + 1, C):
            for cc in range(cb + 1, C):
                for i in range(L):
                    if cam[i] != ca:
                        continue
                    for j in range(L):
                        if cam[j] != cb:
                            continue
                        if not _two_ray(centers, ca, D[i], cb, D[j]) < ambiguity_m:
                            continue
                        for k in range(L):
                            if cam[k] != cc:
                                continue
                            if _two_ray(centers, ca, D[i], cc, D[k]) >= lim \
                                    or _two_ray(centers, cb, D[j], cc, D[k]) >= lim:
                                continue
                            xy1[:, :, :] = np.nan
                            ok[:, :] = False
                            for m, c in ((i, ca), (j, cb), (k, cc)):
                                xy1[c, 0, 0] = xy[m, 0]
                                xy1[c, 0, 1] = xy[m, 1]
                                ok[c, 0] = np.isfinite(xy[m, 0]) and np.isfinite(xy[m, 1])
                            X = triangulate_nview_nb(Rt, xy1, ok)[0]
                            dm = np.nan
                            front = True
                            for m, c in ((i, ca), (j, cb), (k, cc)):
                                e = _ray_dist(centers, c, D[m, 0], D[m, 1], D[m, 2], X)
                                if e == e and not (e <= dm):
                                    dm = e
                                depth = Rt[c, 2, 0] * X[0] + Rt[c, 2, 1] * X[1] \
                                    + Rt[c, 2, 2] * X[2] + Rt[c, 2, 3]
                                if not depth > 0:
                                    front = False
                            if not (front and dm < ambiguity_m):
                                continue
                            if K == cap:
                                cap *= 2
                                idx2 = np.empty((cap, 3), np.int64)
                                idx2[:K] = idx[:K]
                                idx = idx2
                                dms2 = np.empty(cap)
                                dms2[:K] = dms[:K]
                                dms = dms2
                            idx[K, 0] = i
                            idx[K, 1] = j
                            idx[K, 2] = k
                            dms[K] = dm
                            K += 1
    return idx[:K], dms[:K]


def triple_candidates_ref(Rt, centers, cam, xy, D, ambiguity_m):
    """numpy reference of :func:`triple_candidates` (the grouper's former inline loop: every
    triple of a close pair and a third camera's dot triangulated)."""
    import itertools

    from .triangulate import point_ray_distance, triangulate_nview, two_ray_error

    C = Rt.shape[0]
    cams = sorted(set(cam.tolist()))
    idx, dms = [], []
    for ca, cb, cc in itertools.combinations(cams, 3):
        A, B, Cc = (np.flatnonzero(cam == c) for c in (ca, cb, cc))
        e = two_ray_error(centers[ca], D[A][:, None], centers[cb], D[B][None])
        ij = np.argwhere(e < ambiguity_m)
        if not len(ij):
            continue
        nc = len(Cc)
        n = len(ij) * nc
        xy_ = np.full((C, n, 2), np.nan)
        dv = np.full((C, n, 3), np.nan)
        xy_[ca] = np.repeat(xy[A[ij[:, 0]]], nc, axis=0)
        xy_[cb] = np.repeat(xy[B[ij[:, 1]]], nc, axis=0)
        xy_[cc] = np.tile(xy[Cc], (len(ij), 1))
        dv[ca] = np.repeat(D[A[ij[:, 0]]], nc, axis=0)
        dv[cb] = np.repeat(D[B[ij[:, 1]]], nc, axis=0)
        dv[cc] = np.tile(D[Cc], (len(ij), 1))
        X = triangulate_nview(Rt, xy_)
        with np.errstate(invalid="ignore"):
            dm = np.nanmax(point_ray_distance(centers[:, None, :], dv, X[None]), axis=0)
            depth = np.einsum("cj,nj->cn", Rt[[ca, cb, cc], 2, :3], X) \
                + Rt[[ca, cb, cc], 2, 3][:, None]
            front = (depth > 0).all(axis=0)
            for m in np.flatnonzero(front & (dm < ambiguity_m)):
                i, j = ij[m // nc]
                idx.append((A[i], B[j], Cc[m % nc]))
                dms.append(dm[m])
    return np.array(idx, np.int64).reshape(-1, 3), np.array(dms, float)


@njit(cache=True, error_model="numpy")
def any_pair_within(xyz, lim):
    """Whether two of the points ``xyz (P, 3)`` are closer than ``lim`` (NaN never is):
    the gate of the grouper's duplicate merge, whose numpy code runs only then."""
    P = xyz.shape[0]
    for i in range(P):
        for j in range(i + 1, P):
            d0 = xyz[i, 0] - xyz[j, 0]
            d1 = xyz[i, 1] - xyz[j, 1]
            d2 = xyz[i, 2] - xyz[j, 2]
            if np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) < lim:
                return True
    return False


@njit(cache=True, error_model="numpy")
def build_candidates(C, tids, row_tid, row_cam, started_row, pred_tids, xy_all, d_all, Rt,
                     ckeys, cX, nc):
    """The grouper's candidates of one check, with their unrefined B.28 points.

    ``tids (P,)``: the candidates' threads; ``row_tid (N,)`` / ``row_cam (N,)``: thread and
    camera of every dot row of the frame (``xy_all (N, 2)``, ``d_all (N, 3)``);
    ``started_row (N,)``: the dot's segment started lately; ``pred_tids``: threads with a
    jump prediction.  The triangulation cache of the frame is ``ckeys[:nc]`` (the dot row of
    each camera of a triangulated candidate, -1 where none) and ``cX[:nc]`` its points: a
    candidate with the same rows is not triangulated again, the others are (eq. B.28 per
    point, :func:`triangulate_nview_nb`'s arithmetic) and appended (capacity: ``nc + P``).
    Returns ``X (C, P, 2)``, ``D (C, P, 3)``, ``mask``, ``held`` (as
    :func:`gather_candidates_ref`), ``recent`` (candidates in ``pred_tids`` holding a lately
    started segment, ascending), ``X0 (P, 3)`` and the new ``nc``.  Reference:
    :func:`build_candidates_ref`."""
    P = tids.shape[0]
    N = row_tid.shape[0]
    X = np.full((C, P, 2), np.nan)
    D = np.full((C, P, 3), np.nan)
    held = np.zeros((C, P), np.bool_)
    rows = np.full((P, C), -1, np.int64)
    is_recent = np.zeros(P, np.bool_)
    for p in range(P):
        u = tids[p]
        started = False
        for i in range(N):
            if row_tid[i] != u:
                continue
            c = row_cam[i]
            rows[p, c] = i
            held[c, p] = True
            X[c, p, 0] = xy_all[i, 0]
            X[c, p, 1] = xy_all[i, 1]
            D[c, p, 0] = d_all[i, 0]
            D[c, p, 1] = d_all[i, 1]
            D[c, p, 2] = d_all[i, 2]
            if started_row[i]:
                started = True
        if started:
            for q in range(pred_tids.shape[0]):
                if pred_tids[q] == u:
                    is_recent[p] = True
                    break
    mask = np.zeros((C, P), np.bool_)
    for c in range(C):
        for p in range(P):
            mask[c, p] = np.isfinite(X[c, p, 0])
    X0 = np.empty((P, 3))
    A = np.zeros((4, 4))
    zero = np.zeros(3)
    n0 = nc
    for p in range(P):
        hit = -1
        for k in range(n0):
            same = True
            for c in range(C):
                if ckeys[k, c] != rows[p, c]:
                    same = False
                    break
            if same:
                hit = k
                break
        if hit >= 0:
            for j in range(3):
                X0[p, j] = cX[hit, j]
            continue
        out0, out1, out2 = _tri_point(Rt, X, mask, p, A, zero)
        X0[p, 0] = out0
        X0[p, 1] = out1
        X0[p, 2] = out2
        for c in range(C):
            ckeys[nc, c] = rows[p, c]
        cX[nc, 0] = out0
        cX[nc, 1] = out1
        cX[nc, 2] = out2
        nc += 1
    recent = np.flatnonzero(is_recent)
    return X, D, mask, held, recent, X0, nc


def build_candidates_ref(C, tids, row_tid, row_cam, started_row, pred_tids, xy_all, d_all, Rt,
                         ckeys, cX, nc):
    """numpy reference of :func:`build_candidates` (the grouper's former per-thread loop:
    :func:`gather_candidates_ref`, a dict cache by dot rows, :func:`triangulate_nview_nb` of
    the misses)."""
    tids = [int(u) for u in tids]
    row_tid = np.asarray(row_tid)
    pset = set(int(u) for u in pred_tids)
    cs, ps, ix, recent, keys = [], [], [], [], []
    for p, u in enumerate(tids):
        rows = np.flatnonzero(row_tid == u)
        cs += [int(row_cam[i]) for i in rows]
        ps += [p] * len(rows)
        ix += rows.tolist()
        key = np.full(C, -1, np.int64)
        key[np.asarray(row_cam)[rows]] = rows
        keys.append(tuple(key.tolist()))
        if u in pset and np.asarray(started_row)[rows].any():
            recent.append(p)
    X, D, mask, held = gather_candidates_ref(C, len(tids), np.array(cs, np.int64),
                                             np.array(ps, np.int64), np.array(ix, np.int64),
                                             xy_all, d_all)
    cache = {tuple(ckeys[k].tolist()): cX[k] for k in range(nc)}
    X0 = np.empty((len(tids), 3))
    miss = []
    for p, k in enumerate(keys):
        v = cache.get(k)
        if v is None:
            miss.append(p)
        else:
            X0[p] = v
    if miss:
        ok = np.isfinite(X[:, miss]).all(axis=2) & mask[:, miss]
        Xm = triangulate_nview_nb(Rt, np.ascontiguousarray(X[:, miss]), np.ascontiguousarray(ok))
        X0[miss] = Xm
        for j, p in enumerate(miss):
            ckeys[nc] = keys[p]
            cX[nc] = Xm[j]
            nc += 1
    return X, D, mask, held, np.array(recent, np.int64), X0, nc


@njit(cache=True, error_model="numpy")
def segments_conflict(A, B, cam, t0, n):
    """Whether a segment of ``A`` and one of ``B`` (segment ids) of one camera overlap in time;
    ``cam``, ``t0``, ``n``: camera, first frame and dot count of every segment id (the
    grouper's thread-conflict test).  Reference: :func:`segments_conflict_ref`."""
    for i in range(A.shape[0]):
        sa = A[i]
        ca = cam[sa]
        a = t0[sa]
        b = a + n[sa] - 1
        for j in range(B.shape[0]):
            sb = B[j]
            if cam[sb] != ca:
                continue
            a0 = t0[sb]
            b0 = a0 + n[sb] - 1
            if a0 <= b and a <= b0:
                return True
    return False


def segments_conflict_ref(A, B, cam, t0, n):
    """Plain-Python reference of :func:`segments_conflict` (the grouper's former loop)."""
    by_cam: dict = {}
    for s in A:
        a = int(t0[s])
        by_cam.setdefault(int(cam[s]), []).append((a, a + int(n[s]) - 1))
    for s in B:
        iv = by_cam.get(int(cam[s]))
        if iv:
            a0 = int(t0[s])
            b0 = a0 + int(n[s]) - 1
            for a, b in iv:
                if a0 <= b and a <= b0:
                    return True
    return False


@njit(cache=True, error_model="numpy")
def attach_select(centers, Rt, cams, Dl, xyl, xyz, X, D, held, match_error_m, ambiguity_m,
                  attach_m):
    """The grouper's attach choice with its geometric test: :func:`attach_choices`, then, for
    each lone ray ``i`` it allows, the candidate ``best[i]``'s dots (``X (C, P, 2)``,
    ``D (C, P, 3)`` of the last check) with the lone dot ``xyl[i]`` / ``Dl[i]`` of camera
    ``cams[i]`` added are triangulated (eq. B.28) and every ray must pass within
    ``attach_m`` of the point (NaN distances ignored, as ``nanmax``).  Returns ``ok (L,)``,
    ``best (L,)``.  Reference: :func:`attach_select_ref`."""
    ok, best, _ = attach_choices(centers, cams, Dl, xyz, held, match_error_m, ambiguity_m)
    C = X.shape[0]
    xy1 = np.empty((C, 1, 2))
    d1 = np.empty((C, 3))
    m1 = np.zeros((C, 1), np.bool_)
    A = np.zeros((4, 4))
    zero = np.zeros(3)
    for i in range(ok.shape[0]):
        if not ok[i]:
            continue
        p = best[i]
        for c in range(C):
            xy1[c, 0, 0] = X[c, p, 0]
            xy1[c, 0, 1] = X[c, p, 1]
            for j in range(3):
                d1[c, j] = D[c, p, j]
        c = cams[i]
        xy1[c, 0, 0] = xyl[i, 0]
        xy1[c, 0, 1] = xyl[i, 1]
        for j in range(3):
            d1[c, j] = Dl[i, j]
        for c in range(C):
            m1[c, 0] = np.isfinite(xy1[c, 0, 0]) and np.isfinite(xy1[c, 0, 1])
        Xc = _tri_point(Rt, xy1, m1, 0, A, zero)  # (x, y, z)
        seen = False
        good = True
        for c in range(C):
            e = _ray_dist(centers, c, d1[c, 0], d1[c, 1], d1[c, 2], Xc)
            if e != e:
                continue
            seen = True
            if not e < attach_m:
                good = False
        ok[i] = seen and good
    return ok, best


def attach_select_ref(centers, Rt, cams, Dl, xyl, xyz, X, D, held, match_error_m, ambiguity_m,
                      attach_m):
    """numpy reference of :func:`attach_select` (the grouper's former inline code)."""
    import warnings

    from .triangulate import point_ray_distance

    ok, best, _ = attach_choices_ref(centers, cams, Dl, xyz, held, match_error_m, ambiguity_m)
    ok = np.array(ok, bool)
    cand = np.flatnonzero(ok)
    if len(cand) == 0:
        return ok, np.asarray(best, np.int64)
    xy_ = X[:, best[cand]].copy()
    dd = D[:, best[cand]].copy()
    xy_[cams[cand], np.arange(len(cand))] = xyl[cand]
    dd[cams[cand], np.arange(len(cand))] = Dl[cand]
    Xc = triangulate_nview_nb(Rt, xy_, np.isfinite(xy_).all(axis=2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        dm = np.nanmax(point_ray_distance(centers[:, None, :], dd, Xc[None]), axis=0)
    ok[cand[~(dm < attach_m)]] = False
    return ok, np.asarray(best, np.int64)


@njit(cache=True, error_model="numpy")
def predict_claims(d, cams, own_col, predict_m, amb):
    """Which predicted thread (column of ``d (L, Q)``, the lone rays' distances to the
    predicted points, ``inf`` for NaN) each lone ray claims, -1 for none: its own thread's
    column when that is predicted (``own_col``, else -1), otherwise the nearest column when
    it is within ``predict_m``, the second nearest is not within ``amb`` and no other lone
    ray of that camera is within ``amb`` of it.  Reference: :func:`predict_claims_ref`."""
    L, Q = d.shape[0], d.shape[1]
    out = np.full(L, -1, np.int64)
    for i in range(L):
        if own_col[i] >= 0:
            out[i] = own_col[i]
            continue
        if Q == 0:
            continue
        d1, d2, q = _two_nearest(d, i, Q)
        if not d1 < predict_m:
            continue
        if Q > 1 and d2 < amb:
            continue
        n = 0
        for k in range(L):
            if cams[k] == cams[i] and d[k, q] < amb:
                n += 1
        if n > 1:
            continue
        out[i] = q
    return out


def predict_claims_ref(d, cams, own_col, predict_m, amb):
    """numpy reference of :func:`predict_claims` (the grouper's former per-dot loop)."""
    out = np.full(len(cams), -1, np.int64)
    for i in range(len(cams)):
        if own_col[i] >= 0:
            out[i] = own_col[i]
            continue
        row = d[i]
        if row.size == 0:
            continue
        q = int(np.argmin(row))
        if not row[q] < predict_m:
            continue
        if np.partition(row, 1)[1] < amb if row.size > 1 else False:
            continue
        if ((cams == cams[i]) & (d[:, q] < amb)).sum() > 1:
            continue
        out[i] = q
    return out


TABLE_BLOCK = 8  # rows a new segment's block of the table's pool holds before it moves


@njit(cache=True, inline="always")
def _copy_rows(src_xy, src_d, o, dst_xy, dst_d, top, n):
    """Rows o..o+n-1 of a table pool (xy, dirs) to rows top..top+n-1 of another (or the same,
    above them)."""
    for k in range(n):
        dst_xy[top + k, 0] = src_xy[o + k, 0]
        dst_xy[top + k, 1] = src_xy[o + k, 1]
        dst_d[top + k, 0] = src_d[o + k, 0]
        dst_d[top + k, 1] = src_d[o + k, 1]
        dst_d[top + k, 2] = src_d[o + k, 2]


@njit(cache=True, error_model="numpy")
def table_append(ids, t, cam, xy, dirs, cam_a, t0_a, n_a, off_a, cap_a, pool_xy, pool_d, top):
    """One camera's dots of frame ``t`` appended to the segment table (kernel of
    :meth:`~reconstruct_node.correspond.SegmentTable.add`).

    The table's arrays are indexed by segment id: a segment seen for the first time gets
    camera ``cam``, first frame ``t`` and a block of ``TABLE_BLOCK`` rows at the pool's
    ``top``; a segment whose block is full moves to a block twice as large at the top (its
    old rows copied; the old block is left as it was until the table compacts its pool);
    then row ``n`` of its block gets the dot's ``xy (2,)`` and ``dirs (3,)`` and its count
    ``n`` one more.  Returns ``(top, new segments)``, or, changing nothing, ``(-1, 0)`` when
    an id is beyond the arrays and ``(-2 - rows needed, 0)`` when the pool is too small (the
    caller grows them and calls again).  Reference: :func:`table_append_ref`."""
    N = n_a.shape[0]
    for i in range(ids.shape[0]):
        if ids[i] < 0 or ids[i] >= N:
            return -1, 0
    need = top
    for i in range(ids.shape[0]):
        s = ids[i]
        if n_a[s] == 0:
            need += TABLE_BLOCK
        elif n_a[s] == cap_a[s]:
            need += 2 * cap_a[s]
    if need > pool_d.shape[0]:
        return -2 - need, 0
    n_new = 0
    for i in range(ids.shape[0]):
        s = ids[i]
        n = n_a[s]
        if n == 0:
            t0_a[s] = t
            cam_a[s] = cam
            off_a[s] = top
            cap_a[s] = TABLE_BLOCK
            top += TABLE_BLOCK
            n_new += 1
        elif n == cap_a[s]:
            _copy_rows(pool_xy, pool_d, off_a[s], pool_xy, pool_d, top, n)
            off_a[s] = top
            cap_a[s] = 2 * n
            top += 2 * n
        r = off_a[s] + n
        pool_xy[r, 0] = xy[i, 0]
        pool_xy[r, 1] = xy[i, 1]
        pool_d[r, 0] = dirs[i, 0]
        pool_d[r, 1] = dirs[i, 1]
        pool_d[r, 2] = dirs[i, 2]
        n_a[s] = n + 1
    return top, n_new


def table_append_ref(ids, t, cam, xy, dirs, cam_a, t0_a, n_a, off_a, cap_a, pool_xy, pool_d,
                     top):
    """numpy reference of :func:`table_append` (ids unique)."""
    ids = np.asarray(ids, np.int64)
    if len(ids) and (ids.min() < 0 or ids.max() >= len(n_a)):
        return -1, 0
    n = n_a[ids]
    new = n == 0
    full = ~new & (n == cap_a[ids])
    need = top + TABLE_BLOCK * int(new.sum()) + 2 * int(cap_a[ids][full].sum())
    if need > len(pool_d):
        return -2 - need, 0
    for i, s in enumerate(ids.tolist()):  # blocks are placed in dot order
        if new[i]:
            off_a[s], cap_a[s] = top, TABLE_BLOCK
            top += TABLE_BLOCK
        elif full[i]:
            o, k = off_a[s], n[i]
            pool_xy[top:top + k] = pool_xy[o:o + k]
            pool_d[top:top + k] = pool_d[o:o + k]
            off_a[s], cap_a[s] = top, 2 * k
            top += 2 * k
    t0_a[ids[new]] = t
    cam_a[ids[new]] = cam
    rows = off_a[ids] + n
    pool_xy[rows] = xy
    pool_d[rows] = dirs
    n_a[ids] = n + 1
    return top, int(new.sum())


@njit(cache=True, error_model="numpy")
def table_compact(live, n_a, off_a, cap_a, pool_xy, pool_d, new_xy, new_d):
    """Copy the blocks of segments ``live`` into the fresh pool ``new_xy, new_d`` one after
    another (each keeps its capacity; ``off_a`` updated); returns the new pool's top.
    Reference: :func:`table_compact_ref`."""
    top = 0
    for i in range(live.shape[0]):
        s = live[i]
        _copy_rows(pool_xy, pool_d, off_a[s], new_xy, new_d, top, n_a[s])
        off_a[s] = top
        top += cap_a[s]
    return top


def table_compact_ref(live, n_a, off_a, cap_a, pool_xy, pool_d, new_xy, new_d):
    """numpy reference of :func:`table_compact`."""
    top = 0
    for s in np.asarray(live, np.int64).tolist():
        o, k = off_a[s], n_a[s]
        new_xy[top:top + k] = pool_xy[o:o + k]
        new_d[top:top + k] = pool_d[o:o + k]
        off_a[s] = top
        top += cap_a[s]
    return top


@njit(cache=True, error_model="numpy")
def rays_point(Rt, centers, cams, xy, D):
    """The B.28 point of dots ``xy (K, 2)`` / rays ``D (K, 3)`` of distinct cameras ``cams``
    (as :func:`triangulate_nview_nb` of one point) and the largest ray distance to it (NaN
    ones ignored, as ``nanmax``; NaN when all are).  Reference: :func:`rays_point_ref`."""
    C = Rt.shape[0]
    xy1 = np.full((C, 1, 2), np.nan)
    m1 = np.zeros((C, 1), np.bool_)
    for i in range(cams.shape[0]):
        xy1[cams[i], 0, 0] = xy[i, 0]
        xy1[cams[i], 0, 1] = xy[i, 1]
    for c in range(C):
        m1[c, 0] = np.isfinite(xy1[c, 0, 0]) and np.isfinite(xy1[c, 0, 1])
    X = np.empty(3)
    X[0], X[1], X[2] = _tri_point(Rt, xy1, m1, 0, np.zeros((4, 4)), np.zeros(3))
    dmax = np.nan
    for i in range(cams.shape[0]):
        e = _ray_dist(centers, cams[i], D[i, 0], D[i, 1], D[i, 2], X)
        if e == e and not (e <= dmax):
            dmax = e
    return X, dmax


def rays_point_ref(Rt, centers, cams, xy, D):
    """numpy reference of :func:`rays_point` (the grouper's former inline code)."""
    import warnings

    from .triangulate import point_ray_distance

    C = Rt.shape[0]
    xy1 = np.full((C, 1, 2), np.nan)
    dd = np.full((C, 3), np.nan)
    xy1[cams, 0] = xy
    dd[cams] = D
    X = triangulate_nview_nb(Rt, xy1, np.isfinite(xy1).all(axis=2))[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return X, float(np.nanmax(point_ray_distance(centers, dd, X)))
