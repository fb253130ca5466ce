"""Labeller.step's batched costs and numba kernels against their plain references.

The live step (:meth:`Labeller.step`) computes every cost query of a frame at once
(:class:`reconstruct_node.label._FrameCache`, kernels in
:mod:`reconstruct_node._label_kernels`); the per-candidate :meth:`Labeller._costs`
and the step as it was before (``_reference_step`` below, the same code) are the
references: labels, events (costs included) and statistics must be *identical*.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from common.conventions import MARKERS
from reconstruct_node import _label_kernels as lk
from reconstruct_node.label import (LR_PAIRS, MIRROR, Labeller, LabelRules, LabelState,
                                    _FrameCache)
from reconstruct_node.simdots import synthetic_walk

M = len(MARKERS)


def _random_state(rng, frames=30, floor_ties=True):
    """A LabelState with statistics of a noisy walk; some pairs seen rarely or never."""
    walk = synthetic_walk(1.0, seed=int(rng.integers(1000)))
    st = LabelState()
    hidden_early = rng.choice(M, 3, replace=False)
    for t in range(min(frames, len(walk))):
        lab = np.arange(M)
        if t >= 4:  # a few markers hidden after 4 frames: too few samples, mirror stats
            lab = np.setdiff1d(lab, hidden_early)
        xyz = walk[t][lab]
        if not floor_ties:
            xyz = xyz + rng.normal(0, 0.02, xyz.shape)
        st.add(lab, xyz)
    return st, walk


def test_pair_dist_and_accumulate_match_numpy():
    rng = np.random.default_rng(0)
    for P in (0, 1, 2, 5, 18, 20):
        xyz = rng.normal(0, 1, (P, 3))
        assert np.array_equal(lk.pair_dist(xyz), lk.pair_dist_ref(xyz))
    b = [np.zeros((M, M)) for _ in range(3)]
    st = LabelState()  # the original statistics update, from the points
    for _ in range(20):
        P = int(rng.integers(2, 20))
        xyz = rng.normal(0, 1, (P, 3))
        K = int(rng.integers(2, min(P, M) + 1))
        idx = np.sort(rng.choice(P, K, replace=False)).astype(np.int64)
        lab = rng.choice(M, K, replace=False).astype(np.int64)
        lk.accumulate_ref(*b, lab, idx, lk.pair_dist(xyz))
        st.add(lab, xyz[idx])
    for x, z in zip(b, (st.n, st.s1, st.s2)):
        assert np.array_equal(x, z)
    assert b[0].sum() > 0


@pytest.mark.parametrize("seed", range(6))
def test_query_costs_kernel_matches_numpy(seed):
    """query_costs == query_costs_ref (gather, stable pick, mean z²), element for element."""
    rng = np.random.default_rng(seed)
    st, walk = _random_state(rng, floor_ties=seed % 2 == 0)
    picked_ties = 0
    for _ in range(20):
        K = int(rng.integers(0, M))
        P = K + 3
        D = lk.pair_dist(rng.normal(0, 1, (P, 3)))
        kn = np.sort(rng.choice(P, K, replace=False)).astype(np.int64)
        lab = np.full(P, -1, np.int64)
        lab[kn] = rng.choice(M, K, replace=False)
        Q = int(rng.integers(1, 8))
        U = int(rng.integers(1, 4))
        cand = rng.choice(M, Q).astype(np.int64)
        excl = rng.random((Q, K)) < 0.2
        pts = rng.integers(0, P, (Q, U)).astype(np.int64)
        o1, b1 = np.full((Q, U), np.inf), np.zeros(Q, bool)
        o2, b2 = o1.copy(), b1.copy()
        args = (D, pts, cand, kn, lab, excl, MIRROR, st.n, st.s1, st.s2, 0.01, 10.0, 6)
        lk.query_costs(*args, o1, b1)
        if K:
            lk.query_costs_ref(*args, o2, b2)
        assert np.array_equal(o1, o2) and np.array_equal(b1, b2)
        picked_ties += int(np.isfinite(o1).any())
    assert picked_ties > 5


def test_pick_is_a_stable_argsort():
    rng = np.random.default_rng(1)
    order = np.zeros(20, np.int64)
    for _ in range(200):
        c = int(rng.integers(0, 20))
        S = np.round(rng.random(20), 1)  # many ties
        npk = lk._pick(S, c, 6, order)
        want = np.argsort(S[:c], kind="stable")[:6]
        assert npk == len(want) and np.array_equal(order[:npk], want)


@pytest.mark.parametrize("seed", range(8))
def test_batched_costs_equal_per_candidate_costs(seed):
    """_FrameCache.costs == Labeller._costs, bit for bit (ties at the std floor included)."""
    rng = np.random.default_rng(seed)
    st, walk = _random_state(rng, floor_ties=seed % 2 == 0)
    lr = Labeller(LabelRules(), st)
    mu, sd = st.mean_std(lr.rules.std_floor_m)
    if seed % 2 == 0:
        assert (sd == lr.rules.std_floor_m).sum() > 50  # many ties at the floor
    for _ in range(8):
        P = int(rng.integers(3, M + 3))
        xyz = walk[int(rng.integers(len(walk)))][rng.permutation(M)[:min(P, M)]]
        if P > M:
            xyz = np.concatenate([xyz, rng.normal(0, 0.5, (P - M, 3))])
        lab = np.full(P, -1)
        K = int(rng.integers(0, min(P, M)))
        kn = np.sort(rng.choice(P, K, replace=False))
        lab[kn] = rng.choice(M, K, replace=False)
        fr = _FrameCache(lr, xyz)
        new = np.flatnonzero(lab < 0)
        cand = rng.choice(M, int(rng.integers(1, 6)), replace=False)
        ref = lr._costs(xyz[new], list(cand), lab[kn], xyz[kn], mu, sd)
        got, bor = fr.costs(np.broadcast_to(new, (len(cand), len(new))), cand, kn, None, lab)
        assert np.array_equal(got.T, ref)
        assert np.array_equal(np.broadcast_to(bor, ref.shape), lr._borrowed)
        if K >= 3:  # with two partners excluded (the swap test's form)
            pa, pb = kn[:2]
            others = kn[2:]
            ref = lr._costs(xyz[[pa, pb]], list(cand), lab[others], xyz[others], mu, sd)
            excl = np.broadcast_to(np.isin(kn, [pa, pb]), (len(cand), K))
            got, _ = fr.costs(np.tile([pa, pb], (len(cand), 1)), cand, kn, excl, lab)
            assert np.array_equal(got.T, ref)


def _reference_step(self, t, tids, xyz):
    """Labeller.step as it was before the batched costs (per-candidate ``_costs``)."""
    r = self.rules
    st = self.state
    tids = np.asarray(tids)
    P = len(tids)
    assert st.initialized
    lab = np.array([st.label_of.get(int(u), -1) for u in tids], dtype=np.int64)
    mu, sd = st.mean_std(r.std_floor_m)
    for L in np.unique(lab[lab >= 0]):
        who = np.flatnonzero(lab == L)
        if len(who) > 1:
            others = lab >= 0
            others[who] = False
            c = self._costs(xyz[who], [int(L)], lab[others], xyz[others], mu, sd)[:, 0]
            best = who[int(np.argmin(c))]
            for p in who:
                if p != best:
                    st.label_of.pop(int(tids[p]), None)
                    lab[p] = -1
            st.events.append({"frame": int(t), "event": "duplicate", "label": MARKERS[L]})
    new = np.flatnonzero(lab < 0)
    free = sorted(set(range(M)) - set(lab[lab >= 0].tolist()))
    if len(new) and free:
        known = lab >= 0
        cost = self._costs(xyz[new], free, lab[known], xyz[known], mu, sd)
        borrowed = self._borrowed
        fin = np.where(np.isfinite(cost), cost, 1e9)
        rows, cols = linear_sum_assignment(fin)
        for i, j in zip(rows, cols):
            c = cost[i, j]
            if not c < (r.mirror_max_cost if borrowed[i, j] else r.max_cost):
                continue
            alt = np.delete(cost[i], j)
            if alt.size and alt.min() < r.margin * c:
                continue
            L = free[j]
            st.label_of[int(tids[new[i]])] = L
            lab[new[i]] = L
            st.events.append({"frame": int(t), "event": "label", "label": MARKERS[L],
                              "thread": int(tids[new[i]]), "cost": float(c)})
    pos = {int(L): p for p, L in enumerate(lab.tolist()) if L >= 0}
    pairs = LR_PAIRS if t % r.swap_every == 0 else ()
    for k, (a, b) in enumerate(pairs):
        if a not in pos or b not in pos:
            self._swap_run[k] = 0
            continue
        pa, pb = pos[a], pos[b]
        others = np.array([p not in (pa, pb) and lab[p] >= 0 for p in range(P)], bool)
        c = self._costs(xyz[[pa, pb]], [a, b], lab[others], xyz[others], mu, sd)
        cur = c[0, 0] + c[1, 1]
        swp = c[0, 1] + c[1, 0]
        if np.isfinite(cur) and swp * r.swap_factor < cur:
            self._swap_run[k] += 1
        else:
            self._swap_run[k] = 0
        if self._swap_run[k] >= r.swap_frames:
            ua, ub = int(tids[pa]), int(tids[pb])
            st.label_of[ua], st.label_of[ub] = b, a
            lab[pa], lab[pb] = b, a
            self._swap_run[k] = 0
            st.events.append({"frame": int(t), "event": "swap",
                              "labels": [MARKERS[a], MARKERS[b]]})
    ok = lab >= 0
    st.add(lab[ok], xyz[ok])
    return lab


def _scenario(seed, T=170):
    """A noisy walk whose markers drop out and come back as new threads, points in random
    order, two extra (ghost-like) points at times, one marker hidden from frame 5 to 60."""
    rng = np.random.default_rng(seed)
    walk = synthetic_walk(T / 60.0, seed=seed) + rng.normal(0, 0.002, (T, M, 3))
    tid = np.arange(M)
    nxt = 100
    hidden = {}  # marker -> frames left hidden
    late = int(rng.integers(M))
    out = []
    for t in range(T):
        for m in list(hidden):
            hidden[m] -= 1
            if hidden[m] <= 0:
                del hidden[m]
                tid[m] = nxt  # it comes back as a new thread
                nxt += 1
        if t > 2 and rng.random() < 0.25:
            hidden[int(rng.integers(M))] = int(rng.integers(1, 12))
        present = [m for m in range(M) if m not in hidden and not (m == late and 5 <= t < 60)]
        if t == 60:
            tid[late] = nxt
            nxt += 1
        xyz = walk[t][present]
        tids = tid[present]
        if rng.random() < 0.1:
            xyz = np.concatenate([xyz, walk[t][rng.integers(M, size=2)] + 0.15])
            tids = np.concatenate([tids, [nxt, nxt + 1]])
            nxt += 2
        truth = np.concatenate([present, np.full(len(tids) - len(present), -1)])
        perm = rng.permutation(len(tids))
        out.append((tids[perm], xyz[perm], truth[perm]))
    return out


@pytest.mark.parametrize("seed", range(4))
def test_step_identical_to_the_reference_step(seed):
    """Labels, events (costs included) and statistics as the per-candidate step's, on
    dropouts, new threads, extra points, a late marker, forced swaps and duplicates."""
    frames = _scenario(seed)
    rules = LabelRules(mirror_relabel=False)  # not in the reference (tested below)
    a = Labeller(rules)
    b = Labeller(rules)
    rng = np.random.default_rng(100 + seed)
    started = False
    for t, (tids, xyz, _) in enumerate(frames):
        if not a.state.initialized:
            la = a.step(t, tids, xyz)
            lb = b.step(t, tids, xyz)
            assert np.array_equal(la, lb)
            continue
        if started and t % 17 == 0:  # corrupt both alike: a swap, or two threads one label
            present = [int(u) for u in tids if int(u) in a.state.label_of]
            if t % 34 == 0:
                k = int(rng.integers(len(LR_PAIRS)))
                inv = {v: u for u, v in a.state.label_of.items()}
                x, y = LR_PAIRS[k]
                if x in inv and y in inv:
                    for s in (a.state, b.state):
                        s.label_of[inv[x]], s.label_of[inv[y]] = y, x
            elif len(present) >= 2:
                u, v = rng.choice(present, 2, replace=False)
                for s in (a.state, b.state):
                    s.label_of[int(u)] = s.label_of[int(v)]
        started = True
        la = a.step(t, tids, xyz)
        lb = _reference_step(b, t, tids, xyz)
        assert np.array_equal(la, lb), t
    assert a.state.initialized
    assert a.state.events == b.state.events
    kinds = {e["event"] for e in a.state.events}
    assert {"label", "duplicate"} <= kinds
    assert seed == 0 or "swap" in kinds  # the forced swaps of seeds 1-3 are repaired
    for x, y in ((a.state.n, b.state.n), (a.state.s1, b.state.s1), (a.state.s2, b.state.s2)):
        assert np.array_equal(x, y)
    assert a.state.label_of == b.state.label_of


@pytest.mark.parametrize("on", [True, False])
def test_wrong_side_label_with_its_mirror_free_is_repaired(on):
    """The knee thread labelled RKNE while RKNE's own marker is hidden (LKNE free): the
    mirror test relabels it LKNE; without it (the swap test needs both labels) it stays."""
    walk = synthetic_walk(3.0) + np.random.default_rng(3).normal(0, 0.002, (180, M, 3))
    lab = Labeller(LabelRules(mirror_relabel=on))
    tids = np.arange(M)
    for t in range(60):  # statistics from correctly labelled frames
        assert (lab.step(t, tids, walk[t]) == np.arange(M)).all() or t == 0
    lk_, rk = MARKERS.index("LKNE"), MARKERS.index("RKNE")
    keep = np.array([i for i in range(M) if i != rk])  # the right knee is hidden
    lab.state.label_of[lk_] = rk  # and the left knee's thread took its label
    for t in range(60, 80):
        out = lab.step(t, tids[keep], walk[t][keep])
    ev = [e for e in lab.state.events if e["event"] == "mirror"]
    if on:
        assert out[list(keep).index(lk_)] == lk_ and lab.state.label_of[lk_] == lk_
        assert len(ev) == 1 and ev[0]["labels"] == ["RKNE", "LKNE"] and ev[0]["frame"] < 70
    else:
        assert out[list(keep).index(lk_)] == rk and not ev


@pytest.mark.parametrize("seed", (0, 2, 4))
def test_mirror_test_leaves_right_labels_alone(seed):
    """Dropouts (one side of a pair often absent), new threads, extra points: no relabel to
    the mirror, every label given is the right one, the same labels as without the test."""
    on, off = Labeller(LabelRules()), Labeller(LabelRules(mirror_relabel=False))
    wrong = given = tested = 0
    for t, (tids, xyz, truth) in enumerate(_scenario(seed)):
        out = on.step(t, tids, xyz)
        assert np.array_equal(out, off.step(t, tids, xyz))
        given += int((out >= 0).sum())
        wrong += int(((out >= 0) & (out != truth)).sum())
        tested += int(on._mirror_run.size and t % 2 == 0 and any(
            (L in out) != (m in out) for L, m in LR_PAIRS))
    assert given > 2000 and wrong == 0 and tested > 30
    assert not [e for e in on.state.events if e["event"] == "mirror"]


@pytest.mark.parametrize("seed", range(8))
def test_finish_step_kernel_matches_numpy(seed):
    """finish_step == finish_step_ref (swap tests, mirror tests, statistics): labels, runs,
    repairs, costs and statistics identical, with runs one test short of a repair."""
    rng = np.random.default_rng(seed)
    st, walk = _random_state(rng, floor_ties=seed % 2 == 0)
    r = LabelRules()
    kinds = set()
    for it in range(80):
        P = int(rng.integers(0, M + 3))
        perm = rng.permutation(M)[:min(P, M)]
        xyz = walk[int(rng.integers(len(walk)))][perm]
        if P > M:
            xyz = np.concatenate([xyz, rng.normal(0, 0.5, (P - M, 3))])
        xyz = np.ascontiguousarray(xyz + rng.normal(0, 0.003, xyz.shape))
        truth = np.full(P, -1, np.int64)
        truth[:len(perm)] = perm
        lab = truth.copy()
        lab[rng.random(P) < 0.15] = -1
        for a, b in LR_PAIRS:  # wrong sides: swapped pairs, a label given its mirror
            ia, ib = np.flatnonzero(lab == a), np.flatnonzero(lab == b)
            u = rng.random()
            if len(ia) and len(ib) and u < 0.3:
                lab[ia], lab[ib] = b, a
            elif len(ia) and u > 0.7:  # a's point labelled b, b's point unlabelled
                lab[ib] = -1
                lab[ia] = b
        runs = [rng.integers(r.swap_frames - 1 if it % 2 else 0, r.swap_frames,
                             len(LR_PAIRS)).astype(np.int64) for _ in "ab"]
        do_swaps, mirror = bool(it % 5), bool(it % 3)
        got, want = [], []
        for fn, res in ((lk.finish_step, got), (lk.finish_step_ref, want)):
            l_, sr, mr = lab.copy(), runs[0].copy(), runs[1].copy()
            n, s1, s2 = st.n.copy(), st.s1.copy(), st.s2.copy()
            ev, evc = np.zeros((16, 5), np.int64), np.zeros((16, 2))
            nev = fn(xyz, l_, do_swaps, mirror, np.array(LR_PAIRS, np.int64), MIRROR, n, s1,
                     s2, 0.01, 10.0, 6, r.swap_factor, r.swap_frames, r.max_cost, sr, mr, ev,
                     evc)
            res += [nev, l_, sr, mr, n, s1, s2, ev[:nev], evc[:nev]]
        for x, y in zip(got, want):
            assert np.array_equal(x, y), it
        kinds |= set(got[7][:, 0].tolist())
        assert got[4].sum() > st.n.sum() or (lab >= 0).sum() < 2
    assert kinds == {lk.EV_SWAP, lk.EV_MIRROR}


class _NumpyLabeller(Labeller):
    """Labeller.step with the numpy references of its kernels (the step as it was)."""

    def step(self, t, tids, xyz):
        saved = lk.finish_step, lk.new_label_costs
        lk.finish_step, lk.new_label_costs = lk.finish_step_ref, lk.new_label_costs_ref
        try:
            return super().step(t, tids, xyz)
        finally:
            lk.finish_step, lk.new_label_costs = saved


@pytest.mark.parametrize("seed", range(6))
def test_new_label_costs_kernel_matches_numpy(seed):
    """new_label_costs == new_label_costs_ref: new points, free labels, costs, the costs the
    assignment is solved on and the mirrored flags, element for element."""
    rng = np.random.default_rng(seed)
    st, walk = _random_state(rng, floor_ties=seed % 2 == 0)
    finite = 0
    for _ in range(20):
        P = int(rng.integers(0, M + 3))
        xyz = walk[int(rng.integers(len(walk)))][rng.permutation(M)[:min(P, M)]]
        if P > M:
            xyz = np.concatenate([xyz, rng.normal(0, 0.5, (P - M, 3))])
        xyz = np.ascontiguousarray(xyz)
        lab = np.full(P, -1, np.int64)
        K = int(rng.integers(0, min(P, M) + 1))
        lab[rng.choice(P, K, replace=False)] = rng.choice(M, K, replace=False)
        args = (xyz, lab, MIRROR, st.n, st.s1, st.s2, 0.01, 10.0, 6)
        got, want = lk.new_label_costs(*args), lk.new_label_costs_ref(*args)
        for x, y in zip(got, want):
            assert x.shape == y.shape and np.array_equal(x, y)
        finite += int(np.isfinite(got[2]).any())
    assert finite > 5


@pytest.mark.parametrize("seed", range(4))
def test_step_identical_with_the_numpy_kernels(seed):
    """The whole step (mirror tests on) against the same step on the numpy references, on
    dropouts, new threads, extra points and forced swaps, wrong sides and duplicates."""
    a, b = Labeller(LabelRules()), _NumpyLabeller(LabelRules())
    rng = np.random.default_rng(200 + seed)
    for t, (tids, xyz, _) in enumerate(_scenario(seed, T=240)):
        if a.state.initialized and t % 13 == 0:
            inv = {v: u for u, v in a.state.label_of.items()}
            present = [int(u) for u in tids if int(u) in a.state.label_of]
            x, y = LR_PAIRS[int(rng.integers(len(LR_PAIRS)))]
            for s in (a.state, b.state):
                if t % 39 == 0 and len(present) >= 2:
                    s.label_of[present[0]] = s.label_of[present[1]]
                elif x in inv and y in inv:
                    s.label_of[inv[x]], s.label_of[inv[y]] = y, x
                elif x in inv:
                    s.label_of[inv[x]] = y
        assert np.array_equal(a.step(t, tids, xyz), b.step(t, tids, xyz)), t
    assert a.state.events == b.state.events and a.state.label_of == b.state.label_of
    assert np.array_equal(a._swap_run, b._swap_run)
    assert np.array_equal(a._mirror_run, b._mirror_run)
    for x, y in ((a.state.n, b.state.n), (a.state.s1, b.state.s1), (a.state.s2, b.state.s2)):
        assert np.array_equal(x, y)
    kinds = {e["event"] for e in a.state.events}
    assert {"label", "swap", "duplicate"} <= kinds, kinds
