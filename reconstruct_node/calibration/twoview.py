"""Two-view geometry of calibrated cameras (thesis B.2.1, "initial pose estimates").

Longuet-Higgins' normalized 8-point essential matrix (eq. B.14-B.18) with
Hartley's conditioning, decomposition with cheirality, the refinement over
the 5 observable DOF (the role of Horn's method, eq. B.19-B.21; we minimise
the robust Sampson distance), RANSAC wrappers, including one that solves the
wand's per-frame end order together with the geometry.

Convention: ``X2 = R X1 + t``, ``x2h' E x1h = 0`` with ``E = [t]x R``;
x are undistorted normalized image coordinates.  Letters: N correspondences.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.optimize import least_squares

from common.camera import rodrigues, rotation_to_rvec


def skew(v: np.ndarray) -> np.ndarray:
    """The wedge matrix (3, 3) of a 3-vector (thesis eq. B.12)."""
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0.0]])


def _conditioning(x: np.ndarray) -> np.ndarray:
    """Hartley's conditioning (3, 3): centroid to 0, mean distance sqrt(2)."""
    c = x.mean(axis=0)
    d = np.sqrt(((x - c) ** 2).sum(axis=1)).mean()
    s = math.sqrt(2) / max(d, 1e-12)
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])


def essential_8point(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Essential matrix (3, 3) with ``x2h' E x1h = 0`` from N >= 8 correspondences.

    Parameters
    ----------
    x1, x2 : (N, 2) ndarray
        Undistorted normalized image coordinates in cameras 1 and 2.

    Notes
    -----
    Longuet-Higgins' linear constraint (thesis eq. B.14-B.17) on conditioned
    coordinates (Hartley 1997), solved by SVD; the result is projected onto
    the essential manifold (singular values 1, 1, 0).
    """
    x1 = np.asarray(x1, float)
    x2 = np.asarray(x2, float)
    if x1.shape != x2.shape or x1.ndim != 2 or x1.shape[1] != 2:
        raise ValueError(f"x1 and x2 must both be (N, 2), got {x1.shape} and {x2.shape}")
    if len(x1) < 8:
        raise ValueError(f"x1: need at least 8 correspondences, got {len(x1)}")
    T1, T2 = _conditioning(x1), _conditioning(x2)
    h1 = np.c_[x1, np.ones(len(x1))] @ T1.T
    h2 = np.c_[x2, np.ones(len(x2))] @ T2.T
    A = (h2[:, :, None] * h1[:, None, :]).reshape(len(x1), 9)
    if len(A) < 9:  # the null vector of an 8 x 9 system is the 9th right singular vector
        A = np.vstack([A, np.zeros((9 - len(A), 9))])
    _, _, vt = np.linalg.svd(A, full_matrices=False)
    F = vt[-1].reshape(3, 3)
    E = T2.T @ F @ T1
    U, _, Vt = np.linalg.svd(E)
    return U @ np.diag([1.0, 1.0, 0.0]) @ Vt


def triangulate_pair(R: np.ndarray, t: np.ndarray, x1: np.ndarray, x2: np.ndarray):
    """Depths of N correspondences under ``X2 = R X1 + t`` (midpoint of the two rays).

    Returns
    -------
    X1 : (N, 3) ndarray
        Points in camera 1's frame.
    z1, z2 : (N,) ndarray
        Depths along each camera's ray (negative = behind).
    """
    n = len(x1)
    d1 = np.c_[x1, np.ones(n)]
    d2 = np.c_[x2, np.ones(n)] @ R  # camera-2 rays in camera-1 frame (R.T d2)
    c2 = -R.T @ t
    # minimise |z1 d1 - (c2 + z2 d2)|^2 for (z1, z2)
    a = (d1 * d1).sum(1)
    b = (d1 * d2).sum(1)
    c = (d2 * d2).sum(1)
    r1 = d1 @ c2
    r2 = d2 @ c2
    det = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        z1 = (c * r1 - b * r2) / det
        z2 = (b * r1 - a * r2) / det
    X1 = 0.5 * (z1[:, None] * d1 + c2 + z2[:, None] * d2)
    return X1, z1, (X1 @ R.T + t)[:, 2]


def decompose_essential(E: np.ndarray, x1: np.ndarray, x2: np.ndarray):
    """The rotation and unit translation of E in front of both cameras (cheirality).

    Thesis eq. B.18: of the four (R, t) factorizations, the one that puts the
    most points at positive depth in both cameras.

    Returns
    -------
    R : (3, 3) ndarray
    t : (3,) ndarray, unit norm
    n_front : int
        Points in front of both cameras.
    """
    U, _, Vt = np.linalg.svd(E)
    if np.linalg.det(U) < 0:
        U = -U
    if np.linalg.det(Vt) < 0:
        Vt = -Vt
    W = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    best = None
    for R in (U @ W @ Vt, U @ W.T @ Vt):
        for t in (U[:, 2], -U[:, 2]):
            _, z1, z2 = triangulate_pair(R, t, x1, x2)
            n = int(np.sum((z1 > 0) & (z2 > 0)))
            if best is None or n > best[2]:
                best = (R, t.copy(), n)
    return best


def sampson_distance(E: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Signed first-order geometric epipolar error (N,) in normalized units."""
    h1 = np.c_[x1, np.ones(len(x1))]
    h2 = np.c_[x2, np.ones(len(x2))]
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    num = (h2 * Ex1).sum(1)
    den = np.sqrt(Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2)
    return num / np.maximum(den, 1e-15)


def refine_pose_5dof(R: np.ndarray, t: np.ndarray, x1: np.ndarray, x2: np.ndarray,
                     scale: float = 1e-3):
    """Refine (R, unit t) over the 5 observable DOF, minimising the robust Sampson error.

    The role of Horn's method in the thesis (eq. B.19-B.21): rotation vector
    (3) and a 2-D tangent update of the translation direction.  ``scale`` is
    the robust loss's soft threshold in normalized units (~1 px / f).
    """
    t = t / np.linalg.norm(t)
    # tangent basis of the unit sphere at t
    a = np.eye(3)[np.argmin(np.abs(t))]
    e1 = np.cross(t, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(t, e1)
    r0 = rotation_to_rvec(R)

    def unpack(p):
        tt = t + p[3] * e1 + p[4] * e2
        return rodrigues(p[:3]), tt / np.linalg.norm(tt)

    def fun(p):
        Rp, tp = unpack(p)
        return sampson_distance(skew(tp) @ Rp, x1, x2)

    p0 = np.r_[r0, 0.0, 0.0]
    sol = least_squares(fun, p0, loss="soft_l1", f_scale=scale, method="trf", x_scale=1.0)
    return unpack(sol.x)


def relative_pose(x1: np.ndarray, x2: np.ndarray, scale: float = 1e-3,
                  rng: np.random.Generator | None = None, iterations: int = 200):
    """Robust relative pose (R, unit t) of camera 2 w.r.t. camera 1 from correspondences.

    RANSAC over minimal 8-point samples (inliers by Sampson distance <
    4 ``scale``), then the 8-point fit on the inliers, decomposition with
    cheirality, and the 5-DOF refinement.

    Returns
    -------
    R, t, inliers : (3, 3), (3,), (N,) bool
    """
    rng = np.random.default_rng(0) if rng is None else rng
    n = len(x1)
    thr = 4.0 * scale
    best_in = None
    if n > 16:
        for _ in range(iterations):
            idx = rng.choice(n, 8, replace=False)
            try:
                E = essential_8point(x1[idx], x2[idx])
            except np.linalg.LinAlgError:
                continue
            inl = np.abs(sampson_distance(E, x1, x2)) < thr
            if best_in is None or inl.sum() > best_in.sum():
                best_in = inl
                if inl.mean() > 0.95:
                    break
    if best_in is None or best_in.sum() < 8:
        best_in = np.ones(n, bool)
    E = essential_8point(x1[best_in], x2[best_in])
    inl = np.abs(sampson_distance(E, x1, x2)) < thr
    if inl.sum() >= 8:
        E = essential_8point(x1[inl], x2[inl])
    R, t, _ = decompose_essential(E, x1[inl], x2[inl])
    R, t = refine_pose_5dof(R, t, x1[inl], x2[inl], scale)
    inl = np.abs(sampson_distance(skew(t) @ R, x1, x2)) < thr
    return R, t, inl


def relative_pose_unordered(a: np.ndarray, b: np.ndarray, scale: float = 1e-3,
                            rng: np.random.Generator | None = None, iterations: int = 150):
    """Relative pose from wand frames whose end order may differ between the two cameras.

    ``a``, ``b`` (F, 2, 2): the two ends per frame in each camera, normalized
    coordinates, order unknown.  RANSAC over 4 frames x the 8 relative end
    orders of three of them (exact 8-point fits), scoring every frame by its
    better order; then the frames reordered and :func:`relative_pose`.

    Returns
    -------
    R, t, inliers (2F,), b reordered (F, 2, 2)
    """
    import itertools

    rng = np.random.default_rng(0) if rng is None else rng
    F = len(a)
    thr2 = 2 * (4.0 * scale) ** 2
    best = None
    combos = list(itertools.product([False, True], repeat=3))
    for _ in range(iterations):
        idx = rng.choice(F, 4, replace=False)
        for combo in combos:
            bb = b[idx].copy()
            for k, sw in enumerate(combo):
                if sw:
                    bb[k + 1] = bb[k + 1, ::-1]
            try:
                E = essential_8point(a[idx].reshape(-1, 2), bb.reshape(-1, 2))
            except np.linalg.LinAlgError:
                continue
            keep = sampson_distance(E, a[:, 0], b[:, 0]) ** 2 + sampson_distance(E, a[:, 1], b[:, 1]) ** 2
            swap = sampson_distance(E, a[:, 0], b[:, 1]) ** 2 + sampson_distance(E, a[:, 1], b[:, 0]) ** 2
            n = int(np.sum(np.minimum(keep, swap) < thr2))
            if best is None or n > best[0]:
                best = (n, swap < keep)
        if best is not None and best[0] > 0.9 * F:
            break
    b2 = b.copy()
    b2[best[1]] = b2[best[1]][:, ::-1]
    R, t, inl = relative_pose(a.reshape(-1, 2), b2.reshape(-1, 2), scale, rng)
    return R, t, inl, b2
