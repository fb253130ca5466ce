"""2-D segments: per-camera tracking of dots from frame to frame (thesis B.2.3).

A *segment* is a run of dots in one camera that are the same marker in
consecutive frames.  Tracking is deliberately conservative, because every later
stage trusts the segments:

* each live segment predicts its next position — from its velocity when it
  has been tracked for at least two frames (constant acceleration once it has
  three, an extension of the thesis's constant-velocity rule), otherwise its
  current position;
* the nearest observed dot must be closer than ``near_px`` (velocity
  prediction, thesis 1.5 px) or ``near_pos_px`` (position prediction, 6 px);
* the second-nearest dot must be farther than ``second_px`` (2 px) or
  ``second_pos_px`` (6 px);
* the nearest dot must be claimed by one segment only; otherwise none of the
  claimants continues;
* extension (``slow``): a new segment also continues when its nearest dot is
  within ``near_px`` and the second-nearest is farther than ``2 * second_px``,
  so that a static marker next to another (a toe by its ankle in stance) is
  tracked at all.

A segment that fails any test ends; dots left unclaimed start new segments.

Letters: N dots in the frame, S live segments.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._kernels import match_dots_nb, track_step_nb


@dataclass(frozen=True)
class SegmentRules:
    """The tracking thresholds (pixels); defaults are the thesis's."""

    near_px: float = 1.5
    near_pos_px: float = 6.0
    second_px: float = 2.0
    second_pos_px: float = 6.0
    accel: bool = True  # constant-acceleration prediction for segments of >= 3 dots
    slow: bool = True  # let near-static new segments continue next to a close neighbour

    def __post_init__(self) -> None:
        for k in ("near_px", "near_pos_px", "second_px", "second_pos_px"):
            if not getattr(self, k) > 0:
                raise ValueError(f"{k} must be positive, got {getattr(self, k)}")

    @classmethod
    def from_config(cls, sec) -> "SegmentRules":
        """Rules of a :class:`common.config.ReconstructSection`."""
        return cls(sec.segment_near_px, sec.segment_near_fast_px, sec.segment_second_px,
                   sec.segment_second_fast_px, getattr(sec, "segment_accel", True),
                   getattr(sec, "segment_slow", True))


def match_dots(pred_px: np.ndarray, has_vel: np.ndarray, uv_px: np.ndarray,
               rules: SegmentRules) -> np.ndarray:
    """Which dot (index into ``uv_px``) continues each segment, -1 for none.

    Parameters
    ----------
    pred_px : (S, 2) ndarray
        Predicted positions of the live segments.
    has_vel : (S,) bool ndarray
        Whether the prediction used a velocity (tight thresholds) or only the
        position (loose ones).
    uv_px : (N, 2) ndarray
        Dots observed in the new frame.
    rules : SegmentRules

    Returns
    -------
    (S,) int ndarray
    """
    S, N = len(pred_px), len(uv_px)
    out = np.full(S, -1, dtype=np.int64)
    if S == 0 or N == 0:
        return out
    if np.isfinite(uv_px).all() and np.isfinite(pred_px).all():
        # the same rules in one numba kernel (numpy's per-call overhead on these small arrays
        # was most of the live tracking cost); this numpy code stays the reference
        return match_dots_nb(np.ascontiguousarray(pred_px, dtype=np.float64),
                             np.ascontiguousarray(has_vel, dtype=np.bool_),
                             np.ascontiguousarray(uv_px, dtype=np.float64), rules.near_px,
                             rules.near_pos_px, rules.second_px, rules.second_pos_px,
                             bool(rules.slow))
    return match_dots_ref(pred_px, has_vel, uv_px, rules)


def match_dots_ref(pred_px: np.ndarray, has_vel: np.ndarray, uv_px: np.ndarray,
                   rules: SegmentRules) -> np.ndarray:
    """numpy reference of :func:`match_dots` (and its path for non-finite input)."""
    S, N = len(pred_px), len(uv_px)
    out = np.full(S, -1, dtype=np.int64)
    if S == 0 or N == 0:
        return out
    d = np.sqrt(((pred_px[:, None, :] - uv_px[None, :, :]) ** 2).sum(axis=2))  # (S, N)
    if N >= 2:
        part = np.partition(d, 1, axis=1)
        d1, d2 = part[:, 0], part[:, 1]
    else:
        d1, d2 = d[:, 0], np.full(S, np.inf)
    j = d.argmin(axis=1)
    near = np.where(has_vel, rules.near_px, rules.near_pos_px)
    second = np.where(has_vel, rules.second_px, rules.second_pos_px)
    ok = (d1 < near) & (d2 > second)
    if rules.slow:
        # extension: a new segment whose dot barely moved continues when the next dot is
        # more than twice the velocity rule's second-nearest distance away
        ok |= ~has_vel & (d1 < rules.near_px) & (d2 > 2 * rules.second_px)
    # unique claims: a dot claimed (as nearest, passing or not) by two segments goes to none
    claims = np.bincount(j[ok], minlength=N)
    ok &= claims[j] == 1
    out[ok] = j[ok]
    return out


class SegmentTracker:
    """Incremental 2-D segment tracking for one camera.

    Call :meth:`step` once per frame with that frame's dots; it returns the
    segment id of every dot.  Ids are unique across all trackers that share
    the same ``ids`` counter (a one-element list), so that segments of
    different cameras can live in one table.
    """

    def __init__(self, rules: SegmentRules | None = None, ids: list | None = None):
        self.rules = rules or SegmentRules()
        self._ids = ids if ids is not None else [0]
        self.sid = np.zeros(0, dtype=np.int64)
        self.hist = np.zeros((0, 3, 2))  # last three positions, newest first
        self.n = np.zeros(0, dtype=np.int64)  # dots so far (capped at 3)
        self._ended: list | tuple = []  # the ended property: a list, or (sids, mask) unread
        self._finite_hist = None  # the hist array known finite (the kernel's own output)
        self._rules_of = None  # the rules whose kernel arguments _rule_args holds
        self._rule_args = ()

    @property
    def ended(self) -> list[int]:
        """Segments that ended at the last step (built when read: nothing in the frame loop
        reads it)."""
        e = self._ended
        if type(e) is tuple:
            e = self._ended = e[0][e[1]].tolist()
        return e

    @ended.setter
    def ended(self, value: list[int]) -> None:
        self._ended = value

    def predict(self) -> tuple[np.ndarray, np.ndarray]:
        """Predicted positions (S, 2) and whether a velocity was used (S,)."""
        h, n = self.hist, self.n
        pred = h[:, 0].copy()
        v = n >= 2
        pred[v] = 2 * h[v, 0] - h[v, 1]
        if self.rules.accel:
            a = n >= 3
            pred[a] = 3 * h[a, 0] - 3 * h[a, 1] + h[a, 2]
        return pred, v

    def step(self, uv_px: np.ndarray) -> np.ndarray:
        """Segment ids (N,) of this frame's dots ``uv_px (N, 2)``."""
        uv = np.ascontiguousarray(np.asarray(uv_px, float).reshape(-1, 2))
        return self.step_pairs(uv, bool(np.isfinite(uv).all()))

    def step_pairs(self, uv: np.ndarray, finite: bool) -> np.ndarray:
        """:meth:`step` of dots already as a contiguous float64 ``(N, 2)`` array, ``finite``:
        whether all of it is (the live node's path, :func:`~reconstruct_node._live_kernels.
        uv_pairs` gives both)."""
        if finite and len(uv) and len(self.sid) and (
                self.hist is self._finite_hist or np.isfinite(self.hist).all()):
            # the whole step in one numba kernel (numpy's per-call overhead on these small
            # arrays was most of the tracking cost); step_ref stays the reference
            r = self.rules
            if r is not self._rules_of:
                self._rule_args = (bool(r.accel), float(r.near_px), float(r.near_pos_px),
                                   float(r.second_px), float(r.second_pos_px), bool(r.slow))
                self._rules_of = r
            out, ended, hist, n, used = track_step_nb(self.sid, self.hist, self.n, uv,
                                                      self._ids[0], *self._rule_args)
            self._ended = (self.sid, ended)
            self._ids[0] += used
            # the new history is the finite dots and the finite old history
            self.sid, self.hist, self.n = out.copy(), hist, n
            self._finite_hist = hist
            return out
        return self.step_ref(uv)

    def step_ref(self, uv_px: np.ndarray) -> np.ndarray:
        """numpy reference of :meth:`step` (and its path for non-finite or empty input)."""
        uv = np.asarray(uv_px, float).reshape(-1, 2)
        N = len(uv)
        pred, has_vel = self.predict()
        m = match_dots(pred, has_vel, uv, self.rules)
        out = np.full(N, -1, dtype=np.int64)
        cont = m >= 0
        out[m[cont]] = self.sid[cont]
        self.ended = self.sid[~cont].tolist()
        new = out < 0
        k = int(new.sum())
        if k:
            out[new] = np.arange(self._ids[0], self._ids[0] + k)
            self._ids[0] += k
        # new state, in dot order
        hist = np.zeros((N, 3, 2))
        n = np.ones(N, dtype=np.int64)
        if cont.any():
            src = np.flatnonzero(cont)
            dst = m[cont]
            hist[dst, 1:] = self.hist[src, :2]
            n[dst] = np.minimum(self.n[src] + 1, 3)
        hist[:, 0] = uv
        self.sid, self.hist, self.n = out.copy(), hist, n
        return out


def track_camera(frames_uv: list[np.ndarray], rules: SegmentRules | None = None,
                 ids: list | None = None) -> list[np.ndarray]:
    """Segment ids of every dot of every frame of one camera (offline helper)."""
    tr = SegmentTracker(rules, ids)
    return [tr.step(uv) for uv in frames_uv]
