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


def undistort_rays(cam, uv_px: np.ndarray, iterations: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Normalized undistorted coordinates (N, 2) and world unit rays (N, 3) of pixels (N, 2)."""
    uv = np.ascontiguousarray(np.asarray(uv_px, float).reshape(-1, 2))
    return _undistort_rays(uv, float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy),
                           np.ascontiguousarray(np.asarray(cam.dist, float)),
                           np.ascontiguousarray(cam.R, dtype=np.float64), int(iterations))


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
def triangulate_nview_nb(P, xy, mask):
    """Kernel of eq. B.28: P (C, 3, 4), xy (C, N, 2), mask (C, N) bool -> (N, 3).

    Two solves per point, the second with the origin at the first estimate,
    as :func:`reconstruct_node.triangulate.triangulate_nview` (origin independence).
    """
    N = xy.shape[1]
    out = np.full((N, 3), np.nan)
    A = np.zeros((4, 4))
    zero = np.zeros(3)
    for n in range(N):
        X0 = _solve_point_nb(P, xy, mask, n, zero, A)
        if not (np.isfinite(X0[0]) and np.isfinite(X0[1]) and np.isfinite(X0[2])):
            if np.isnan(X0[0]):
                continue  # fewer than two views
            X0 = zero
        X = _solve_point_nb(P, xy, mask, n, X0, A)
        for j in range(3):
            out[n, j] = X[j]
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
        a0, a1, a2 = d1[i, 0], d1[i, 1], d1[i, 2]
        b0, b1, b2 = d2[i, 0], d2[i, 1], d2[i, 2]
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
        e *= 0.5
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
