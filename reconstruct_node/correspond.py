"""Inter-camera correspondence of 2-D segments and 3-D points (thesis B.2.3).

Segments of different cameras that are the same marker are linked into
*threads* (the thesis's transitive closure of the ``matchedSegments`` matrix,
kept here as a union of segment sets).  Frame by frame (:meth:`Grouper.step`):

1. the segments present in the frame are grouped by the thread they already
   belong to: a thread with segments in two or more cameras is a 3-D
   candidate with that camera support (the thesis's first pass);
2. each candidate is triangulated (eq. B.28) and checked: a member whose ray
   passes farther than ``match_error_m`` from the point is expelled (a wrong
   earlier link cannot persist);
3. segments left alone in their thread are attached to a candidate when their
   ray passes within ``attach_m`` of its point, no other candidate or dot is
   within ``ambiguity_m`` and the *possible-segment-match* test passes over
   the overlap with a member (the group merge of Table B.1 for a candidate
   with established support);
4. lone segments of different cameras are paired by the possible-segment-match
   test — the reconstruction error (half the ray-to-ray distance, eq. B.34) of
   every frame of their overlap (a window of ``window`` frames around the
   current one: past only live, past and future offline) has a maximum below
   ``match_error_m`` (0.7 cm) — when the overlap has at least
   ``min_overlap`` frames, the mean error is below ``accept_m`` (0.3 cm) and
   the second-best partner is worse than ``ambiguity_m`` (1 cm) both ways
   (the thesis's safe selection); step 3 then extends the new pairs to
   maximal support.  Requiring agreement over many frames is what suppresses
   the ghosts of Fig. B.4: two markers coplanar with two camera centres in
   one frame are not coplanar over the whole overlap;
5. all candidates are triangulated, optionally refined by Gauss-Newton on the
   reprojection error, and reported with their residual (RMS ray distance,
   metres) and camera support bitmask.

Extensions beyond the thesis (each can be switched off in :class:`MatchRules`):
lone dots of three cameras whose rays meet within ``attach_m`` form a point in
one frame (``triple``; for markers so fast that their segments last a frame);
lone dots are attached to a thread's predicted position (``predict_m``); a
recently joined ray that makes a point jump farther than ``jump_m`` from its
thread's prediction is expelled; a two-view candidate whose ray another
candidate explains is freed (a Fig. B.4 ghost); duplicates of one marker
from disjoint camera sets are merged; a ray off by more than ``outlier_px``
(and 5 times the others) is left out of that frame's estimate.

Letters: C cameras, P points reconstructed in a frame.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._kernels import (any_pair_within, attach_select, build_candidates, check_geometry,
                       drop_outliers_nb, ghost_candidates, lone_ray_distances, predict_claims,
                       rays_point, refine_nview_nb, residual_support, safe_pairs_nb,
                       segments_conflict, table_append, table_compact,
                       triangulate_nview_nb, triple_candidates,
                       two_ray_error_matrix, two_ray_error_stats)
from .triangulate import point_ray_distance


def _tri(P, xy, mask=None):
    """:func:`triangulate_nview` through its numba kernel (same contract)."""
    xy = np.ascontiguousarray(xy, dtype=np.float64)
    ok = np.isfinite(xy).all(axis=2)
    if mask is not None:
        ok &= np.asarray(mask, bool)
    return triangulate_nview_nb(P, xy, np.ascontiguousarray(ok))


def _refine(P, xy, X, mask, weight, iterations=3):
    """:func:`refine_nview` through its numba kernel (same contract)."""
    xy = np.ascontiguousarray(xy, dtype=np.float64)
    m = np.ones(xy.shape[:2], bool) if mask is None else np.ascontiguousarray(mask, dtype=bool)
    w2 = np.ascontiguousarray(np.asarray(weight, float) ** 2)
    return refine_nview_nb(P, xy, np.ascontiguousarray(X, dtype=np.float64), m, w2, iterations)


@dataclass(frozen=True)
class MatchRules:
    """Thresholds of the correspondence stage (metres, frames)."""

    match_error_m: float = 0.007
    accept_m: float = 0.003
    ambiguity_m: float = 0.010
    attach_m: float = 0.0035
    min_overlap: int = 3
    window: int = 30
    refine: bool = True
    predict_m: float = 0.02  # 0 disables the attachment to predicted points
    local_window: int = 5
    jump_m: float = 0.04  # a point this far from its thread's prediction loses its newest ray
    triple: bool = True  # link lone dots of 3 cameras whose rays meet in one frame
    outlier_px: float = 0.6  # 0 disables leaving out disagreeing rays
    # two lone segments are linked only when their mean two-ray error over the overlap is
    # below this (ghost pairs of the 160-degree arc: 0.9-2.8 mm; true pairs at 0.1 px:
    # 99 % below 0.8 mm); 0 disables (accept_m alone)
    pair_accept_m: float = 0.0012

    @classmethod
    def from_config(cls, sec) -> "MatchRules":
        """Rules of a :class:`common.config.ReconstructSection` (missing keys: defaults)."""
        names = {"match_error_m": "match_error_m", "accept_error_m": "accept_m",
                 "ambiguity_m": "ambiguity_m", "attach_m": "attach_m",
                 "min_overlap_frames": "min_overlap", "match_window": "window",
                 "refine": "refine", "predict_m": "predict_m", "outlier_px": "outlier_px",
                 "jump_m": "jump_m", "triple_views": "triple",
                 "pair_accept_m": "pair_accept_m"}
        kw = {f: getattr(sec, k) for k, f in names.items() if hasattr(sec, k)}
        return cls(**kw)


class _Rows:
    """Read-only mapping segment id -> its rows ``(n, k)`` so far (a view of the table's pool
    of ``k`` columns): ``SegmentTable.dirs`` and ``SegmentTable.xy``.  A view holds its
    values until the table's second :meth:`~SegmentTable.forget_before` that compacts (the
    pool it is in becomes the target of that compaction): use it within the frame."""

    __slots__ = ("_tab", "_col")

    def __init__(self, tab: "SegmentTable", col: str):
        self._tab, self._col = tab, col

    def __getitem__(self, s: int) -> np.ndarray:
        tab = self._tab
        if s not in tab.t0:
            raise KeyError(s)
        o = int(tab.off_a[s])
        return getattr(tab, self._col)[o:o + int(tab.n_a[s])]

    def get(self, s: int, default=None):
        return self[s] if s in self._tab.t0 else default

    def __contains__(self, s) -> bool:
        return s in self._tab.t0

    def __len__(self) -> int:
        return len(self._tab.t0)

    def __iter__(self):
        return iter(self._tab.t0)


class SegmentTable:
    """Every 2-D segment of every camera: camera, first frame and per-frame data.

    Per dot it keeps the normalized undistorted coordinates and the world ray
    direction (unit).  Live, segments grow as frames arrive; offline the
    table is filled for the whole take first, so that the overlap tests look
    ahead as the thesis's offline processing did.

    The rows live in two pools (``pool_xy (R, 2)``, ``pool_d (R, 3)``), each segment in a
    block of them that doubles (moving to the pool's top) when full, filled by one kernel
    per camera and frame (:func:`~reconstruct_node._kernels.table_append`; no Python object
    per dot); :attr:`dirs` and :attr:`xy` give a segment's rows as views of them.
    """

    def __init__(self):
        self.cam: dict[int, int] = {}
        self.t0: dict[int, int] = {}
        # camera, first frame, dot count, pool row of the block and its rows, by segment id
        # (ids are small, increasing, never reused), for the kernels: the same values as
        # cam and t0 for the segments in them
        self.cam_a = np.zeros(64, np.int64)
        self.t0_a = np.zeros(64, np.int64)
        self.n_a = np.zeros(64, np.int64)
        self.off_a = np.zeros(64, np.int64)
        self.cap_a = np.zeros(64, np.int64)
        self.pool_xy = np.zeros((1024, 2))
        self.pool_d = np.zeros((1024, 3))
        self._top = 0  # pool rows in use (by blocks, or left by forgotten or moved ones)
        self._spare = None  # the pools before the last compaction: the next one's target
        self.dirs = _Rows(self, "pool_d")
        self.xy = _Rows(self, "pool_xy")

    def add(self, t: int, cam: int, sids: np.ndarray, xy: np.ndarray, dirs: np.ndarray) -> None:
        ids = np.asarray(sids, np.int64)
        xy = np.ascontiguousarray(np.asarray(xy, np.float64).reshape(-1, 2))
        dirs = np.ascontiguousarray(np.asarray(dirs, np.float64).reshape(-1, 3))
        while True:
            top, n_new = table_append(ids, int(t), int(cam), xy, dirs, self.cam_a, self.t0_a,
                                      self.n_a, self.off_a, self.cap_a, self.pool_xy,
                                      self.pool_d, self._top)  # kernel
            if top >= 0:
                break
            if top == -1:  # an id beyond the id-indexed arrays
                cap = max(2 * len(self.n_a), int(ids.max()) + 1)
                for k in ("cam_a", "t0_a", "n_a", "off_a", "cap_a"):
                    a = getattr(self, k)
                    setattr(self, k, np.concatenate([a, np.zeros(cap - len(a), np.int64)]))
            else:  # the pool is too small
                cap = max(2 * len(self.pool_d), -2 - top)
                for k, w in (("pool_xy", 2), ("pool_d", 3)):
                    a = getattr(self, k)
                    setattr(self, k, np.concatenate([a, np.zeros((cap - len(a), w))]))
        self._top = top
        if n_new:
            T0, CAM = self.t0, self.cam
            for s in ids[self.n_a[ids] == 1].tolist():
                T0[s] = t
                CAM[s] = cam

    def t1(self, s: int) -> int:
        """Last frame of segment ``s`` so far."""
        return self.t0[s] + int(self.n_a[s]) - 1

    def dir_window(self, s: int, a: int, b: int) -> np.ndarray:
        """Ray directions (b - a + 1, 3) of frames a..b (inclusive, within the segment): a
        view of its rows in the pool."""
        o = int(self.off_a[s]) - self.t0[s]
        return self.pool_d[o + a:o + b + 1]

    def ended_before(self, t: int) -> list[int]:
        """Segments whose last frame is before ``t``."""
        if not self.t0:
            return []
        ids = np.fromiter(self.t0, np.int64, len(self.t0))
        return ids[self.t0_a[ids] + self.n_a[ids] - 1 < t].tolist()

    def forget_before(self, t: int, gone: list[int] | None = None) -> None:
        """Drop segments that ended before frame ``t`` (bounded memory live); ``gone``:
        :meth:`ended_before` of t when the caller has it already.  The pool is compacted
        (kernel :func:`~reconstruct_node._kernels.table_compact`) once less than half of
        its used rows belong to the remaining segments, into the pools the previous
        compaction left when they are large enough (no fresh memory to fault in)."""
        for s in (self.ended_before(t) if gone is None else gone):
            self.cam.pop(s, None)
            self.t0.pop(s, None)
        live = np.fromiter(self.t0, np.int64, len(self.t0))
        used = int(self.cap_a[live].sum())
        if self._top > 4096 and 2 * used < self._top:
            R = max(1024, 2 * used)
            spare = self._spare
            if spare is not None and len(spare[1]) >= R:
                new_xy, new_d = spare  # memory written before: no fresh pages to fault in
            else:
                new_xy, new_d = np.empty((R, 2)), np.empty((R, 3))
            self._top = table_compact(live, self.n_a, self.off_a, self.cap_a, self.pool_xy,
                                      self.pool_d, new_xy, new_d)
            self._spare = (self.pool_xy, self.pool_d)
            self.pool_xy, self.pool_d = new_xy, new_d


@dataclass
class FrameResult:
    """The 3-D points of one frame.

    Attributes
    ----------
    t : int
        Frame index.
    tids : (P,) int ndarray
        Thread of each point (its identity over time).
    xyz_m : (P, 3) ndarray
    residual_m : (P,) ndarray
        RMS distance from the point to its rays.
    support : (P,) int ndarray
        Camera bitmask (bit c = camera c of the calibration order).
    merged : list of (keep, gone)
        Threads merged during this frame (``gone`` is now ``keep``).
    """

    t: int
    tids: np.ndarray
    xyz_m: np.ndarray
    residual_m: np.ndarray
    support: np.ndarray
    merged: list = field(default_factory=list)
    n_dots: int = 0
    n_lone: int = 0


class Grouper:
    """Frame-by-frame grouping of segments into threads and 3-D points."""

    def __init__(self, cameras, rules: MatchRules | None = None,
                 table: SegmentTable | None = None):
        self.cameras = list(cameras)
        self.rules = rules or MatchRules()
        self.table = table if table is not None else SegmentTable()
        self.C = len(self.cameras)
        self.Rt = np.stack([np.hstack([c.R, c.tvec[:, None]]) for c in self.cameras])
        self.centers = np.stack([c.center_m for c in self.cameras])
        self.f = np.array([0.5 * (c.fx + c.fy) for c in self.cameras])
        self.thread_of: dict[int, int] = {}
        self.members: dict[int, set] = {}
        self._marr: dict[int, np.ndarray] = {}  # members as arrays for _conflict, while unchanged
        self.point_frames: dict[int, set] = {}  # frames where a thread was a 3-D point
        self.history: dict[int, list] = {}  # thread -> its last (frame, xyz) points
        self.debug = False  # print rejected jumps
        self.verify = False  # check the candidate build's invariant (tests)
        self._next_tid = 0
        self._failed: dict[tuple, int] = {}  # pair -> frame of a definite failure
        self._pred = None  # (frame, tids, positions) of predicted(), while history is unchanged
        self.counters = {"pairs_tested": 0, "pairs_linked": 0, "attached": 0, "expelled": 0}

    # -- thread bookkeeping --------------------------------------------------
    def _new_thread(self, sid: int) -> int:
        tid = self._next_tid
        self._next_tid += 1
        self.thread_of[sid] = tid
        self.members[tid] = {sid}
        return tid

    def _detach(self, sid: int) -> int:
        old = self.thread_of.get(sid)
        if old is not None:
            self.members[old].discard(sid)
            self._marr.pop(old, None)
            if not self.members[old]:
                del self.members[old]
                self.point_frames.pop(old, None)
        return self._new_thread(sid)

    def _conflict(self, ta: int, tb: int) -> bool:
        """Whether threads ta and tb hold time-overlapping segments of one camera."""
        pa, pb = self.point_frames.get(ta), self.point_frames.get(tb)
        if pa and pb and not pa.isdisjoint(pb):
            return True  # both were 3-D points in one frame: different markers
        tab = self.table
        marr = self._marr
        A = marr.get(ta)
        if A is None:
            ma = self.members[ta]
            A = marr[ta] = np.fromiter(ma, np.int64, len(ma))
        B = marr.get(tb)
        if B is None:
            mb = self.members[tb]
            B = marr[tb] = np.fromiter(mb, np.int64, len(mb))
        # kernel (reference segments_conflict_ref: the former loop over the two sets)
        return segments_conflict(A, B, tab.cam_a, tab.t0_a, tab.n_a)

    def _merge(self, ta: int, tb: int, merged: list) -> int:
        if ta == tb:
            return ta
        keep, gone = (ta, tb) if len(self.members[ta]) >= len(self.members[tb]) else (tb, ta)
        for s in self.members[gone]:
            self.thread_of[s] = keep
        self.members[keep] |= self.members.pop(gone)
        ak, ag = self._marr.pop(keep, None), self._marr.pop(gone, None)
        if ak is not None and ag is not None:  # the union of two threads' (disjoint) members
            self._marr[keep] = np.concatenate([ak, ag])
        hg = self.history.pop(gone, None)
        keep_had = keep in self.history
        replaced = bool(hg) and (not keep_had or self.history[keep][-1][0] < hg[-1][0])
        if replaced:
            self.history[keep] = hg
        if self._pred is not None and (hg is not None or replaced):
            self._pred_merged(keep, gone, replaced, keep_had)
        pg = self.point_frames.pop(gone, None)
        if pg:
            self.point_frames.setdefault(keep, set()).update(pg)
        merged.append((keep, gone))
        return keep

    def _link(self, sid: int, target_tid: int, merged: list) -> int:
        """Put segment ``sid`` (with its thread when compatible) into ``target_tid``."""
        own = self.thread_of[sid]
        if own == target_tid:
            return own
        if self._conflict(own, target_tid):
            own = self._detach(sid)
            if self._conflict(own, target_tid):
                return -1
        return self._merge(target_tid, own, merged)

    def forget_before(self, t: int) -> None:
        """Drop segments ended before frame t, and thread state that only they held (live)."""
        tab = self.table
        gone = tab.ended_before(t)
        self._pred = None
        self._marr.clear()
        tab.forget_before(t, gone)
        for s in gone:
            tid = self.thread_of.pop(s, None)
            if tid is not None and tid in self.members:
                self.members[tid].discard(s)
                if not self.members[tid]:
                    del self.members[tid]
                    self.point_frames.pop(tid, None)
                    self.history.pop(tid, None)
        for tid, pf in self.point_frames.items():
            if pf and min(pf) < t:
                self.point_frames[tid] = {f for f in pf if f >= t}
        self._failed = {k: v for k, v in self._failed.items() if v >= t}

    # -- geometry ------------------------------------------------------------
    def pair_error(self, sa: int, sb: int, t: int, w: int | None = None
                   ) -> tuple[float, float, int]:
        """(max, mean, overlap frames) of the two-ray error of segments sa, sb around frame t."""
        tab = self.table
        w = self.rules.window if w is None else w
        T0, N = tab.t0, tab.n_a
        t0a, t0b = T0[sa], T0[sb]
        a = max(t0a, t0b, t - w)
        b = min(t0a + int(N[sa]) - 1, t0b + int(N[sb]) - 1, t + w)
        if b < a:
            return np.inf, np.inf, 0
        ca, cb = tab.cam[sa], tab.cam[sb]
        emax, emean = two_ray_error_stats(self.centers[ca], tab.dir_window(sa, a, b),
                                          self.centers[cb], tab.dir_window(sb, a, b))
        return float(emax), float(emean), b - a + 1

    def _triangulate(self, xy: np.ndarray, mask: np.ndarray, refine: bool,
                     X0: np.ndarray | None = None) -> np.ndarray:
        """B.28 points of candidates ``xy (C, P, 2)`` (``X0``: already known), refined and
        without outlier rays when ``refine``."""
        X = _tri(self.Rt, xy, mask) if X0 is None else X0
        if refine:
            X = _refine(self.Rt, xy, X, mask, self.f)
            if self.rules.outlier_px > 0:
                # kernel of :meth:`_drop_outliers` (the reference)
                X, nbad = drop_outliers_nb(self.Rt, np.ascontiguousarray(xy, dtype=np.float64),
                                           np.ascontiguousarray(mask, dtype=bool), X, self.f,
                                           float(self.rules.outlier_px))
                if nbad:
                    self.counters["outliers"] = self.counters.get("outliers", 0) + int(nbad)
        return X

    def reprojection_px(self, xy: np.ndarray, X: np.ndarray) -> np.ndarray:
        """Reprojection error (C, P) in (undistorted) pixels of points X (P, 3)."""
        p = np.einsum("cij,pj->cpi", self.Rt[:, :, :3], X) + self.Rt[:, None, :, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = p[..., :2] / p[..., 2:3]
        return np.linalg.norm(uv - xy, axis=2) * self.f[:, None]

    def _drop_outliers(self, xy, mask, X):
        """numpy reference of :func:`~reconstruct_node._kernels.drop_outliers_nb`.

        Leave out, for this frame, a member that disagrees with the other (>= 2) rays.

        A dot merged with another marker's or displaced by a stray blob still
        belongs to its segment; it is only left out of this frame's estimate
        when its reprojection error exceeds ``outlier_px`` and 4 times the RMS
        of the others.
        """
        n = mask.sum(axis=0)
        rows = np.flatnonzero(n >= 3)
        if not len(rows):
            return X
        e = self.reprojection_px(xy[:, rows], X[rows])
        e = np.where(mask[:, rows], e, np.nan)
        # only a ray already off by half the threshold can be off by all of it once left out
        keep = np.nanmax(e, axis=0) > 0.5 * self.rules.outlier_px
        if not keep.any():
            return X
        rows, e = rows[keep], e[:, keep]
        worst = np.nanargmax(np.nan_to_num(e, nan=-1), axis=0)
        # leave the worst ray out and see how far it is from the others' point
        m2 = mask[:, rows].copy()
        m2[worst, np.arange(len(rows))] = False
        Xo = _tri(self.Rt, xy[:, rows], m2)
        Xo = _refine(self.Rt, xy[:, rows], Xo, m2, self.f)
        eo = self.reprojection_px(xy[:, rows], Xo)
        e_out = eo[worst, np.arange(len(rows))]
        rest = np.sqrt(np.nanmean(np.where(m2, eo, np.nan) ** 2, axis=0))
        bad = (e_out > self.rules.outlier_px) & (e_out > 5 * rest)
        if not bad.any():
            return X
        X = X.copy()
        X[rows[bad]] = Xo[bad]
        self.counters["outliers"] = self.counters.get("outliers", 0) + int(bad.sum())
        return X

    # -- one frame -----------------------------------------------------------
    def step(self, t: int, sids: list[np.ndarray], xy: list[np.ndarray],
             dirs: list[np.ndarray]) -> FrameResult:
        """3-D points of frame ``t``.

        Parameters
        ----------
        t : int
        sids, xy, dirs : list over cameras of (N_c,), (N_c, 2), (N_c, 3)
            Segment id, normalized undistorted coordinates and world ray
            direction of every dot of the frame (already in :attr:`table`).
        """
        r = self.rules
        merged: list = []
        self._cur_xy = xy
        # present dots: sid -> (cam, k)
        where: dict[int, tuple[int, int]] = {}  # in row order of xy_all / d_all
        thread_of = self.thread_of
        for c in range(self.C):
            for k, s in enumerate(sids[c].tolist()):
                where[s] = (c, k)
                if s not in thread_of:
                    self._new_thread(s)
        n_dots = len(where)

        def groups():
            g: dict[int, dict[int, int]] = {}
            for s, (c, k) in where.items():
                tid = thread_of[s]
                d = g.get(tid)
                if d is None:
                    g[tid] = {c: s}
                elif c in d:  # two segments of one camera in a thread at once: split
                    other = d[c]
                    young = s if self.table.t0[s] >= self.table.t0[other] else other
                    if young == other:
                        d[c] = s
                    tid2 = self._detach(young)
                    g[tid2] = {c: young}
                else:
                    d[c] = s
            return g

        # every dot of the frame in one array (rows in the order of where)
        xy_all = np.concatenate([np.asarray(a, float).reshape(-1, 2) for a in xy])
        d_all = np.concatenate([np.asarray(a, float).reshape(-1, 3) for a in dirs])
        row_sid = list(where)  # the frame's segments in row order
        row_cam = np.repeat(np.arange(self.C, dtype=np.int64), [len(a) for a in sids])
        self._row = dict(zip(row_sid, range(n_dots)))
        self._xy_all, self._d_all, self._row_cam = xy_all, d_all, row_cam
        # segments started lately (the table has this frame's dots already: t0_a is their t0)
        started_row = self.table.t0_a[np.array(row_sid, np.int64)] >= t - 3
        # B.28 of the candidates triangulated so far this frame, by their dots' rows (ckeys,
        # -1 where a camera has none): a candidate unchanged since the last check is not
        # triangulated again
        cache = [np.full((max(16, n_dots), self.C), -1, np.int64), np.empty((max(16, n_dots), 3)),
                 0]

        def build(tids: list[int], g: dict):
            """Candidate arrays X, D, mask of threads ``tids`` and which may have jumped (kernel
            :func:`~reconstruct_node._kernels.build_candidates`): a candidate's dots are the
            frame's dots of its thread (``g[tid]`` is exactly those for a candidate)."""
            ckeys, cX, nc = cache
            P = len(tids)
            if nc + P > len(ckeys):
                cap = 2 * (nc + P)
                ckeys = np.concatenate([ckeys, np.full((cap - len(ckeys), self.C), -1, np.int64)])
                cX = np.concatenate([cX, np.empty((cap - len(cX), 3))])
            row_tid = np.array([thread_of[s] for s in row_sid], np.int64)
            if self.verify:  # tests: a candidate's dots by thread_of are those of g
                for tid in tids:
                    by_g = sorted(self._row[s] for s in g[tid].values())
                    assert np.flatnonzero(row_tid == tid).tolist() == by_g, (t, tid)
            X, D, mask, held, recent, X0, nc = build_candidates(
                self.C, np.array(tids, np.int64), row_tid, row_cam, started_row, pred_tids,
                xy_all, d_all, self.Rt, ckeys, cX, nc)
            cache[:] = [ckeys, cX, nc]
            self._held = held
            return X, D, mask, recent.tolist(), X0

        def check(tids: list[int], g: dict, refine: bool):
            """Triangulate candidates, expelling bad members; returns (tids, X, D, xyz)."""
            for _ in range(3):
                X, D, mask, recent, X0 = build(tids, g)
                xyz = self._triangulate(X, mask, refine, X0)
                # ray-point distances (inf behind the camera) and the members too far
                dist, bad = check_geometry(self.centers, self.Rt, D, xyz, mask, r.match_error_m)
                badrow = bad.any(axis=0)
                jump = np.zeros(len(tids), bool)
                if r.jump_m > 0 and pred:
                    for p in recent:
                        tid = tids[p]
                        q = pred[tid]
                        if not np.linalg.norm(xyz[p] - q) < r.jump_m:
                            jump[p] = True
                            if self.debug:
                                print("jump", t, tid, np.linalg.norm(xyz[p] - q), dict(g[tid]),
                                      self.history.get(tid))
                rows = np.flatnonzero(badrow | jump)
                if not len(rows):
                    return tids, X, D, xyz, dist
                keep = []
                for p in range(len(tids)):
                    if p not in set(rows.tolist()):
                        keep.append(tids[p])
                        continue
                    d = g[tids[p]]
                    if len(d) == 2 or (jump[p] and not badrow[p]):
                        young = max(d.values(), key=lambda s_: self.table.t0[s_])
                        if jump[p]:
                            self.counters["jumps"] = self.counters.get("jumps", 0) + 1
                    elif len(d) == 2:
                        s1, s2 = d.values()
                        young = s1 if self.table.t0[s1] >= self.table.t0[s2] else s2
                    else:
                        cs = list(d)
                        young = d[cs[int(np.nanargmax(np.where(mask[cs, p], dist[cs, p], -1)))]]
                    c_y = where[young][0]
                    del d[c_y]
                    nt = self._detach(young)
                    g[nt] = {c_y: young}
                    self.counters["expelled"] += 1
                    if len(d) >= 2:
                        keep.append(tids[p])
                tids = keep
            X, D, mask, _, X0 = build(tids, g)
            xyz = self._triangulate(X, mask, refine, X0)
            dist = point_ray_distance(self.centers[:, None, :], D, xyz[None])
            return tids, X, D, xyz, dist

        ptids, ppos = self.predicted(t)
        pred = {u: x for u, x in zip(ptids, ppos)
                if len(self.history[u]) >= 2 and self.history[u][-1][0] == t - 1
                and self.history[u][-2][0] == t - 2}
        pred_tids = np.array(list(pred), np.int64)
        g = groups()
        est = [tid for tid, d in g.items() if len(d) >= 2]
        est, X, D, xyz, _ = check(est, g, refine=False)
        # a two-view candidate whose ray is explained by another candidate (with support
        # independent of it) is a ghost of Fig. B.4: free its rays
        if len(est) >= 2 and self._ghost_rays(est, g, X, D, xyz, where):
            g = groups()
            est = [tid for tid, d in g.items() if len(d) >= 2]
            est, X, D, xyz, _ = check(est, g, refine=False)

        # lone segments: attach to candidates, then pair among themselves, then attach again
        for rnd in range(2):
            changed = False
            lone = [d_[c] for tid, d_ in g.items() if len(d_) == 1 for c in d_]
            if lone and est:
                changed |= self._attach(t, lone, where, dirs, g, est, xyz, self._held, merged,
                                        X, D)
            lone = [d_[c] for tid, d_ in g.items() if len(d_) == 1 for c in d_]
            if rnd == 0 and len(lone) >= 2:
                changed |= self._pair(t, lone, where, dirs, g, merged)
            if not changed:
                break
            g = groups()
            est = [tid for tid, d in g.items() if len(d) >= 2]
            est, X, D, xyz, _ = check(est, g, refine=False)
            if rnd == 0 and not any(len(d_) == 1 for d_ in g.values()):
                break
        # lone dots seen by three or more cameras whose rays meet: a point in one frame
        if r.triple:
            lone = [d_[c] for tid, d_ in g.items() if len(d_) == 1 for c in d_]
            if len(lone) >= 3 and self._triples(t, lone, where, dirs, merged):
                g = groups()
                est = [tid for tid, d in g.items() if len(d) >= 2]
                est, X, D, xyz, _ = check(est, g, refine=False)
        # lone dots of markers whose segments broke: attach them to the threads' predicted points
        if r.predict_m > 0 and self.history:
            lone = [d_[c] for tid, d_ in g.items() if len(d_) == 1 for c in d_]
            if lone and self._predict_attach(t, lone, where, dirs, g, set(est), merged):
                g = groups()
                est = [tid for tid, d in g.items() if len(d) >= 2]
                est, X, D, xyz, _ = check(est, g, refine=False)
        if len(est) >= 2 and self._ghost_rays(est, g, X, D, xyz, where):
            g = groups()
            est = [tid for tid, d in g.items() if len(d) >= 2]
            est, X, D, xyz, _ = check(est, g, refine=False)
        # one marker reconstructed twice from disjoint camera sets: merge the two candidates
        if len(est) >= 2 and any_pair_within(np.ascontiguousarray(xyz, dtype=np.float64),
                                             2 * r.match_error_m * (1 + 1e-9)):
            dd = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
            np.fill_diagonal(dd, np.inf)
            changed = False
            iu, ju = np.nonzero(np.triu(dd < 2 * r.match_error_m))
            order = np.argsort(dd[iu, ju])
            for i, j in zip(iu[order], ju[order]):  # closest first; copies merge one by one
                ti = self.thread_of[next(iter(g[est[i]].values()))] if est[i] in g else None
                tj = self.thread_of[next(iter(g[est[j]].values()))] if est[j] in g else None
                if ti is None or tj is None:
                    # est[i] was merged away: find its current thread through a member
                    continue
                if ti == tj or ti not in g or tj not in g or set(g[ti]) & set(g[tj]):
                    continue
                xy_ = np.full((self.C, 1, 2), np.nan)
                dv = np.full((self.C, 1, 3), np.nan)
                for c, s_ in list(g[ti].items()) + list(g[tj].items()):
                    xy_[c, 0] = self._xy_of(s_, where)
                    dv[c, 0] = dirs[c][where[s_][1]]
                Xj = _tri(self.Rt, xy_)[0]
                if not np.nanmax(point_ray_distance(self.centers, dv[:, 0], Xj)) < r.attach_m:
                    continue
                if self._conflict(ti, tj):
                    continue
                keep = self._merge(ti, tj, merged)
                gone = tj if keep == ti else ti
                g[keep] = {**g.pop(gone), **g[keep]}
                for q in (i, j):
                    est[q] = keep
                self.counters["duplicates_merged"] = self.counters.get("duplicates_merged", 0) + 1
                changed = True
            if changed:
                est = [tid for tid, d in g.items() if len(d) >= 2]
        est, X, D, xyz, dist = check(est, g, refine=r.refine)
        mask = np.isfinite(X[..., 0])
        res, support = residual_support(mask, np.ascontiguousarray(dist, dtype=np.float64))
        n_lone = sum(1 for d_ in g.values() if len(d_) == 1)
        for tid in est:
            self.point_frames.setdefault(tid, set()).add(t)
        for p, tid in enumerate(est):
            h = self.history.setdefault(tid, [])
            h.append((t, xyz[p].copy()))
            if len(h) > 3:
                del h[0]
        for tid in [u for u, h in self.history.items() if h[-1][0] < t - 2]:
            del self.history[tid]
        self._pred = None
        return FrameResult(t, np.asarray(est, dtype=np.int64), xyz.reshape(-1, 3),
                           np.asarray(res, float), np.asarray(support, np.int64), merged,
                           n_dots, n_lone)

    def _ghost_rays(self, est, g, X, D, xyz, where) -> bool:
        r = self.rules
        mask = np.isfinite(X[..., 0])  # (C, P)
        # a two-view candidate p one of whose rays passes within attach_m of exactly one other
        # candidate (not relying on p's camera, farther than ambiguity_m from p; a duplicate
        # of the same marker from other cameras is merged later instead): kernel in _kernels
        freed = False
        for p in np.flatnonzero(ghost_candidates(self.centers, D, mask, xyz, r.attach_m,
                                                 r.ambiguity_m)):
            tid = est[p]
            for s in list(g[tid].values()):
                self._detach(s)
            self.counters["ghosts_freed"] = self.counters.get("ghosts_freed", 0) + 1
            freed = True
        return freed

    def _attach(self, t, lone, where, dirs, g, est, xyz, held, merged, X, D):
        r = self.rules
        rows = [self._row[s] for s in lone]
        cams = self._row_cam[rows]
        # a candidate already holding a segment of that camera cannot take another (held: the
        # members of the last check's candidates, which are est, X, D); per candidate and
        # camera: the only lone dot near it; with the dot added, every ray must pass within
        # attach_m of the new point (kernel; reference attach_select_ref)
        ok, best = attach_select(self.centers, self.Rt, cams, self._d_all[rows],
                                 self._xy_all[rows], np.ascontiguousarray(xyz, dtype=float), X, D,
                                 held, r.match_error_m, r.ambiguity_m, r.attach_m)
        if not ok.any():
            return False
        linked = False
        for i in np.flatnonzero(ok):
            s = lone[i]
            tid = est[best[i]]
            if cams[i] in g[tid]:
                continue
            # confirm over the overlap with a member segment
            member = max(g[tid].values(), key=lambda m: self.table.t1(m) - self.table.t0[m])
            emax, _, n = self.pair_error(s, member, t)
            if not emax < r.match_error_m:
                continue
            own = self.thread_of[s]
            new = self._link(s, tid, merged)
            if new < 0:
                continue
            self.counters["attached"] += 1
            # keep g consistent: move the lone entry into the candidate
            gd = g.pop(tid)
            g.pop(own, None)
            gd[cams[i]] = s
            g[new] = gd
            est[best[i]] = new
            linked = True
        return linked

    def predicted(self, t: int) -> tuple[list[int], np.ndarray]:
        """Threads seen as points recently and their extrapolated positions at frame t.

        Cached per frame until :attr:`history` changes (a merge, the end of a step)."""
        if self._pred is not None and self._pred[0] == t:
            return self._pred[1], self._pred[2]
        tids, P = self._predicted(t)
        self._pred = (t, tids, P)
        return tids, P

    def _pred_merged(self, keep: int, gone: int, replaced: bool, keep_had: bool) -> None:
        """Bring the cached :meth:`predicted` up to date after ``gone`` merged into ``keep``:
        the same rows, in the order of :attr:`history`, as computing them again."""
        t, tids, P = self._pred
        if gone in tids:
            i = tids.index(gone)
            tids = tids[:i] + tids[i + 1:]
            P = np.delete(P, i, axis=0)
        if replaced:
            one, row = self._predicted(t, [(keep, self.history[keep])])
            if keep in tids:
                i = tids.index(keep)
                if one:
                    P = P.copy()
                    P[i] = row[0]
                else:
                    tids = tids[:i] + tids[i + 1:]
                    P = np.delete(P, i, axis=0)
            elif one:
                if keep_had:  # keep joins the predicted threads somewhere in history's order
                    self._pred = None
                    return
                tids = tids + one  # history[keep] was added last
                P = np.concatenate([P, row])
        self._pred = (t, tids, P)

    def _predicted(self, t: int, items=None) -> tuple[list[int], np.ndarray]:
        """Constant-acceleration extrapolation (velocity only with 2 consecutive points, the
        last point with 1), all threads at once (same arithmetic as one by one); ``items``:
        (thread, history) pairs, default all of :attr:`history`."""
        tids, x2, x1, x0, c1, c2 = [], [], [], [], [], []
        for tid, h in (self.history.items() if items is None else items):
            t2, p2 = h[-1]
            if t2 >= t or t - t2 > 2:
                continue
            tids.append(tid)
            x2.append(p2)
            kk = t - t2
            n = len(h)
            if n >= 2 and h[-2][0] == t2 - 1:
                p1 = h[-2][1]
                x1.append(p1)
                c1.append(kk)
                if n >= 3 and h[-3][0] == t2 - 2:
                    x0.append(h[-3][1])
                    c2.append(0.5 * kk * (kk + 1))
                else:
                    x0.append(p1)
                    c2.append(0.0)
            else:
                x1.append(p2)
                x0.append(p2)
                c1.append(0)
                c2.append(0.0)
        if not tids:
            return tids, np.zeros((0, 3))
        X2, X1, X0 = np.array(x2), np.array(x1), np.array(x0)
        v = X2 - X1
        a = X2 - 2 * X1 + X0
        P = X2 + np.array(c1, float)[:, None] * v + np.array(c2)[:, None] * a
        return tids, P.reshape(-1, 3)

    def _predict_attach(self, t, lone, where, dirs, g, est: set, merged) -> bool:
        r = self.rules
        tids, P = self.predicted(t)
        keep = [i for i, u in enumerate(tids) if u not in est and self.members.get(u)]
        if not keep:
            return False
        tids = [tids[i] for i in keep]
        P = P[keep]
        rows = [self._row[s] for s in lone]
        cams = self._row_cam[rows]
        d = lone_ray_distances(self.centers, cams, self._d_all[rows],
                               np.ascontiguousarray(P, dtype=float))
        # a lone dot already in a predicted thread counts for it at distance 0 in its camera;
        # the others claim the nearest prediction when it is unambiguous (kernel; reference
        # predict_claims_ref)
        col = {u: q for q, u in enumerate(tids)}
        thread_of = self.thread_of
        own_col = np.array([col.get(thread_of[s], -1) for s in lone], np.int64)
        claim = predict_claims(d, cams, own_col, r.predict_m, 2 * r.predict_m)
        claims: dict[int, dict[int, int]] = {}
        for i in np.flatnonzero(claim >= 0).tolist():
            claims.setdefault(int(claim[i]), {}).setdefault(int(cams[i]), []).append(lone[i])
        linked = False
        for q, by_cam in claims.items():
            if any(len(v) > 1 for v in by_cam.values()) or len(by_cam) < 2:
                continue
            segs = [v[0] for v in by_cam.values()]
            # the rays must meet near the prediction, and agree over their overlap (kernel:
            # their B.28 point and largest ray distance, reference rays_point_ref)
            rows = [self._row[s] for s in segs]
            X, dmax = rays_point(self.Rt, self.centers, self._row_cam[rows], self._xy_all[rows],
                                 self._d_all[rows])
            if not np.linalg.norm(X - P[q]) < r.predict_m:
                continue
            if not dmax < r.match_error_m:
                continue
            if any(not self.pair_error(a, b, t)[0] < r.match_error_m
                   for i, a in enumerate(segs) for b in segs[i + 1:]):
                continue
            tid = tids[q]
            for s in segs:
                if self.thread_of[s] == tid:
                    continue
                new = self._link(s, tid, merged)
                if new >= 0:
                    self.counters["predicted"] = self.counters.get("predicted", 0) + 1
                    linked = True
                    tid = new
        return linked

    def _xy_of(self, s, where):
        c, k = where[s]
        return self._cur_xy[c][k]

    def _triples(self, t, lone, where, dirs, merged) -> bool:
        """Link lone dots of three cameras whose rays meet within ``attach_m``, uniquely.

        An extension of the thesis, for markers so fast that their 2-D
        segments last one frame: three rays meeting at one point are not a
        coincidence (Fig. B.4's ambiguity needs just two cameras).
        """
        r = self.rules
        by_cam: dict[int, list[int]] = {}
        for s in lone:
            by_cam.setdefault(where[s][0], []).append(s)
        cams = sorted(by_cam)
        if len(cams) < 3:
            return False
        found = []  # (max ray distance, (sa, sb, sc))
        loose = []
        # every three cameras' close lone rays (kernel; numpy reference triple_candidates_ref)
        order = [s for c in cams for s in by_cam[c]]
        rows = [self._row[s] for s in order]
        idx, dms = triple_candidates(self.Rt, self.centers, self._row_cam[rows],
                                     self._xy_all[rows], self._d_all[rows], r.ambiguity_m)
        for (i, j, k), dm in zip(idx.tolist(), dms.tolist()):
            tr = (order[i], order[j], order[k])
            loose.append(tr)
            if dm < r.attach_m:
                found.append((dm, tr))
        if not found:
            return False
        # a dot is ambiguous when its loose triples pair it with two different dots of one
        # camera; one marker seen by four cameras gives four consistent triples, not ambiguity
        partners: dict[int, dict[int, set]] = {}
        for tri in loose:
            for s in tri:
                for o in tri:
                    if o != s:
                        partners.setdefault(s, {}).setdefault(where[o][0], set()).add(o)
        ambiguous = {s for s, by in partners.items() if any(len(v) > 1 for v in by.values())}
        linked = False
        taken: set = set()
        for dm, tri in sorted(found):
            if any(s in ambiguous or s in taken for s in tri):
                continue
            # a fourth camera's lone dot on the same point joins later through the attach step
            tid = self.thread_of[tri[0]]
            ok = True
            for s in tri[1:]:
                new = self._link(s, tid, merged)
                if new < 0:
                    ok = False
                    break
                tid = new
            if ok:
                taken.update(tri)
                linked = True
                self.counters["triples"] = self.counters.get("triples", 0) + 1
        return linked

    def _pair(self, t, lone, where, dirs, g, merged):
        r = self.rules
        by_cam: dict[int, list[int]] = {}
        for s in lone:
            by_cam.setdefault(where[s][0], []).append(s)
        cams = sorted(by_cam)
        used: set = set()
        linked = False
        for ia, ca in enumerate(cams):
            for cb in cams[ia + 1:]:
                A = [s for s in by_cam[ca] if s not in used]
                B = [s for s in by_cam[cb] if s not in used]
                if not A or not B:
                    continue
                DA = self._d_all[[self._row[s] for s in A]]
                DB = self._d_all[[self._row[s] for s in B]]
                e1 = two_ray_error_matrix(self.centers[ca], DA, self.centers[cb], DB)
                mean = np.full(e1.shape, np.inf)
                for i, j in zip(*np.nonzero(e1 < r.match_error_m)):
                    key = (A[i], B[j])
                    if key in self._failed:
                        continue
                    self.counters["pairs_tested"] += 1
                    emax, emean, n = self.pair_error(A[i], B[j], t)
                    if emax >= r.match_error_m:
                        # a segment may be spoilt far from t (a blob merging with another):
                        # judge by a short window around t, then, without caching the failure
                        emax, emean, n = self.pair_error(A[i], B[j], t, r.local_window)
                        if emax >= r.match_error_m:
                            self._failed[key] = t
                            continue
                    if n >= r.min_overlap:
                        mean[i, j] = emean
                for i, j in self._safe_pairs(mean):
                    if r.pair_accept_m > 0 and not mean[i, j] < r.pair_accept_m:
                        self.counters["pairs_strict"] = self.counters.get("pairs_strict", 0) + 1
                        continue
                    sa, sb = A[i], B[j]
                    if self._link(sb, self.thread_of[sa], merged) < 0:
                        continue
                    used.update((sa, sb))
                    self.counters["pairs_linked"] += 1
                    linked = True
        return linked

    def _safe_pairs(self, M: np.ndarray) -> list[tuple[int, int]]:
        """Rows/columns of error matrix M whose best is < accept_m and second > ambiguity_m
        (kernel :func:`~reconstruct_node._kernels.safe_pairs_nb`; reference
        :meth:`_safe_pairs_ref`)."""
        if M.size == 0:
            return []
        ij = safe_pairs_nb(np.ascontiguousarray(M, dtype=np.float64), float(self.rules.accept_m),
                           float(self.rules.ambiguity_m))
        return [(int(i), int(j)) for i, j in ij]

    def _safe_pairs_ref(self, M: np.ndarray) -> list[tuple[int, int]]:
        """numpy reference of :meth:`_safe_pairs`."""
        r = self.rules
        out = []
        if M.size == 0:
            return out
        for i in range(M.shape[0]):
            j = int(np.argmin(M[i]))
            if not M[i, j] < r.accept_m:
                continue
            row = np.delete(M[i], j)
            col = np.delete(M[:, j], i)
            if (row.size and row.min() <= r.ambiguity_m) or (col.size and col.min() <= r.ambiguity_m):
                continue
            out.append((i, j))
        return out
