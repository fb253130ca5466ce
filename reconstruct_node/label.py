"""Labelling: threads into chords (thesis B.2.3, 'Connecting threads into labeled chords').

A *thread* (one identity from :mod:`reconstruct_node.correspond`) is one
marker for as long as it lives.  A *chord* is the list of threads that carry
the same label.  Labelling therefore decides, for each thread, which of the
18 markers (SPEC §6) it is:

* **initial labelling**, never by hand: at the first frame where all 18
  markers are reconstructed, from the anatomy of the marker set — the three
  highest points are the head and their triangle gives front, left and right
  (``FHEAD`` is the vertex opposite the widest edge that is in front of the
  others; left is up × forward); neck and shoulders come next by height and
  lateral order, then the limb chains are chosen among the remaining points
  by a cost on the segment lengths of a scaled adult template (upper arm,
  forearm, thigh, shank, foot, pelvis, trunk), vertical order and side.  A
  recording that starts mid-walk is labelled this way; ``start_pose``
  (``standing``, ``t-pose``) adds the pose's own prior;
* **statistics**: the mean and standard deviation of the 3-D distance between
  every two labelled markers, accumulated over the frames labelled so far; a
  pair seen fewer than ``min_samples`` times uses the statistics of its
  mirror image (``LTOE``–``LANK`` those of ``RTOE``–``RANK``), so a marker
  hidden early in the take can still be told from its mirror label;
* **new threads** (after occlusions) get the free label — a label whose
  thread is not present — of best fit: the mean squared z-score of the
  distances to the present labelled markers, over the most rigid partners
  (smallest standard deviation); a minimum-cost assignment over all new
  threads of the frame, accepted only below ``max_cost`` and with a margin
  over the next-best label; a foot label not yet established also needs the
  foot's geometry (toe in front of the ankle; a lone point: the shank's
  rigid distance to its knee, ``foot_geometry``);
* **left/right swaps**: each frame every L/R pair present is tested against
  its swap; a swap that fits better by ``swap_factor`` for ``swap_frames``
  consecutive frames is repaired; a pair with only one label present is tested
  the same way against the free mirror label (``mirror_relabel``: a thread
  that took the wrong side while the other side's marker is hidden);
* offline, labelling runs forwards and backwards from the first labelled
  frame.

Letters: M = 18 markers, P points in a frame.
"""
from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from common.conventions import MARKER_INDEX as MI
from common.conventions import MARKERS

from . import _label_kernels as _lk

M = len(MARKERS)

#: Standing adult template (x forward, y left, z up), metres; height about 1.75 m.
TEMPLATE = {
    "FHEAD": (0.10, 0.0, 1.68), "LHEAD": (0.02, 0.075, 1.66), "RHEAD": (0.02, -0.075, 1.66),
    "NECK": (-0.10, 0.0, 1.50), "LSHO": (0.0, 0.19, 1.45), "RSHO": (0.0, -0.19, 1.45),
    "LELB": (-0.02, 0.21, 1.16), "RELB": (-0.02, -0.21, 1.16),
    "LWRI": (0.02, 0.22, 0.90), "RWRI": (0.02, -0.22, 0.90),
    "LHIP": (0.0, 0.12, 0.95), "RHIP": (0.0, -0.12, 0.95),
    "LKNE": (0.02, 0.12, 0.50), "RKNE": (0.02, -0.12, 0.50),
    "LANK": (-0.02, 0.12, 0.08), "RANK": (-0.02, -0.12, 0.08),
    "LTOE": (0.12, 0.12, 0.03), "RTOE": (0.12, -0.12, 0.03),
}
TEMPLATE_XYZ = np.array([TEMPLATE[n] for n in MARKERS])
#: pairs whose distance changes little with pose (limb segments, pelvis, trunk)
RIGID = [("FHEAD", "LHEAD"), ("FHEAD", "RHEAD"), ("LHEAD", "RHEAD"),
         ("NECK", "LSHO"), ("NECK", "RSHO"), ("LSHO", "RSHO"),
         ("LSHO", "LELB"), ("RSHO", "RELB"), ("LELB", "LWRI"), ("RELB", "RWRI"),
         ("LHIP", "RHIP"), ("LSHO", "LHIP"), ("RSHO", "RHIP"),
         ("LHIP", "LKNE"), ("RHIP", "RKNE"), ("LKNE", "LANK"), ("RKNE", "RANK"),
         ("LANK", "LTOE"), ("RANK", "RTOE")]
LR_PAIRS = [(MI["L" + n], MI["R" + n]) for n in
            ("HEAD", "SHO", "ELB", "WRI", "HIP", "KNE", "ANK", "TOE")]
#: mirror image of each label (left <-> right, midline markers onto themselves)
MIRROR = np.arange(M)
for _a, _b in LR_PAIRS:
    MIRROR[_a], MIRROR[_b] = _b, _a


@dataclass(frozen=True)
class LabelRules:
    """Thresholds of the labelling stage."""

    max_cost: float = 16.0  # mean squared z-score (4 sigma RMS)
    margin: float = 2.0  # the next-best label must cost this many times more
    partners: int = 6
    std_floor_m: float = 0.01
    min_samples: int = 10
    swap_factor: float = 4.0
    swap_frames: int = 3  # consecutive tests (one every swap_every frames)
    swap_every: int = 2
    init_max_cost: float = 6.0  # mean squared z-score of the anatomical fit
    template_sigma_m: float = 0.06
    init_every: int = 30  # live: frames between two initial-labelling attempts
    # markers a frame may miss for the initial labelling (anatomy with gaps); a labelling of
    # a frame with gaps is only a proposal until a second frame agrees (init_confirm later)
    init_missing: int = 1
    # a label whose cost used mirrored statistics (never seen with its own partners: e.g. the
    # markers the initial labelling left out) must fit better than max_cost
    mirror_max_cost: float = 6.0
    init_confirm: int = 5
    init_agree: int = 12  # threads both labellings must label alike
    # a thread whose L/R mirror label is free (no present thread has it) is tested against
    # it with the swap tests: relabelled when it fits the mirror label (established: seen in
    # min_samples frames, cost below max_cost) swap_factor times better, swap_frames tests
    # in a row
    mirror_relabel: bool = True
    # a foot label (ANK, TOE) not yet established (labelled in < min_samples frames: its cost
    # comes from mirrored statistics of a short window) is given to a new thread only when
    # the geometry agrees: with the other foot marker of that side present, the toe in front
    # of the ankle along the trunk's forward direction and not above it by more than
    # foot_rise_m; alone, only with its knee present and the point below it, as the ankle
    # once it kept the shank's distance to the knee for foot_frames frames, as the toe once
    # it was clearly off that distance (Labeller._knee_test); a lone ankle and a lone toe
    # are otherwise told apart only by distances to the rest
    foot_geometry: bool = True
    foot_rise_m: float = 0.05
    foot_frames: int = 20  # frames a lone point keeps the shank's distance to be an ankle


def _d(a, b):
    return np.linalg.norm(a - b, axis=-1)


@functools.lru_cache(maxsize=None)
def _perms(n: int, k: int) -> np.ndarray:
    """All ordered k-subsets of range(n) as an (n!/(n-k)!, k) array (cached: it is hot)."""
    return np.array(list(itertools.permutations(range(n), k)), dtype=np.int64).reshape(-1, k)


#: cost of a template term that involves a gap (a missing marker): the expected squared
#: z-score, so that leaving a point out is never cheaper than fitting it
GAP_TERM = 4.0


def _smallest(c: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k smallest entries of c, in order (ties: lower index first)."""
    if len(c) > k:
        part = np.argpartition(c, k)[:k]
    else:
        part = np.arange(len(c))
    return part[np.lexsort((part, c[part]))]


def _z2(d, m, sig):
    """Squared z-score of distances d against m; GAP_TERM where a distance involves a gap."""
    z = ((d - m) / sig) ** 2
    return np.where(np.isnan(z), GAP_TERM, z)


def _skip(Dm, gap, a, b, c, tmpl_ac, sig):
    """Chain a-b-c with b a gap and a, c present: the a-c distance replaces b-c's gap term.

    ``a``, ``b``, ``c`` are point indices (arrays or scalars) into the frame's
    distance matrix ``Dm``.  Without this term a lone end point would rather
    take the middle label (one fitted term and one gap) than its own (two gap
    terms): a toe taken for its ankle.
    """
    on = gap[b] & ~gap[a] & ~gap[c]
    return np.where(on, _z2(Dm[a, c], tmpl_ac, sig) - GAP_TERM, 0.0)


@functools.lru_cache(maxsize=None)
def _tdist(a: str, b: str) -> float:
    return float(np.linalg.norm(TEMPLATE_XYZ[MI[a]] - TEMPLATE_XYZ[MI[b]]))


def _gaps_canonical(rows: np.ndarray, gap_rank: np.ndarray) -> np.ndarray:
    """Rows (n, k) that use the gaps (padding points) in rank order from the lowest free one.

    All gaps are alike: without this every labelling with g gaps would be
    searched g! times (and again per stage).  ``gap_rank`` is the rank of each
    point among the gaps still free (-1 for a real point).
    """
    r = gap_rank[rows]
    isg = r >= 0
    want = np.cumsum(isg, axis=1) - 1
    return ~(isg & (r != want)).any(axis=1)


#: limb chains, proximal first: with a gap, the points next to and beyond it are not labelled
CHAINS = (("LELB", "LWRI"), ("RELB", "RWRI"), ("LHIP", "LKNE", "LANK", "LTOE"),
          ("RHIP", "RKNE", "RANK", "RTOE"))
#: vertical spread of NECK, LSHO, RSHO allowed in a frame with gaps (template: 0.05 m), per
#: unit of the head-height scale
UPPER_SPREAD = 0.15


def anatomy_labels(xyz_m: np.ndarray, start_pose: str = "auto", max_missing: int = 0
                   ) -> tuple[np.ndarray, float]:
    """Label points of one frame from the anatomy of the 18-marker set.

    Parameters
    ----------
    xyz_m : (P, 3) ndarray, 18 - max_missing <= P <= 20 (world, Z up)
    start_pose : ``"auto"``, ``"standing"`` or ``"t-pose"``
    max_missing : int
        Markers that may be missing from the frame (occluded).  The frame is
        padded with that many *gaps* that any label below the head may take;
        a term of the cost that involves a gap is left out.  The three head
        markers must be present (they are the three highest points).

    Returns
    -------
    labels : (P,) int ndarray
        Index into :data:`~common.conventions.MARKERS`, -1 for points left over.
    cost : float
        Mean squared z-score of the template segment lengths over the pairs
        present (lower is better; inf when no labelling was found).
    """
    if start_pose not in ("auto", "standing", "t-pose"):
        raise ValueError(f"start_pose must be auto|standing|t-pose, got {start_pose!r}")
    X = np.asarray(xyz_m, float)
    P = len(X)
    if X.ndim != 2 or P < M - max(int(max_missing), 0) or P > M + 2 or not np.isfinite(X).all():
        return np.full(P, -1), np.inf
    n_gap = max(M - P, 0)
    if n_gap:
        X = np.concatenate([X, np.full((n_gap, 3), np.nan)])
    gap = np.arange(len(X)) >= P
    Dm = np.linalg.norm(X[:, None] - X[None], axis=2)  # (P + gaps) squared, NaN for gaps
    Z = X[:, 2]
    order = np.argsort(-X[:P, 2])  # real points, highest first
    scale = float(np.mean(X[order[:3], 2])) / 1.67
    tmpl = {(a, b): scale * float(np.linalg.norm(TEMPLATE_XYZ[MI[a]] - TEMPLATE_XYZ[MI[b]]))
            for a, b in RIGID}
    sig = 0.04 * max(scale, 0.5)
    wide = 1  # beam widening for gaps (tried 2: slower, no more right labellings)

    def ranks(free) -> np.ndarray:
        rk = np.full(len(X), -1)
        g = sorted(i for i in free if gap[i])
        rk[g] = np.arange(len(g))
        return rk

    best = (np.inf, None)
    head = order[:3]
    # FHEAD is opposite the widest edge of the head triangle (LHEAD-RHEAD, the head's width)
    opp = np.array([np.linalg.norm(X[head[(f + 1) % 3]] - X[head[(f + 2) % 3]]) for f in range(3)])
    fs = [f for f in np.argsort(-opp) if opp.max() - opp[f] < 0.01]
    gaps_all = np.flatnonzero(gap).tolist()
    for f in fs:
        F = head[f]
        a, b = [head[i] for i in range(3) if i != f]
        mid = 0.5 * (X[a] + X[b])
        fwd = X[F] - mid
        fwd[2] = 0
        if np.linalg.norm(fwd) < 1e-6:
            continue
        fwd /= np.linalg.norm(fwd)
        left = np.cross([0, 0, 1.0], fwd)
        L, R = (a, b) if (X[a] - mid) @ left > 0 else (b, a)
        hc = sum(((np.linalg.norm(X[p] - X[q]) - tmpl[(na, nb)]) / sig) ** 2
                 for (na, nb), (p, q) in zip(RIGID[:3], ((F, L), (F, R), (L, R))))
        center = mid
        rest = [int(i) for i in order if i not in (F, L, R)]
        # neck and shoulders (NECK, LSHO, RSHO) among the highest of the rest; never gaps:
        # the limb chains hang from them, and a gap there lets the whole body slide up
        top = np.array(rest[:7])
        pp = top[_perms(len(top), 3)]
        pp = pp[_gaps_canonical(pp, ranks(top))]
        lat = (X[pp] - center) @ left
        pp = pp[~(lat[:, 1] <= 0) & ~(lat[:, 2] >= 0)]  # left shoulder left, right right
        Xn, Xl, Xr = X[pp[:, 0]], X[pp[:, 1]], X[pp[:, 2]]
        uc_all = _z2(_d(Xn, Xl), tmpl[("NECK", "LSHO")], sig) \
            + _z2(_d(Xn, Xr), tmpl[("NECK", "RSHO")], sig) \
            + _z2(_d(Xl, Xr), tmpl[("LSHO", "RSHO")], sig)
        uc_all += 4.0 * ((Xn - center) @ fwd > 0.02)  # the neck is behind the head's centre
        for u in np.argsort(uc_all, kind="stable")[:3 * wide]:
            n_, ls, rs = (int(v) for v in pp[u])
            uc = float(uc_all[u])
            a2 = {"FHEAD": F, "LHEAD": L, "RHEAD": R, "NECK": n_, "LSHO": ls, "RSHO": rs}
            rest2 = np.array([i for i in rest + gaps_all if i not in (n_, ls, rs)])
            # the trunk's reference point and directions, from what is present
            if not gap[n_]:
                torso = X[n_]
            elif not (gap[ls] or gap[rs]):
                torso = 0.5 * (X[ls] + X[rs])
            else:
                torso = center
            if not (gap[ls] or gap[rs]):
                left_t = X[ls] - X[rs]
                left_t[2] = 0
                left_t /= max(np.linalg.norm(left_t), 1e-9)
            else:
                left_t = left
            fwd_t = np.cross(left_t, [0, 0, 1.0])  # the trunk's forward direction
            latv = (X - torso) @ left  # lateral offset of every point (NaN for gaps)
            # arms: ordered (LELB, LWRI, RELB, RWRI) over the rest, vectorized; distances
            # and heights are looked up in the frame's distance matrix
            idx = rest2[_perms(len(rest2), 4)]
            if n_gap:
                idx = idx[_gaps_canonical(idx, ranks(rest2))]
            i0, i1, i2, i3 = idx.T
            c = _z2(Dm[i0, ls], tmpl[("LSHO", "LELB")], sig)
            c += _z2(Dm[i1, i0], tmpl[("LELB", "LWRI")], sig)
            c += _z2(Dm[i2, rs], tmpl[("RSHO", "RELB")], sig)
            c += _z2(Dm[i3, i2], tmpl[("RELB", "RWRI")], sig)
            if n_gap:  # the shoulder-wrist distance depends on the elbow angle: loose
                c += _skip(Dm, gap, ls, i0, i1, scale * _tdist("LSHO", "LWRI"), 3 * sig)
                c += _skip(Dm, gap, rs, i2, i3, scale * _tdist("RSHO", "RWRI"), 3 * sig)
            c += 4.0 * ((latv[i0] < 0).astype(float) + (latv[i2] > 0))
            c += 1.0 * ((latv[i1] < 0).astype(float) + (latv[i3] > 0))
            if start_pose == "standing":
                c += 4.0 * ((Z[i1] > Z[i0]).astype(float) + (Z[i3] > Z[i2]))
            elif start_pose == "t-pose":
                zs = X[ls, 2] if not gap[ls] else X[rs, 2]
                c += np.nan_to_num(((Z[idx] - zs) / sig) ** 2).sum(axis=1)
            for k in _smallest(c, 10 * wide):
                a3 = dict(a2, LELB=idx[k, 0], LWRI=idx[k, 1], RELB=idx[k, 2], RWRI=idx[k, 3])
                used = set(idx[k].tolist())
                rest3 = np.array([i for i in rest2 if i not in used])
                if len(rest3) > 8:
                    rest3 = rest3[np.argsort(X[rest3, 2])[:8]]  # no gaps when P >= 18
                if len(rest3) < 8:
                    continue
                # hips and knees, then ankles and toes
                lp = _perms(len(rest3), 4)
                if n_gap:
                    lp = lp[_gaps_canonical(rest3[lp], ranks(rest3))]
                qi = rest3[lp]  # (n, 4): LHIP RHIP LKNE RKNE
                q0, q1, q2, q3 = qi.T
                cl = _z2(Dm[q0, q1], tmpl[("LHIP", "RHIP")], sig)
                cl += _z2(Dm[q0, ls], tmpl[("LSHO", "LHIP")], sig)
                cl += _z2(Dm[q1, rs], tmpl[("RSHO", "RHIP")], sig)
                cl += _z2(Dm[q0, q2], tmpl[("LHIP", "LKNE")], sig)
                cl += _z2(Dm[q1, q3], tmpl[("RHIP", "RKNE")], sig)
                if n_gap:
                    cl += _skip(Dm, gap, ls, q0, q2, scale * _tdist("LSHO", "LKNE"), 2 * sig)
                    cl += _skip(Dm, gap, rs, q1, q3, scale * _tdist("RSHO", "RKNE"), 2 * sig)
                cl += 4.0 * ((Z[q2] > Z[q0]).astype(float) + (Z[q3] > Z[q1]))
                cl += 4.0 * ((latv[q0] < 0).astype(float) + (latv[q1] > 0))
                cl += 1.0 * (latv[q2] < latv[q3])
                if n_gap:
                    cl += 4.0 * ((latv[q2] < 0).astype(float) + (latv[q3] > 0))
                for j in _smallest(cl, 3 * wide):
                    hk = rest3[lp[j]]
                    rest4 = np.array([i for i in rest3 if i not in set(hk.tolist())])
                    fp = _perms(len(rest4), 4)
                    if n_gap:
                        fp = fp[_gaps_canonical(rest4[fp], ranks(rest4))]
                    Fq = X[rest4[fp]]  # LANK RANK LTOE RTOE
                    cf = np.zeros(len(fp))
                    for s_, sd in enumerate("LR"):
                        kn = X[hk[2 + s_]]
                        an, to = Fq[:, s_], Fq[:, 2 + s_]
                        cf += _z2(_d(an, kn), tmpl[(sd + "KNE", sd + "ANK")], sig)
                        cf += _z2(_d(an, to), tmpl[(sd + "ANK", sd + "TOE")], sig)
                        cf += 4.0 * (an[:, 2] > kn[2])
                        cf += 16.0 * (((to - an) @ fwd_t) < 0)  # toes in front of the ankle
                        if n_gap:
                            fi = rest4[fp]
                            cf += _skip(Dm, gap, hk[s_], hk[2 + s_], fi[:, s_],
                                        scale * _tdist(sd + "HIP", sd + "ANK"), 2 * sig)
                            cf += _skip(Dm, gap, hk[2 + s_], fi[:, s_], fi[:, 2 + s_],
                                        scale * _tdist(sd + "KNE", sd + "TOE"), sig)
                    latf = (Fq - torso) @ left
                    cf += 1.0 * ((latf[:, 0] < latf[:, 1]).astype(float) + (latf[:, 2] < latf[:, 3]))
                    if n_gap:  # the pair order is undefined with a gap: each foot on its side
                        cf += 4.0 * ((latf[:, 0] < 0).astype(float) + (latf[:, 1] > 0)
                                     + (latf[:, 2] < 0) + (latf[:, 3] > 0))
                    k2 = int(np.argmin(cf))
                    total = hc + uc + c[k] + cl[j] + cf[k2]
                    if total < best[0]:
                        a4 = dict(a3)
                        for name, q in zip(("LHIP", "RHIP", "LKNE", "RKNE"), hk):
                            a4[name] = q
                        for name, q in zip(("LANK", "RANK", "LTOE", "RTOE"), rest4[fp[k2]]):
                            a4[name] = q
                        best = (total, a4)
    if best[1] is None:
        return np.full(P, -1), np.inf
    out = np.full(P, -1)
    for name, i in best[1].items():
        if i < P:
            out[i] = MI[name]
    if n_gap:
        a4 = best[1]
        # the neck and shoulders are the next-highest points after the head: when one of them
        # is the missing marker, an elbow takes its place and the block spreads vertically
        up = [a4["NECK"], a4["LSHO"], a4["RSHO"]]
        zs = X[up, 2]
        if zs.max() - zs.min() > UPPER_SPREAD * scale or set(order[3:6].tolist()) != set(up):
            return np.full(P, -1), np.inf
        # in a limb chain with a gap, the points next to it and beyond it are left unlabelled
        # (a lone wrist may be the elbow, a lone ankle the toe): their threads are labelled
        # later from the distance statistics, with the chain's first points as partners
        for chain in CHAINS:
            g = [k for k, n in enumerate(chain) if a4[n] >= P]
            if g:
                for n in chain[max(g[0] - 1, 0):]:
                    if a4[n] < P:
                        out[a4[n]] = -1
    return out, best[0] / len(RIGID)


_LR = np.array(LR_PAIRS, dtype=np.int64)
#: the foot labels (ankles and toes): a lone one is told from the other only by geometry
_FOOT = frozenset(MI[n] for n in ("LANK", "RANK", "LTOE", "RTOE"))


class _FrameCache:
    """Per-frame quantities of :meth:`Labeller.step`, computed once and only when needed.

    ``dist``: distances between every two points of the frame (the same arithmetic as
    :meth:`Labeller._costs` and :meth:`LabelState.add`, so the same values);
    ``costs``: many :meth:`Labeller._costs` queries at once.
    """

    def __init__(self, labeller: "Labeller", xyz: np.ndarray):
        self.lr = labeller
        self.xyz = xyz
        self._dist = None

    @property
    def dist(self) -> np.ndarray:
        if self._dist is None:
            self._dist = _lk.pair_dist(np.ascontiguousarray(self.xyz, dtype=float))
        return self._dist

    def costs(self, pts: np.ndarray, cand: np.ndarray, kn: np.ndarray, excl, lab: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """Cost of points as candidate labels, many queries at once.

        Query q: the points ``pts[q]`` (U of them) as label ``cand[q]``, with partners the
        points ``kn`` (labelled: ``lab[kn]``) except those where ``excl[q]`` (None: none
        excluded).  Returns the costs (Q, U) and whether each query used mirrored
        statistics (Q,) — what :meth:`Labeller._costs` gives per query, the same values
        (:func:`~reconstruct_node._label_kernels.query_costs`: each query's partner
        statistics gathered and compacted as there, the most rigid picked as its stable
        ``np.argsort`` picks them).
        """
        r = self.lr.rules
        st = self.lr.state
        pts = np.array(pts, dtype=np.int64, order="C")  # a copy: never a read-only view
        Q, U = pts.shape
        out = np.full((Q, U), np.inf)
        bor = np.zeros(Q, bool)
        K = len(kn)
        if K == 0 or Q == 0:
            return out, bor
        if excl is None:
            excl = np.zeros((Q, K), bool)
        _lk.query_costs(self.dist, pts, np.asarray(cand, dtype=np.int64),
                        np.asarray(kn, dtype=np.int64), np.asarray(lab, dtype=np.int64),
                        np.ascontiguousarray(excl),
                        MIRROR, st.n, st.s1, st.s2, float(r.std_floor_m), float(r.min_samples),
                        int(r.partners), out, bor)
        return out, bor


@dataclass
class LabelState:
    """Per-thread labels and inter-marker distance statistics."""

    label_of: dict = field(default_factory=dict)  # thread -> marker index
    n: np.ndarray = field(default_factory=lambda: np.zeros((M, M)))
    s1: np.ndarray = field(default_factory=lambda: np.zeros((M, M)))
    s2: np.ndarray = field(default_factory=lambda: np.zeros((M, M)))
    events: list = field(default_factory=list)
    initialized: bool = False

    def add(self, lab: np.ndarray, xyz: np.ndarray) -> None:
        if len(lab) < 2:
            return
        d = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
        ix = np.ix_(lab, lab)
        self.n[ix] += 1
        self.s1[ix] += d
        self.s2[ix] += d * d

    def mean_std(self, floor: float) -> tuple[np.ndarray, np.ndarray]:
        with np.errstate(invalid="ignore", divide="ignore"):
            mu = self.s1 / self.n
            var = self.s2 / self.n - mu * mu
        sd = np.sqrt(np.maximum(np.nan_to_num(var), 0.0))
        return mu, np.maximum(sd, floor)


class Labeller:
    """Frame-by-frame labelling of threads (live, or one direction of an offline sweep)."""

    def __init__(self, rules: LabelRules | None = None, state: LabelState | None = None,
                 start_pose: str = "auto"):
        self.rules = rules or LabelRules()
        self.state = state or LabelState()
        self.start_pose = start_pose
        self._swap_run = np.zeros(len(LR_PAIRS), np.int64)
        self._mirror_run = np.zeros(len(LR_PAIRS), np.int64)  # per pair: tests in a row
        self._ev = np.zeros((2 * len(LR_PAIRS), 5), np.int64)  # finish_step's repairs
        self._evc = np.zeros((2 * len(LR_PAIRS), 2))
        self._mirror_of = None  # the state the runs are of (the live node may replace it)
        self._last_try = None
        self._pending = None  # (frame, {thread: label}) of a labelling with gaps to confirm
        self._last_try_full = None
        self._foot_ev: dict = {}  # lone foot thread -> [frames, at the shank's length, off it]
        _lk.warm_up()  # the step's kernels compiled / loaded now, not on a live frame

    def try_init(self, t: int, tids: np.ndarray, xyz: np.ndarray, confirmed: bool = False,
                 result: tuple | None = None) -> bool:
        """Initial labelling from the anatomy of frame t (18 points, or fewer: see below).

        A frame with all markers is labelled at once.  A frame missing up to
        ``init_missing`` markers gives a *proposal* (its gapped limb chains
        unlabelled); it is accepted when the anatomical labelling of a later
        frame (full or not) labels at least ``init_agree`` of the same threads
        alike and none differently; otherwise the later one becomes the proposal.
        ``confirmed``: the caller checked the frame already (offline, against
        later frames): accept a labelling with gaps at once.
        """
        r = self.rules
        # ``result``: the (labels, cost) of anatomy_labels already computed for this frame (the
        # live node runs the search in a worker process)
        lab, cost = result if result is not None else anatomy_labels(xyz, self.start_pose,
                                                                     r.init_missing)
        if not cost < r.init_max_cost:
            self._pending = None
            return False
        st = self.state
        new = {int(tids[p]): int(lab[p]) for p in np.flatnonzero(lab >= 0)}
        full = len(tids) >= M
        if not full and not confirmed:
            prev = self._pending
            self._pending = (int(t), new)
            if prev is None or prev[0] >= t:
                st.events.append({"frame": int(t), "event": "initial_proposal",
                                  "labels": len(new), "cost": float(cost)})
                return False
            common = set(prev[1]) & set(new)
            if any(prev[1][u] != new[u] for u in common) or len(common) < r.init_agree:
                st.events.append({"frame": int(t), "event": "initial_proposal",
                                  "labels": len(new), "cost": float(cost)})
                return False
            # threads only the proposal labelled keep its labels where the label is free
            taken = set(new.values())
            for u, L in prev[1].items():
                if u not in new and L not in taken:
                    new[u] = L
                    taken.add(L)
        for u, L in new.items():
            st.label_of[u] = L
        st.initialized = True
        self._pending = None
        st.events.append({"frame": int(t), "event": "initial", "cost": float(cost),
                          "labels": len(new), "partial": not full})
        return True

    def _costs(self, xyz_u: np.ndarray, cand: list[int], lab: np.ndarray, xyz: np.ndarray,
               mu, sd, exclude=()) -> np.ndarray:
        """Cost (U, len(cand)) of new points as each candidate label.

        The per-candidate reference of the step's batched :meth:`_FrameCache.costs`
        (tests compare them); ``self._borrowed``: which costs used mirrored statistics.
        """
        r = self.rules
        st = self.state
        keep = np.array([l_ not in exclude for l_ in lab.tolist()], bool)
        lab, xyz = lab[keep], xyz[keep]
        out = np.full((len(xyz_u), len(cand)), np.inf)
        self._borrowed = np.zeros(out.shape, bool)  # the cost used mirrored statistics
        if len(lab) == 0:
            return out
        d = np.linalg.norm(xyz_u[:, None] - xyz[None], axis=2)  # (U, K)
        for j, L in enumerate(cand):
            # a pair seen too rarely borrows the statistics of its mirror image (the body is
            # left/right symmetric): a marker hidden early in the take (few samples) can still
            # be told from its mirror label when its thread comes back
            own = st.n[L, lab] >= r.min_samples
            mir = ~own & (st.n[MIRROR[L], MIRROR[lab]] >= r.min_samples)
            ok = own | mir
            if not ok.any():
                continue
            m_ = np.where(own, mu[L, lab], mu[MIRROR[L], MIRROR[lab]])[ok]
            s = np.where(own, sd[L, lab], sd[MIRROR[L], MIRROR[lab]])[ok]
            pick = np.argsort(s, kind="stable")[:r.partners]
            z = (d[:, ok][:, pick] - m_[pick]) / s[pick]
            out[:, j] = (z * z).mean(axis=1)
            self._borrowed[:, j] = mir[ok][pick].any()
        return out

    def step(self, t: int, tids: np.ndarray, xyz: np.ndarray) -> np.ndarray:
        """Label (P,) of each point of frame t (-1 = unlabelled)."""
        r = self.rules
        st = self.state
        tids = np.asarray(tids)
        P = len(tids)
        if not st.initialized:
            # the anatomical search costs tens of ms: try it on at most one frame in init_every
            # attempts on full frames and on frames with gaps are throttled apart, so that a
            # proposal never delays the labelling of the next full frame
            full = P >= M
            last = self._last_try_full if full else self._last_try
            every = r.init_every if full or self._pending is None else r.init_confirm
            due = last is None or t - last >= every or t < last
            if P < M - r.init_missing or P > M + 2 or not due:
                return np.full(P, -1)
            if full:
                self._last_try_full = t
            else:
                self._last_try = t
            if not self.try_init(t, tids, xyz):
                return np.full(P, -1)
        get = st.label_of.get
        labs = [get(u, -1) for u in tids.tolist()]
        lab = np.array(labs, dtype=np.int64)
        known = [L for L in labs if L >= 0]
        # duplicates and new threads are the rare frames: the usual one goes straight to
        # the swap tests and the statistics (one kernel)
        dup = len(set(known)) != len(known)
        if dup or len(known) < P:
            fr = _FrameCache(self, xyz)
            if dup:
                self._dedupe(t, tids, lab, fr)
            self._assign_new(t, tids, lab, fr)
        self._finish(t, tids, lab, xyz)
        return lab

    def _dedupe(self, t: int, tids: np.ndarray, lab: np.ndarray, fr: "_FrameCache") -> None:
        """Two present threads with one label: keep the better fit (in label order)."""
        st = self.state
        known = lab >= 0
        if not known.any():
            return
        counts = np.bincount(lab[known], minlength=M)
        for L in np.flatnonzero(counts > 1):
            who = np.flatnonzero(lab == L)
            others = np.flatnonzero(lab >= 0)
            excl = np.isin(others, who)[None]
            c = fr.costs(who[None], np.array([L]), others, excl, lab)[0][0]
            best = who[int(np.argmin(c))]
            for p in who:
                if p != best:
                    st.label_of.pop(int(tids[p]), None)
                    lab[p] = -1
            st.events.append({"frame": int(t), "event": "duplicate", "label": MARKERS[L]})

    def _assign_new(self, t: int, tids: np.ndarray, lab: np.ndarray, fr: "_FrameCache") -> None:
        """New threads get the free label of best fit (minimum-cost assignment with a margin)."""
        r = self.rules
        st = self.state
        # cost (U, len(free)); bor: per free label (the costs as _FrameCache.costs gives them)
        new, free, cost, fin, bor = _lk.new_label_costs(
            np.ascontiguousarray(fr.xyz, dtype=float), lab, MIRROR, st.n, st.s1, st.s2,
            float(r.std_floor_m), float(r.min_samples), int(r.partners))
        if not len(new) or not len(free):
            return
        rows, cols = linear_sum_assignment(fin)
        acc = []
        for i, j in zip(rows, cols):
            c = cost[i, j]
            if not c < (r.mirror_max_cost if bor[j] else r.max_cost):
                continue
            alt = np.delete(cost[i], j)
            if alt.size and alt.min() < r.margin * c:
                continue
            acc.append((i, j, c))
            lab[new[i]] = int(free[j])
        if r.foot_geometry and acc:
            bad = self._foot_refused(lab, fr.xyz, [new[i] for i, _, _ in acc], tids)
            for p in bad:
                lab[p] = -1
            acc = [a for a in acc if new[a[0]] not in bad]
        for i, j, c in acc:
            L = int(free[j])
            st.label_of[int(tids[new[i]])] = L
            st.events.append({"frame": int(t), "event": "label", "label": MARKERS[L],
                              "thread": int(tids[new[i]]), "cost": float(c)})

    def _stat(self, a: int, b: int):
        """Mean and standard deviation of the a-b distance: own statistics, else mirrored
        (as the costs), None when neither has min_samples."""
        r = self.rules
        st = self.state
        for x, y in ((a, b), (MIRROR[a], MIRROR[b])):
            n = st.n[x, y]
            if n >= r.min_samples:
                mu = st.s1[x, y] / n
                sd = np.sqrt(max(st.s2[x, y] / n - mu * mu, 0.0))
                return mu, max(sd, r.std_floor_m)
        return None

    def _knee_test(self, u: int, L: int, A: int, K: int, d: float) -> bool:
        """A lone foot point (thread u) as foot label L, from its distance d to the knee K
        over the frames it has been a foot candidate: the knee-ankle distance is rigid (the
        shank), the knee-toe distance changes with the ankle angle.  The ankle label A is
        accepted once the point kept the shank's distance (|z| <= 3, own or mirrored
        statistics) in each of ``foot_frames`` frames; the toe once it was clearly off it
        (|z| > 5) in 3 frames and is off it now (|z| > 3).  (The short-window knee-toe
        statistics are no test: their spread is far below the toe's over a gait cycle.)"""
        r = self.rules
        sa = self._stat(K, A)
        if sa is None:
            return False
        z = abs(d - sa[0]) / sa[1]
        acc = self._foot_ev.pop(u, None) or [0, 0, 0]
        self._foot_ev[u] = acc  # most recent last
        while len(self._foot_ev) > 64:
            self._foot_ev.pop(next(iter(self._foot_ev)))
        acc[0] += 1
        acc[1] += z <= 3.0
        acc[2] += z > 5.0
        if L == A:
            return acc[0] >= r.foot_frames and acc[1] == acc[0]
        return acc[2] >= 3 and z > 3.0

    def _foot_refused(self, lab: np.ndarray, xyz: np.ndarray, newly, tids) -> set:
        """Points just given a foot label not yet established whose geometry disagrees
        (``foot_geometry`` in :class:`LabelRules`; ``newly``: the points assigned this frame,
        already in ``lab``)."""
        r = self.rules
        st = self.state
        newly = [p for p in newly if int(lab[p]) in _FOOT
                 and st.n[int(lab[p]), int(lab[p])] < r.min_samples]
        if not newly:  # the usual case: the geometry below is not needed
            return set()
        pos = np.full(M, -1)
        ok = lab >= 0
        pos[lab[ok]] = np.flatnonzero(ok)
        fwd = None
        for a, b in (("LSHO", "RSHO"), ("LHIP", "RHIP")):
            if pos[MI[a]] >= 0 and pos[MI[b]] >= 0:
                lv = xyz[pos[MI[a]]] - xyz[pos[MI[b]]]
                lv = np.array([lv[0], lv[1], 0.0])
                if np.linalg.norm(lv) > 1e-6:
                    fwd = np.cross(lv / np.linalg.norm(lv), [0.0, 0.0, 1.0])
                    break
        bad = set()
        for p in newly:
            L = int(lab[p])
            if L not in _FOOT or st.n[L, L] >= r.min_samples:
                continue
            s_ = MARKERS[L][0]
            A, T, K = MI[s_ + "ANK"], MI[s_ + "TOE"], MI[s_ + "KNE"]
            O = T if L == A else A
            if pos[O] < 0 and st.n[O, O] >= r.min_samples:
                continue  # O's own statistics were in the assignment: not the ambiguity
            if pos[O] >= 0:
                pa, pt = xyz[pos[A]], xyz[pos[T]]
                good = fwd is not None and (pt - pa) @ fwd > 0 \
                    and pt[2] < pa[2] + r.foot_rise_m
            elif pos[K] >= 0 and xyz[p, 2] < xyz[pos[K], 2]:
                good = self._knee_test(int(tids[p]), L, A, K,
                                       float(np.linalg.norm(xyz[p] - xyz[pos[K]])))
            else:
                good = False
            if not good:
                bad.add(int(p))
        return bad

    def _finish(self, t: int, tids: np.ndarray, lab: np.ndarray, xyz: np.ndarray) -> None:
        """Left/right swaps (every ``swap_every`` frames), then the frame's distance
        statistics: :func:`~reconstruct_node._label_kernels.finish_step`, one call.

        Swap test: each L/R pair present against its swap, in order, the later pairs
        against the repaired labels.  With ``mirror_relabel``, each pair with one label
        present against the free mirror label (:meth:`_apply_repairs`: a thread that took
        the wrong side while the other side's marker is hidden).
        """
        r = self.rules
        st = self.state
        swaps = t % r.swap_every == 0
        mirror = swaps and r.mirror_relabel
        if mirror and self._mirror_of is not st:  # the live node may replace the state
            self._mirror_run[:] = 0
            self._mirror_of = st
        ev, evc = self._ev, self._evc
        nev = _lk.finish_step(np.ascontiguousarray(xyz, dtype=float), lab, swaps, mirror, _LR,
                              MIRROR, st.n, st.s1, st.s2, float(r.std_floor_m),
                              float(r.min_samples), int(r.partners), float(r.swap_factor),
                              int(r.swap_frames), float(r.max_cost), self._swap_run,
                              self._mirror_run, ev, evc)
        if nev:
            self._apply_repairs(t, tids, ev[:nev].tolist(), evc[:nev].tolist())

    def _apply_repairs(self, t: int, tids: np.ndarray, ev: list, evc: list) -> None:
        """The threads' labels and the events of the swaps and mirror relabels that
        :func:`~reconstruct_node._label_kernels.finish_step` repaired in ``lab``.

        Mirror test: the swap test needs both labels present; a thread labelled with the
        wrong side while its true label is free (that marker's own thread occluded or
        ended) would keep it.  Its cost as its label is compared with its cost as the
        mirror label (partners: the other labelled points), if that label is established
        (labelled in ``min_samples`` frames: its own statistics say where it belongs).
        """
        st = self.state
        for (code, k, p, q, y), (cur, alt) in zip(ev, evc):
            if code == _lk.EV_SWAP:
                a, b = LR_PAIRS[k]
                st.label_of[int(tids[p])], st.label_of[int(tids[q])] = b, a
                st.events.append({"frame": int(t), "event": "swap",
                                  "labels": [MARKERS[a], MARKERS[b]]})
            else:
                u = int(tids[p])
                st.label_of[u] = y
                st.events.append({"frame": int(t), "event": "mirror", "thread": u,
                                  "labels": [MARKERS[q], MARKERS[y]],
                                  "cost": float(cur), "mirror_cost": float(alt)})


@dataclass
class SequenceLabels:
    """Offline labelling result: label of every point of every frame."""

    label_of_point: list  # over T of (P,) int arrays
    events: list
    init_frame: int


def canonical_tids(frames) -> list[np.ndarray]:
    """Thread ids of every frame mapped through all later merges (one id per marker identity)."""
    parent: dict[int, int] = {}

    def find(u):
        while u in parent:
            u = parent[u]
        return u

    for fr in frames:
        for keep, gone in fr.merged:
            a, b = find(keep), find(gone)
            if a != b:
                parent[b] = a
    return [np.array([find(int(u)) for u in fr.tids], dtype=np.int64) for fr in frames]


def _consistent_init(frames, tids, t, start_pose, rules, checks=(3, 6, 9), missing: int = 0
                     ) -> bool:
    """Whether the anatomical labelling of frame t agrees with the one of later frames.

    ``missing``: markers frame t and the check frames may miss (anatomy with gaps).
    """
    lab, cost = anatomy_labels(frames[t].xyz_m, start_pose, missing)
    if not cost < rules.init_max_cost:
        return False
    ref = {int(u): int(L) for u, L in zip(tids[t], lab) if L >= 0}
    agree = 0
    for k in checks:
        if t + k >= len(frames) or len(tids[t + k]) < M - missing:
            continue
        lab2, c2 = anatomy_labels(frames[t + k].xyz_m, start_pose, missing)
        if not c2 < rules.init_max_cost:
            return False
        for u, L in zip(tids[t + k], lab2):
            if int(u) in ref and L >= 0 and ref[int(u)] != int(L):
                return False
        agree += 1
    return agree >= 1 or t + max(checks) >= len(frames)


def label_sequence(frames, rules: LabelRules | None = None, start_pose: str = "auto"
                   ) -> SequenceLabels:
    """Label a whole take: initial labelling at the first frame it succeeds, then both ways."""
    rules = rules or LabelRules()
    T = len(frames)
    tids = canonical_tids(frames)
    out = [np.full(len(fr.tids), -1, dtype=np.int64) for fr in frames]
    st = LabelState()
    fwd = Labeller(rules, st, start_pose)
    t_init = -1
    for t in range(T):
        if len(tids[t]) >= M and _consistent_init(frames, tids, t, start_pose, rules) \
                and fwd.try_init(t, tids[t], frames[t].xyz_m):
            t_init = t
            break
    if t_init < 0 and rules.init_missing > 0:
        # no frame of the take has every marker: the anatomy with gaps, checked against
        # later frames; the gapped chains are labelled from the statistics afterwards
        tries = 0
        for t in range(T):
            if tries >= 200:  # each try is a few anatomical searches
                break
            if M - rules.init_missing <= len(tids[t]) \
                    and (tries := tries + 1) \
                    and _consistent_init(frames, tids, t, start_pose, rules,
                                         missing=rules.init_missing) \
                    and fwd.try_init(t, tids[t], frames[t].xyz_m, confirmed=True):
                t_init = t
                break
    if t_init < 0:
        return SequenceLabels(out, [{"frame": -1, "event": "no initial labelling"}], -1)
    for t in range(t_init, T):
        out[t] = fwd.step(t, tids[t], frames[t].xyz_m)
    bwd = Labeller(rules, st, start_pose)
    for t in range(t_init - 1, -1, -1):
        out[t] = bwd.step(t, tids[t], frames[t].xyz_m)
    # a thread's final label holds for its whole life (swaps repair earlier frames too)
    for t in range(T):
        out[t] = np.array([st.label_of.get(int(u), -1) for u in tids[t]], dtype=np.int64)
        lab = out[t]
        if (lab >= 0).sum() != len(np.unique(lab[lab >= 0])):
            seen = set()
            for p, L in enumerate(lab.tolist()):
                if L >= 0 and L in seen:
                    lab[p] = -1
                seen.add(L)
    return SequenceLabels(out, st.events, t_init)
