"""The wand bundle adjustment's model: residuals, sparsity and block Jacobian.

Parameters: the free cameras' poses (rotation vector + translation, 6 each),
optionally f (fx, fy together, relative), c and k1 per camera (4 each), then
per wand position a midpoint (3) and a 2-D tangent update of its direction,
so that the rod length is a hard constraint.  Residuals: distorted pixel
reprojection errors, 2 per bulb observation, observations sorted by camera.

Letters: C cameras, F' wand positions, M bulb observations.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix


def _rodrigues_many(rv: np.ndarray) -> np.ndarray:
    """Rotation matrices (C, 3, 3) of rotation vectors (C, 3)."""
    th = np.linalg.norm(rv, axis=1)
    safe = np.where(th < 1e-12, 1.0, th)
    k = rv / safe[:, None]
    K = np.zeros((len(rv), 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -k[:, 2], k[:, 1]
    K[:, 1, 0], K[:, 1, 2] = k[:, 2], -k[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -k[:, 1], k[:, 0]
    s = np.sin(th)[:, None, None]
    c = (1 - np.cos(th))[:, None, None]
    R = np.eye(3) + s * K + c * (K @ K)
    small = th < 1e-12
    if small.any():
        v = rv[small]
        Ks = np.zeros((small.sum(), 3, 3))
        Ks[:, 0, 1], Ks[:, 0, 2] = -v[:, 2], v[:, 1]
        Ks[:, 1, 0], Ks[:, 1, 2] = v[:, 2], -v[:, 0]
        Ks[:, 2, 0], Ks[:, 2, 1] = -v[:, 1], v[:, 0]
        R[small] = np.eye(3) + Ks
    return R


def _tangent_basis(d: np.ndarray):
    """Two unit vectors (F, 3) orthogonal to each unit direction d (F, 3) and to each other."""
    a = np.zeros_like(d)
    a[np.arange(len(d)), np.argmin(np.abs(d), axis=1)] = 1.0
    e1 = np.cross(d, a)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(d, e1)
    return e1, e2


@dataclass
class _Problem:
    intr: np.ndarray        # (C, 9) fx fy cx cy k1 k2 p1 p2 k3
    ref: int                # reference camera (pose fixed at identity)
    cam: np.ndarray         # (M,) camera index per observation
    frm: np.ndarray         # (M,) frame-slot index per observation
    end: np.ndarray         # (M,) 0 or 1
    uv: np.ndarray          # (M, 2) observed distorted pixels
    rod: float
    d0: np.ndarray          # (F', 3) reference directions
    e1: np.ndarray
    e2: np.ndarray
    refine_intr: bool
    free_cams: np.ndarray   # camera indices with free poses

    @property
    def n_cam_par(self) -> int:
        return 6 * len(self.free_cams) + (4 * len(self.intr) if self.refine_intr else 0)


def _unpack(prob: _Problem, p: np.ndarray, rv0: np.ndarray, tv0: np.ndarray):
    C = len(prob.intr)
    rv, tv = rv0.copy(), tv0.copy()
    k = 6 * len(prob.free_cams)
    blk = p[:k].reshape(-1, 6)
    rv[prob.free_cams] = blk[:, :3]
    tv[prob.free_cams] = blk[:, 3:]
    intr = prob.intr.copy()
    if prob.refine_intr:
        q = p[k:k + 4 * C].reshape(C, 4)
        intr[:, 0] *= 1 + q[:, 0]
        intr[:, 1] *= 1 + q[:, 0]
        intr[:, 2] += q[:, 1]
        intr[:, 3] += q[:, 2]
        intr[:, 4] += q[:, 3]
        k += 4 * C
    w = p[k:].reshape(-1, 5)
    mid = w[:, :3]
    d = prob.d0 + w[:, 3:4] * prob.e1 + w[:, 4:5] * prob.e2
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return rv, tv, intr, mid, d


def _ends(mid: np.ndarray, d: np.ndarray, rod: float) -> np.ndarray:
    """Wand end points (F, 2, 3): end 0 = mid - d L/2, end 1 = mid + d L/2."""
    h = 0.5 * rod * d
    return np.stack([mid - h, mid + h], axis=1)


def _project_obs(intr, rv, tv, cam, X):
    R = _rodrigues_many(rv)
    if len(cam) > 1 and np.all(cam[1:] >= cam[:-1]):   # sorted by camera: one matmul each
        Xc = np.empty_like(X)
        b = np.searchsorted(cam, np.arange(len(rv) + 1))
        for c in range(len(rv)):
            if b[c + 1] > b[c]:
                Xc[b[c]:b[c + 1]] = X[b[c]:b[c + 1]] @ R[c].T + tv[c]
    else:
        Xc = np.einsum("mij,mj->mi", R[cam], X) + tv[cam]
    z = Xc[:, 2]
    z = np.where(np.abs(z) < 1e-9, 1e-9, z)
    x, y = Xc[:, 0] / z, Xc[:, 1] / z
    I = intr[cam]
    k1, k2, p1, p2, k3 = I[:, 4], I[:, 5], I[:, 6], I[:, 7], I[:, 8]
    r2 = x * x + y * y
    rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([I[:, 0] * xd + I[:, 2], I[:, 1] * yd + I[:, 3]], axis=1)


def _residuals(p, prob: _Problem, rv0, tv0):
    rv, tv, intr, mid, d = _unpack(prob, p, rv0, tv0)
    X = _ends(mid, d, prob.rod)[prob.frm, prob.end]
    return (_project_obs(intr, rv, tv, prob.cam, X) - prob.uv).ravel()


def _sparsity(prob: _Problem, n_slots: int):
    M = len(prob.cam)
    C = len(prob.intr)
    rows, cols = [], []
    obs_rows = np.stack([2 * np.arange(M), 2 * np.arange(M) + 1], axis=1)  # (M, 2)
    slot = -np.ones(C, int)
    slot[prob.free_cams] = np.arange(len(prob.free_cams))
    s = slot[prob.cam]
    free = s >= 0
    for k in range(6):
        for r in range(2):
            rows.append(obs_rows[free, r])
            cols.append(6 * s[free] + k)
    off = 6 * len(prob.free_cams)
    if prob.refine_intr:
        for k in range(4):
            for r in range(2):
                rows.append(obs_rows[:, r])
                cols.append(off + 4 * prob.cam + k)
        off += 4 * C
    for k in range(5):
        for r in range(2):
            rows.append(obs_rows[:, r])
            cols.append(off + 5 * prob.frm + k)
    rows = np.concatenate(rows)
    cols = np.concatenate(cols)
    return coo_matrix((np.ones(len(rows), np.int8), (rows, cols)),
                      shape=(2 * M, off + 5 * n_slots)).tocsr()


class _BlockJacobian:
    """Sparse Jacobian of :func:`_residuals` by block finite differences.

    Every residual depends on one camera and one wand position, so one
    perturbation of parameter k of *all* cameras (or all wand positions) at
    once gives column k of every block: 6 (+4) + 5 residual evaluations per
    Jacobian, assembled in the pattern of :func:`_sparsity`.
    """

    def __init__(self, prob: _Problem, n_slots: int):
        pat = _sparsity(prob, n_slots).tocoo()
        self.shape = pat.shape
        self.prob = prob
        self.n_slots = n_slots
        M = len(prob.cam)
        C = len(prob.intr)
        slot = -np.ones(C, int)
        slot[prob.free_cams] = np.arange(len(prob.free_cams))
        self.free = slot[prob.cam] >= 0
        # rows/cols in the order data is produced below
        obs_rows = np.stack([2 * np.arange(M), 2 * np.arange(M) + 1], axis=1)
        rows, cols, self.groups = [], [], []
        s = slot[prob.cam]
        for k in range(6):
            rows.append(obs_rows[self.free].ravel())
            cols.append(np.repeat(6 * s[self.free] + k, 2))
            self.groups.append(("cam", k))
        off = 6 * len(prob.free_cams)
        if prob.refine_intr:
            for k in range(4):
                rows.append(obs_rows.ravel())
                cols.append(np.repeat(off + 4 * prob.cam + k, 2))
                self.groups.append(("intr", k))
            off += 4 * C
        self.off_frames = off
        for k in range(5):
            rows.append(obs_rows.ravel())
            cols.append(np.repeat(off + 5 * prob.frm + k, 2))
            self.groups.append(("frm", k))
        self.rows = np.concatenate(rows)
        self.cols = np.concatenate(cols)

    def __call__(self, p, prob, rv0, tv0):
        r0 = _residuals(p, prob, rv0, tv0).reshape(-1, 2)
        C = len(prob.intr)
        nf = 6 * len(prob.free_cams)
        data = []
        for kind, k in self.groups:
            q = p.copy()
            if kind == "cam":
                idx = slice(k, nf, 6)
            elif kind == "intr":
                idx = slice(nf + k, nf + 4 * C, 4)
            else:
                idx = slice(self.off_frames + k, None, 5)
            h = 1e-7 * (1.0 + np.max(np.abs(q[idx]), initial=0.0))
            q[idx] += h
            dr = (_residuals(q, prob, rv0, tv0).reshape(-1, 2) - r0) / h
            data.append((dr[self.free] if kind == "cam" else dr).ravel())
        return coo_matrix((np.concatenate(data), (self.rows, self.cols)), shape=self.shape).tocsr()


class _Progress:
    """least_squares callback: a progress line at most every 2 s (cost as RMS px)."""

    def __init__(self, say, what: str, n_obs: int):
        self.say, self.what, self.n = say, what, max(n_obs, 1)
        self.t0 = self.last = time.perf_counter()
        self.it = 0

    def __call__(self, intermediate_result):
        self.it += 1
        now = time.perf_counter()
        if now - self.last >= 2.0:
            self.last = now
            rms = math.sqrt(2 * float(intermediate_result.cost) / self.n)
            self.say(f"wand: {self.what} iteration {self.it}, ~{rms:.3f} px, "
                     f"{now - self.t0:.0f} s")
