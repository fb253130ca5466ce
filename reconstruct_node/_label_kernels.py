"""numba kernels of the live labelling step (:meth:`reconstruct_node.label.Labeller.step`).

Each kernel has a plain-numpy reference twin (``*_ref``) that the tests compare
it against, element for element (the same arithmetic in the same order, so the
same floating-point values: labels must not change).

* :func:`pair_dist` — distances between every two points of a frame
  (``np.linalg.norm(xyz[:, None] - xyz[None], axis=2)``);
* :func:`accumulate` — the distance statistics of the labelled points
  (:meth:`reconstruct_node.label.LabelState.add`);
* :func:`gather_compact` — for many candidate-label queries at once, the mean
  and standard deviation of the distance to every allowed partner (own
  statistics, else the mirror image's, else none), compacted in partner order:
  what :meth:`reconstruct_node.label.Labeller._costs` builds per candidate;
* :func:`eval_costs` — the mean squared z-score over the picked (most rigid)
  partners.

The choice of the most rigid partners stays with a stable ``np.argsort`` (called
by the caller on the compacted rows): ties are common (standard deviations at
the floor), and numpy's default sort is not stable (its SIMD sorting networks
order ties differently on AVX2 and AVX-512 machines), so only a stable sort picks
the same partners on every CPU.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def pair_dist(xyz):
    """(P, P) distances between the points xyz (P, 3)."""
    P = xyz.shape[0]
    D = np.empty((P, P))
    for i in range(P):
        for j in range(P):
            dx = xyz[i, 0] - xyz[j, 0]
            dy = xyz[i, 1] - xyz[j, 1]
            dz = xyz[i, 2] - xyz[j, 2]
            D[i, j] = math.sqrt(dx * dx + dy * dy + dz * dz)
    return D


def pair_dist_ref(xyz):
    return np.linalg.norm(xyz[:, None] - xyz[None], axis=2)


@njit(cache=True)
def accumulate(n, s1, s2, lab, idx, D):
    """n, s1, s2 (M, M) += 1, d, d² for every two labelled points (labels lab, points idx)."""
    K = lab.shape[0]
    for a in range(K):
        la = lab[a]
        pa = idx[a]
        for b in range(K):
            lb = lab[b]
            d = D[pa, idx[b]]
            n[la, lb] += 1.0
            s1[la, lb] += d
            s2[la, lb] += d * d


def accumulate_ref(n, s1, s2, lab, idx, D):
    if len(lab) < 2:
        return
    d = D[np.ix_(idx, idx)]
    ix = np.ix_(lab, lab)
    n[ix] += 1
    s1[ix] += d
    s2[ix] += d * d


@njit(cache=True)
def gather_compact(cand, mcand, labk, mlabk, excl, n, s1, s2, floor, min_samples):
    """Partner statistics of each query, compacted.

    Query q: candidate label ``cand[q]`` (mirror ``mcand[q]``) against the K partners
    of labels ``labk`` (mirrors ``mlabk``) except where ``excl[q]``.  A partner whose
    pair was seen ``min_samples`` times uses its own statistics, else the mirror
    pair's when that was, else it is left out.  Returns, per query, the standard
    deviations ``S`` (floored), means ``Mu``, whether mirrored ``B`` and partner
    columns ``cols`` of the ``cnt[q]`` partners kept (in partner order; the rest of
    each row unused).
    """
    Q = cand.shape[0]
    K = labk.shape[0]
    S = np.zeros((Q, K))
    Mu = np.zeros((Q, K))
    B = np.zeros((Q, K), np.bool_)
    cols = np.zeros((Q, K), np.int64)
    cnt = np.zeros(Q, np.int64)
    for q in range(Q):
        L = cand[q]
        Lm = mcand[q]
        c = 0
        for k in range(K):
            if excl[q, k]:
                continue
            j = labk[k]
            if n[L, j] >= min_samples:
                a, b, mirrored = L, j, False
            elif n[Lm, mlabk[k]] >= min_samples:
                a, b, mirrored = Lm, mlabk[k], True
            else:
                continue
            nn = n[a, b]
            mu = s1[a, b] / nn
            var = s2[a, b] / nn - mu * mu
            if var != var:  # np.nan_to_num
                var = 0.0
            elif var == np.inf:
                var = 1.7976931348623157e308
            sd = math.sqrt(max(var, 0.0))
            if sd < floor:
                sd = floor
            S[q, c] = sd
            Mu[q, c] = mu
            B[q, c] = mirrored
            cols[q, c] = k
            c += 1
        cnt[q] = c
    return S, Mu, B, cols, cnt


def gather_compact_ref(cand, mcand, labk, mlabk, excl, n, s1, s2, floor, min_samples):
    with np.errstate(invalid="ignore", divide="ignore"):
        mu = s1 / n
        var = s2 / n - mu * mu
    sd = np.maximum(np.sqrt(np.maximum(np.nan_to_num(var), 0.0)), floor)
    Lc, Lm, km = cand[:, None], mcand[:, None], mlabk[None, :]
    own = n[Lc, labk[None, :]] >= min_samples
    mir = ~own & (n[Lm, km] >= min_samples)
    ok = (own | mir) & ~excl
    Sf = np.where(own, sd[Lc, labk[None, :]], sd[Lm, km])
    Mf = np.where(own, mu[Lc, labk[None, :]], mu[Lm, km])
    Q, K = ok.shape
    S, Mu = np.zeros((Q, K)), np.zeros((Q, K))
    B, cols = np.zeros((Q, K), bool), np.zeros((Q, K), np.int64)
    cnt = ok.sum(axis=1)
    for q in range(Q):
        k = np.flatnonzero(ok[q])
        S[q, :len(k)], Mu[q, :len(k)], B[q, :len(k)], cols[q, :len(k)] = \
            Sf[q, k], Mf[q, k], mir[q, k], k
    return S, Mu, B, cols, cnt


@njit(cache=True)
def eval_costs(D, pts, kn, rows, pick, cols, S, Mu, B, out, bor):
    """out[q, u] = mean over the picked partners of ((d - mean) / sd)² of point pts[q, u].

    For the queries ``rows`` (all with the same partner count), ``pick`` (len(rows),
    n) the compacted partner positions chosen (the most rigid, in order); partner
    column ``cols[q, i]`` is point ``kn[cols[q, i]]``.  ``bor[q]``: a picked partner
    used mirrored statistics.
    """
    npk = pick.shape[1]
    for r in range(rows.shape[0]):
        q = rows[r]
        for u in range(pts.shape[1]):
            p = pts[q, u]
            acc = 0.0
            for i in range(npk):
                c = pick[r, i]
                z = (D[p, kn[cols[q, c]]] - Mu[q, c]) / S[q, c]
                acc += z * z
            out[q, u] = acc / npk
        b = False
        for i in range(npk):
            if B[q, pick[r, i]]:
                b = True
        bor[q] = b


def eval_costs_ref(D, pts, kn, rows, pick, cols, S, Mu, B, out, bor):
    kp = np.take_along_axis(cols[rows], pick, axis=1)
    s_ = np.take_along_axis(S[rows], pick, axis=1)
    m_ = np.take_along_axis(Mu[rows], pick, axis=1)
    d = D[pts[rows][:, :, None], kn[kp][:, None, :]]
    z = (d - m_[:, None, :]) / s_[:, None, :]
    out[rows] = (z * z).mean(axis=2)
    bor[rows] = np.take_along_axis(B[rows], pick, axis=1).any(axis=1)


_warm = False


def warm_up() -> None:
    """Compile (or load from the cache) the kernels once per process, not on a live frame."""
    global _warm
    if _warm:
        return
    xyz = np.arange(9.0).reshape(3, 3)
    D = pair_dist(xyz)
    z = np.zeros((18, 18))
    lab = np.arange(3, dtype=np.int64)
    accumulate(z.copy(), z.copy(), z.copy(), lab, lab, D)
    S, Mu, B, cols, cnt = gather_compact(lab[:1], lab[:1], lab, lab, np.zeros((1, 3), np.bool_),
                                         z + 10.0, z, z, 0.01, 10)
    eval_costs(D, lab[None, :1], lab, np.zeros(1, np.int64), np.zeros((1, 1), np.int64), cols,
               S, Mu, B, np.zeros((1, 1)), np.zeros(1, np.bool_))
    _warm = True
