"""numba kernels of the live labelling step (:meth:`reconstruct_node.label.Labeller.step`).

Each kernel has a plain-numpy reference twin (``*_ref``) that the tests compare
it against, element for element (the same arithmetic in the same order, so the
same floating-point values: labels must not change).

* :func:`pair_dist` — distances between every two points of a frame
  (``np.linalg.norm(xyz[:, None] - xyz[None], axis=2)``);
* :func:`query_costs` — many candidate-label queries at once, each query in one
  pass: the mean and standard deviation of the distance to every allowed partner
  (own statistics, else the mirror image's, else none), compacted in partner
  order (:func:`gather_compact_ref`), the most rigid partners, the mean squared
  z-score over them (:func:`eval_costs_ref`): what
  :meth:`reconstruct_node.label.Labeller._costs` computes per candidate;
* :func:`new_label_costs` — the new threads' costs as each free label (one
  :func:`query_costs` batch, with the frame's distances, new points and free
  labels found in the same call);
* :func:`finish_step` — what the step does every frame once the new threads are
  labelled, in one call: the left/right swap tests and the mirror tests (every
  ``swap_every`` frames) and the distance statistics of the labelled points
  (:func:`accumulate_ref`, :meth:`reconstruct_node.label.LabelState.add`).  It
  replaced a dozen numpy calls on tiny arrays and the Python bookkeeping around
  them per frame, which cost several times more in the live node (caches cold
  between frames) than back to back.

The most rigid partners are the first ``partners`` of a *stable* argsort of the
compacted standard deviations (:func:`_pick`, an insertion sort; the references
use ``np.argsort(kind="stable")``): ties are common (standard deviations at the
floor), and numpy's default sort is not stable (its SIMD sorting networks order
ties differently on AVX2 and AVX-512 machines), so only a stable sort picks the
same partners on every CPU.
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


def accumulate_ref(n, s1, s2, lab, idx, D):
    if len(lab) < 2:
        return
    d = D[np.ix_(idx, idx)]
    ix = np.ix_(lab, lab)
    n[ix] += 1
    s1[ix] += d
    s2[ix] += d * d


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


def eval_costs_ref(D, pts, kn, rows, pick, cols, S, Mu, B, out, bor):
    kp = np.take_along_axis(cols[rows], pick, axis=1)
    s_ = np.take_along_axis(S[rows], pick, axis=1)
    m_ = np.take_along_axis(Mu[rows], pick, axis=1)
    d = D[pts[rows][:, :, None], kn[kp][:, None, :]]
    z = (d - m_[:, None, :]) / s_[:, None, :]
    out[rows] = (z * z).mean(axis=2)
    bor[rows] = np.take_along_axis(B[rows], pick, axis=1).any(axis=1)


def query_costs_ref(D, pts, cand, kn, lab, excl, mirror, n, s1, s2, floor, min_samples,
                    partners, out, bor):
    """:func:`query_costs` in numpy: the partner statistics gathered and compacted
    (:func:`gather_compact_ref`), the most rigid partners picked by a stable ``np.argsort``
    (one call per partner count) and their mean squared z-score (:func:`eval_costs_ref`)."""
    Q = pts.shape[0]
    if kn.shape[0] == 0 or Q == 0:
        return
    labk = lab[kn]
    S, Mu, B, cols, cnt = gather_compact_ref(cand, mirror[cand], labk, mirror[labk], excl, n,
                                             s1, s2, floor, min_samples)
    for c in np.unique(cnt).tolist():
        if c == 0:
            continue
        rows = np.flatnonzero(cnt == c)
        pick = np.argsort(S[rows, :c], axis=1, kind="stable")[:, :partners]
        eval_costs_ref(D, pts, kn, rows, pick, cols, S, Mu, B, out, bor)


@njit(cache=True)
def _gather1(L, lab, kn, ex, mirror, n, s1, s2, floor, min_samples, S, Mu, B, cols):
    """One query of :func:`gather_compact_ref` (label L against the partners kn, except where
    ex): the kept partners' statistics compacted into S, Mu, B, cols; returns their count."""
    Lm = mirror[L]
    c = 0
    for k in range(kn.shape[0]):
        if ex[k]:
            continue
        j = lab[kn[k]]
        if n[L, j] >= min_samples:
            a, b, mirrored = L, j, False
        elif n[Lm, mirror[j]] >= min_samples:
            a, b, mirrored = Lm, mirror[j], True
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
        S[c] = sd
        Mu[c] = mu
        B[c] = mirrored
        cols[c] = k
        c += 1
    return c


@njit(cache=True)
def _pick(S, c, partners, order):
    """The min(c, partners) smallest of S[:c] in order, ties to the lower index (a stable
    argsort's first entries; S holds no NaN): positions in order[:npk], returns npk."""
    for i in range(c):
        v = S[i]
        j = i
        while j > 0 and S[order[j - 1]] > v:
            order[j] = order[j - 1]
            j -= 1
        order[j] = i
    return min(c, partners)


@njit(cache=True)
def _cost_at(D, p, kn, Mu, S, cols, order, npk):
    """Mean over the picked partners of ((d - mean) / sd)² of point p (as eval_costs_ref)."""
    acc = 0.0
    for i in range(npk):
        c = order[i]
        z = (D[p, kn[cols[c]]] - Mu[c]) / S[c]
        acc += z * z
    return acc / npk


@njit(cache=True)
def query_costs(D, pts, cand, kn, lab, excl, mirror, n, s1, s2, floor, min_samples, partners,
                out, bor):
    """out[q, u], bor[q]: cost of point pts[q, u] as label cand[q] (partners: the points kn,
    labels lab[kn], except where excl[q]) and whether a picked partner used mirrored
    statistics; rows without a partner are left as they are (the caller's inf, False).

    Per query: the partner statistics (own, else the mirror pair's, else none) compacted in
    partner order, the ``partners`` smallest standard deviations (ties: lower column), the
    mean squared z-score; the arithmetic of :func:`query_costs_ref`.
    """
    S, Mu, B, cols, order, _ = _query_scratch(kn.shape[0])
    for q in range(pts.shape[0]):
        c = _gather1(cand[q], lab, kn, excl[q], mirror, n, s1, s2, floor, min_samples,
                     S, Mu, B, cols)
        if c == 0:
            continue
        npk = _pick(S, c, partners, order)
        for u in range(pts.shape[1]):
            out[q, u] = _cost_at(D, pts[q, u], kn, Mu, S, cols, order, npk)
        b = False
        for i in range(npk):
            if B[order[i]]:
                b = True
        bor[q] = b


@njit(cache=True)
def _query_scratch(K):
    """Scratch of :func:`_gather1` / :func:`_pick` / :func:`_cost_at` for K labelled points:
    standard deviations, means, mirrored flags, partner columns, order, exclusions."""
    return (np.empty(K), np.empty(K), np.empty(K, np.bool_), np.empty(K, np.int64),
            np.empty(K, np.int64), np.zeros(K, np.bool_))


@njit(cache=True)
def _labelled(lab, M):
    """The frame's points split by label: ``kn`` the labelled points and ``new`` the others
    (point indices, in order), ``pos`` (M,) each label's point (-1: none)."""
    P = lab.shape[0]
    pos = np.full(M, -1, np.int64)
    K = 0
    for p in range(P):
        if lab[p] >= 0:
            pos[lab[p]] = p
            K += 1
    kn = np.empty(K, np.int64)
    new = np.empty(P - K, np.int64)
    K = 0
    U = 0
    for p in range(P):
        if lab[p] >= 0:
            kn[K] = p
            K += 1
        else:
            new[U] = p
            U += 1
    return kn, new, pos


@njit(cache=True)
def new_label_costs(xyz, lab, mirror, n, s1, s2, floor, min_samples, partners):
    """The new threads' costs as each free label, for their minimum-cost assignment.

    Returns ``new`` (U,) the unlabelled points, ``free`` (F,) the labels no point has,
    ``cost`` (U, F) the cost of each new point as each free label (partners: all the
    labelled points; inf without one), ``fin`` the same with 1e9 for the infinite costs
    (what the assignment is solved on) and ``bor`` (F,) whether a free label's cost used
    mirrored statistics: the arithmetic of :func:`new_label_costs_ref`.
    """
    M = n.shape[0]
    D = pair_dist(xyz)
    kn, new, pos = _labelled(lab, M)
    used = pos >= 0
    free = np.flatnonzero(~used)
    K, U, F = kn.shape[0], new.shape[0], free.shape[0]
    # one query_costs batch: each free label against every new point, no exclusion
    c = np.full((F, U), np.inf)
    bor = np.zeros(F, np.bool_)
    if U and K:
        pts = np.empty((F, U), np.int64)
        for j in range(F):
            pts[j, :] = new
        query_costs(D, pts, free, kn, lab, np.zeros((F, K), np.bool_), mirror, n, s1, s2,
                    floor, min_samples, partners, c, bor)
    cost = c.T.copy()
    fin = np.empty((U, F))
    for u in range(U):
        for j in range(F):
            fin[u, j] = cost[u, j] if np.isfinite(cost[u, j]) else 1e9
    return new, free, cost, fin, bor


def new_label_costs_ref(xyz, lab, mirror, n, s1, s2, floor, min_samples, partners):
    """:func:`new_label_costs` in numpy, as the step computed it before (one batch of
    :func:`query_costs_ref` over the free labels)."""
    new = np.flatnonzero(lab < 0)
    known = lab >= 0
    used = np.zeros(n.shape[0], bool)
    used[lab[known]] = True
    free = np.flatnonzero(~used)
    kn = np.flatnonzero(known)
    c = np.full((len(free), len(new)), np.inf)
    bor = np.zeros(len(free), bool)
    if len(kn) and len(new) and len(free):
        query_costs_ref(pair_dist_ref(xyz), np.ascontiguousarray(np.broadcast_to(
            new, (len(free), len(new)))), free, kn, lab, np.zeros((len(free), len(kn)), bool),
            mirror, n, s1, s2, floor, min_samples, partners, c, bor)
    cost = np.ascontiguousarray(c.T)
    return new, free, cost, np.where(np.isfinite(cost), cost, 1e9), bor


#: event codes of :func:`finish_step` (rows of ``ev``: swap: code, pair, point of a, point
#: of b, -1; mirror: code, pair, point, its label, the mirror label)
EV_SWAP = 0
EV_MIRROR = 1


@njit(cache=True)
def _pair_cost(D, lab, kn, L, p0, p1, ex, mirror, n, s1, s2, floor, min_samples, partners,
               S, Mu, B, cols, order, res):
    """res[0], res[1]: costs of points p0, p1 as label L (inf without a partner)."""
    c = _gather1(L, lab, kn, ex, mirror, n, s1, s2, floor, min_samples, S, Mu, B, cols)
    if c == 0:
        res[0] = np.inf
        res[1] = np.inf
        return
    npk = _pick(S, c, partners, order)
    res[0] = _cost_at(D, p0, kn, Mu, S, cols, order, npk)
    res[1] = _cost_at(D, p1, kn, Mu, S, cols, order, npk)


@njit(cache=True)
def finish_step(xyz, lab, do_swaps, mirror_on, lr_pairs, mirror, n, s1, s2, floor,
                min_samples, partners, swap_factor, swap_frames, max_cost, swap_run,
                mirror_run, ev, evc):
    """The end of a live labelling step in one call: the left/right swap tests (when
    ``do_swaps``), the mirror tests (``mirror_on``), then the distance statistics.

    ``lab`` (P,) is updated in place (repaired swaps, mirror relabels), as are the
    statistics ``n, s1, s2`` (M, M) and the runs ``swap_run``, ``mirror_run`` (pairs,).
    Each repair is written to ``ev`` (2 * pairs, 5): rows :data:`EV_SWAP` / :data:`EV_MIRROR`
    and ``evc`` (2 * pairs, 2): a mirror relabel's cost and mirror cost, in order; returns
    how many.  The tests:

    * each L/R pair (a, b) with both labels present, in order, against its swap: the
      costs of a, b at their points against b, a at them (partners: the other labelled
      points, with the labels as repaired so far); the run grows when the swap fits
      ``swap_factor`` times better, and the labels are swapped after ``swap_frames``;
    * each pair with one label x present (point p) whose mirror y is established
      (n[y, y] >= min_samples): the costs of p as x and as y (partners: the other labelled
      points), all after the swaps; the run grows when y fits below ``max_cost`` and
      ``swap_factor`` times better, p is relabelled y after ``swap_frames``.

    Same arithmetic as the step's numpy form (tests: the step as it was, event for event).
    """
    M = n.shape[0]
    D = pair_dist(xyz)
    kn, _, pos = _labelled(lab, M)
    K = kn.shape[0]
    nev = 0
    if do_swaps:
        S, Mu, B, cols, order, ex = _query_scratch(K)
        ca = np.empty(2)
        cb = np.empty(2)
        NP = lr_pairs.shape[0]
        # the mirror queries, from the labels before the swaps (a swap keeps who is present)
        mk = np.empty(NP, np.int64)
        mx = np.empty(NP, np.int64)
        my = np.empty(NP, np.int64)
        nm = 0
        if mirror_on:
            for k in range(NP):
                a = lr_pairs[k, 0]
                b = lr_pairs[k, 1]
                if (pos[a] >= 0) == (pos[b] >= 0):
                    mirror_run[k] = 0
                    continue
                x, y = (a, b) if pos[a] >= 0 else (b, a)
                if n[y, y] < min_samples:
                    mirror_run[k] = 0
                    continue
                mk[nm] = k
                mx[nm] = x
                my[nm] = y
                nm += 1
        for k in range(NP):
            a = lr_pairs[k, 0]
            b = lr_pairs[k, 1]
            pa = pos[a]
            pb = pos[b]
            if pa < 0 or pb < 0:
                swap_run[k] = 0
                continue
            for i in range(K):
                ex[i] = kn[i] == pa or kn[i] == pb
            _pair_cost(D, lab, kn, a, pa, pb, ex, mirror, n, s1, s2, floor, min_samples,
                       partners, S, Mu, B, cols, order, ca)
            _pair_cost(D, lab, kn, b, pa, pb, ex, mirror, n, s1, s2, floor, min_samples,
                       partners, S, Mu, B, cols, order, cb)
            cur = ca[0] + cb[1]
            swp = cb[0] + ca[1]
            if np.isfinite(cur) and swp * swap_factor < cur:
                swap_run[k] += 1
            else:
                swap_run[k] = 0
            if swap_run[k] >= swap_frames:
                lab[pa] = b
                lab[pb] = a
                pos[a] = pb
                pos[b] = pa
                swap_run[k] = 0
                ev[nev, 0] = EV_SWAP
                ev[nev, 1] = k
                ev[nev, 2] = pa
                ev[nev, 3] = pb
                ev[nev, 4] = -1
                nev += 1
        if nm:
            mc = np.empty((nm, 2))
            for i in range(nm):
                p = pos[mx[i]]
                for j in range(K):
                    ex[j] = kn[j] == p
                _pair_cost(D, lab, kn, mx[i], p, p, ex, mirror, n, s1, s2, floor,
                           min_samples, partners, S, Mu, B, cols, order, ca)
                _pair_cost(D, lab, kn, my[i], p, p, ex, mirror, n, s1, s2, floor,
                           min_samples, partners, S, Mu, B, cols, order, cb)
                mc[i, 0] = ca[0]
                mc[i, 1] = cb[0]
            for i in range(nm):
                k = mk[i]
                cur = mc[i, 0]
                alt = mc[i, 1]
                if np.isfinite(cur) and alt < max_cost and alt * swap_factor < cur:
                    mirror_run[k] += 1
                else:
                    mirror_run[k] = 0
                if mirror_run[k] >= swap_frames:
                    p = pos[mx[i]]
                    lab[p] = my[i]
                    mirror_run[k] = 0
                    ev[nev, 0] = EV_MIRROR
                    ev[nev, 1] = k
                    ev[nev, 2] = p
                    ev[nev, 3] = mx[i]
                    ev[nev, 4] = my[i]
                    evc[nev, 0] = cur
                    evc[nev, 1] = alt
                    nev += 1
    if K >= 2:  # the statistics (accumulate_ref) of the labelled points, labels as repaired
        for i in range(K):
            la = lab[kn[i]]
            for j in range(K):
                lb = lab[kn[j]]
                d = D[kn[i], kn[j]]
                n[la, lb] += 1.0
                s1[la, lb] += d
                s2[la, lb] += d * d
    return nev


def finish_step_ref(xyz, lab, do_swaps, mirror_on, lr_pairs, mirror, n, s1, s2, floor,
                    min_samples, partners, swap_factor, swap_frames, max_cost, swap_run,
                    mirror_run, ev, evc):
    """:func:`finish_step` in numpy, batched as the step was before it (all pairs' cost
    queries at once, again from the pair after a repaired one; the mirror queries ride
    along the first batch, again after the swaps if one was repaired)."""
    D = pair_dist_ref(xyz)
    M = n.shape[0]
    NP = len(lr_pairs)
    nev = 0
    args = (mirror, n, s1, s2, floor, min_samples, partners)

    def costs(pts, cand, kn, excl):
        out = np.full(pts.shape, np.inf)
        query_costs_ref(D, pts, cand, kn, lab, excl, *args, out, np.zeros(len(pts), bool))
        return out

    pos = np.full(M, -1)
    ok = lab >= 0
    pos[lab[ok]] = np.flatnonzero(ok)
    mq = None
    if do_swaps and mirror_on:
        one = (pos[lr_pairs[:, 0]] >= 0) != (pos[lr_pairs[:, 1]] >= 0)
        mirror_run[~one] = 0
        ks, xs, ys = [], [], []
        for k in np.flatnonzero(one).tolist():
            a, b = lr_pairs[k]
            x, y = (a, b) if pos[a] >= 0 else (b, a)
            if n[y, y] < min_samples:
                mirror_run[k] = 0
                continue
            ks.append(k)
            xs.append(x)
            ys.append(y)
        mq = (ks, np.array(xs, np.int64), np.array(ys, np.int64), pos[np.array(xs, np.int64)])

    def mirror_batch(kn):
        ks, xs, ys, p = mq
        cand = np.column_stack([xs, ys]).reshape(-1)
        excl = np.repeat(kn[None] == p[:, None], 2, axis=0)
        return p, cand.astype(np.int64), excl

    mc = None
    k0 = 0
    while do_swaps and k0 < NP:
        ks = [k for k in range(k0, NP) if pos[lr_pairs[k][0]] >= 0 and pos[lr_pairs[k][1]] >= 0]
        for k in range(k0, NP):
            if k not in ks:
                swap_run[k] = 0
        if not ks:
            break
        ab = lr_pairs[ks]
        pp = pos[ab]
        kn = np.flatnonzero(lab >= 0)
        excl = (kn[None] == pp[:, :1]) | (kn[None] == pp[:, 1:])
        pts, cand, ex = np.repeat(pp, 2, axis=0), ab.reshape(-1), np.repeat(excl, 2, axis=0)
        if mq is not None and k0 == 0:
            mp, mcand, mex = mirror_batch(kn)
            pts = np.concatenate([pts, np.repeat(mp, 2)[:, None].repeat(2, axis=1)])
            cand = np.concatenate([cand, mcand])
            ex = np.concatenate([ex, mex])
        c = costs(np.ascontiguousarray(pts, dtype=np.int64), cand, kn, ex)
        if mq is not None and k0 == 0:
            mc = c[2 * len(ks):, 0].reshape(-1, 2)
        c = c[:2 * len(ks)].reshape(len(ks), 2, 2)
        cur = c[:, 0, 0] + c[:, 1, 1]
        swp = c[:, 1, 0] + c[:, 0, 1]
        k0 = NP
        for i, k in enumerate(ks):
            if np.isfinite(cur[i]) and swp[i] * swap_factor < cur[i]:
                swap_run[k] += 1
            else:
                swap_run[k] = 0
            if swap_run[k] >= swap_frames:
                a, b = (int(v) for v in ab[i])
                pa, pb = (int(v) for v in pp[i])
                lab[pa], lab[pb] = b, a
                swap_run[k] = 0
                ev[nev] = (EV_SWAP, k, pa, pb, -1)
                nev += 1
                k0 = k + 1
                mc = None
                break
    if mq is not None and len(mq[0]):
        ks, xs, ys, p = mq
        if mc is None:
            kn = np.flatnonzero(lab >= 0)
            mp, mcand, mex = mirror_batch(kn)
            mc = costs(mp[:, None].repeat(2, axis=0), mcand, kn, mex)[:, 0].reshape(-1, 2)
        for i, k in enumerate(ks):
            cur, alt = mc[i]
            if np.isfinite(cur) and alt < max_cost and alt * swap_factor < cur:
                mirror_run[k] += 1
            else:
                mirror_run[k] = 0
            if mirror_run[k] >= swap_frames:
                lab[p[i]] = ys[i]
                mirror_run[k] = 0
                ev[nev] = (EV_MIRROR, k, p[i], xs[i], ys[i])
                evc[nev] = (cur, alt)
                nev += 1
    ok = np.flatnonzero(lab >= 0)
    if len(ok) >= 2:
        accumulate_ref(n, s1, s2, lab[ok], ok, D)
    return nev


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
    out, bor = np.full((1, 1), np.inf), np.zeros(1, np.bool_)
    query_costs(D, lab[None, :1], lab[:1], lab, lab, np.zeros((1, 3), np.bool_), lab, z + 10.0,
                z, z, 0.01, 10.0, 6, out, bor)
    n_ = z + 10.0
    new_label_costs(xyz, np.array([0, -1, 1], np.int64), lab, n_, z, z, 0.01, 10.0, 6)
    finish_step(xyz, lab.copy(), True, True, np.array([[0, 1]], np.int64), lab, n_, z.copy(),
                z.copy(), 0.01, 10.0, 6, 4.0, 3, 16.0, np.zeros(1, np.int64),
                np.zeros(1, np.int64), np.zeros((2, 5), np.int64), np.zeros((2, 2)))
    _warm = True
