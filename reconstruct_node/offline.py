"""Offline reconstruction: dots of a whole take → labelled 3-D markers.

Three passes, as in the thesis's offline processing (B.2.3), which may look
ahead:

1. 2-D segments in every camera (:mod:`reconstruct_node.segments`), every dot
   undistorted (:meth:`common.camera.Camera.undistort`) into a ray;
2. frame-by-frame grouping into threads and 3-D points
   (:mod:`reconstruct_node.correspond`) with the overlap tests seeing the
   whole segments (past and future);
3. labelling of threads into chords (:mod:`reconstruct_node.label`), from the
   first fully visible frame forwards and backwards.

Letters: T frames, C cameras, M = 18 labelled markers.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field, replace

import numpy as np

from common.conventions import MARKERS

from .correspond import FrameResult, Grouper, MatchRules, SegmentTable
from .segments import SegmentRules, SegmentTracker


#: Gauss-Newton iterations of the undistortion (machine precision for lens distortion)
RAY_ITERATIONS = 5


def rays_of(cam, uv_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalized undistorted coordinates (N, 2) and world unit rays (N, 3) of pixels.

    Gauss-Newton (5 iterations: machine precision for lens distortion) in the
    numba kernel :func:`reconstruct_node._kernels.undistort_rays`
    (numpy reference: ``undistort_rays_ref``, ``Camera.undistort``).
    """
    from ._kernels import undistort_rays

    return undistort_rays(cam, uv_px, iterations=RAY_ITERATIONS)


def shift_to_studio_time(table: SegmentTable, sids, xy, dirs, cams, dt_frames, t):
    """Move each dot along its segment's motion by ``dt_frames[c]`` frames (unsynchronized cameras).

    ``dt_frames[c]`` is how far the studio time lies after camera c's
    exposure, in frames.  The 2-D track is interpolated (or, at a segment's
    end, extrapolated) linearly in normalized coordinates, using the
    neighbouring dots of the same segment — its past dot live, past and
    future offline.
    """
    out_xy, out_d = [], []
    for c, cam in enumerate(cams):
        dt = float(dt_frames[c])
        if dt == 0.0 or len(sids[c]) == 0:
            out_xy.append(xy[c])
            out_d.append(dirs[c])
            continue
        x = xy[c].copy()
        for k, s in enumerate(sids[c].tolist()):
            t0 = table.t0[s]
            i = t - t0
            pts = table.xy[s]
            n = len(pts)
            if dt > 0 and i + 1 < n:
                v = pts[i + 1] - pts[i]
            elif dt < 0 and i >= 1:
                v = pts[i] - pts[i - 1]
            elif n >= 2:
                j = min(max(i, 1), n - 1)
                v = pts[j] - pts[j - 1]
            else:
                continue
            x[k] = pts[i] + dt * v
        d = np.concatenate([x, np.ones((len(x), 1))], axis=1) @ cam.R
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        out_xy.append(x)
        out_d.append(d)
    return out_xy, out_d


@dataclass
class Reconstruction:
    """Result of :func:`reconstruct_frames`.

    Attributes
    ----------
    frames : list of FrameResult
        Unlabelled 3-D points per frame (thread ids, xyz, residual, support).
    xyz_m : (T, 18, 3) ndarray
        Labelled markers (SPEC §6 order), NaN where missing.
    residual_m : (T, 18) ndarray
    support : (T, 18) int ndarray
        Camera bitmask, 0 where missing.
    unlabeled : list over T of (K, 3) ndarray
        Points that carry no label.
    unlabeled_tids : list over T of (K,) int ndarray
    events : list of dict
        Labelling events (initial labelling, new threads labelled, swaps).
    timing : dict
        Seconds per pass and ms per frame.
    counters : dict
    """

    frames: list
    xyz_m: np.ndarray
    residual_m: np.ndarray
    support: np.ndarray
    unlabeled: list
    unlabeled_tids: list
    events: list = field(default_factory=list)
    timing: dict = field(default_factory=dict)
    counters: dict = field(default_factory=dict)
    labels: tuple = MARKERS


def group_frames(cameras, frames_uv, seg_rules: SegmentRules | None = None,
                 match_rules: MatchRules | None = None, dt_frames=None,
                 progress: bool = False, extras: list | None = None
                 ) -> tuple[list[FrameResult], dict, dict]:
    """Passes 1 and 2: segments and 3-D points of every frame (unlabelled).

    ``extras``, when a list, receives per frame ``(xy, dirs, used)``: the
    normalized coordinates and rays of every dot per camera (at studio time)
    and whether the dot went into one of the frame's points.
    """
    C = len(cameras)
    T = len(frames_uv)
    for t, fr in enumerate(frames_uv):
        if len(fr) != C:
            raise ValueError(f"frames_uv[{t}] has {len(fr)} cameras, expected {C}")
    t_start = time.perf_counter()
    ids = [0]
    trackers = [SegmentTracker(seg_rules, ids) for _ in range(C)]
    table = SegmentTable()
    per_frame = []
    n_segments = 0
    for t in range(T):
        sids_t, xy_t, d_t = [], [], []
        for c in range(C):
            uv = np.asarray(frames_uv[t][c], float).reshape(-1, 2)[:, :2]
            s = trackers[c].step(uv)
            xy, d = rays_of(cameras[c], uv)
            table.add(t, c, s, xy, d)
            sids_t.append(s)
            xy_t.append(xy)
            d_t.append(d)
        per_frame.append((sids_t, xy_t, d_t))
    n_segments = ids[0]
    t_seg = time.perf_counter()
    grouper = Grouper(cameras, match_rules, table)
    results = []
    for t in range(T):
        sids_t, xy_t, d_t = per_frame[t]
        if dt_frames is not None:
            xy_t, d_t = shift_to_studio_time(table, sids_t, xy_t, d_t, cameras, dt_frames, t)
        fr = grouper.step(t, sids_t, xy_t, d_t)
        results.append(fr)
        if extras is not None:
            # which dots went into this frame's points (a segment whose thread is a point)
            pts = set(fr.tids.tolist())
            used = [np.array([grouper.thread_of.get(s_, -1) in pts for s_ in sids_t[c].tolist()],
                             bool) for c in range(C)]
            extras.append((xy_t, d_t, used))
        if progress and (t % 500 == 0 or t == T - 1):
            print(f"reconstruct: frame {t + 1}/{T}", file=sys.stderr, flush=True)
    t_grp = time.perf_counter()
    timing = {"segments_s": t_seg - t_start, "grouping_s": t_grp - t_seg}
    counters = dict(grouper.counters, segments=n_segments)
    return results, timing, counters


@dataclass(frozen=True)
class FillRules:
    """Thresholds of the offline gap filling (:func:`fill_gaps`; metres, frames)."""

    predict_m: float = 0.02  # a dot's ray within this of the predicted position is a candidate
    attach_m: float = 0.0035  # every ray of the filled point passes within this of it
    max_gap: int = 6  # labelled frames used for the prediction are at most this far away
    context: int = 3  # labelled frames used on each side
    extrapolate: int = 2  # frames beyond one side's last labelled frame (no other side)
    iterations: int = 4  # sweeps (a gap fills from its ends inwards)

    def __post_init__(self) -> None:
        for k in ("predict_m", "attach_m"):
            if not getattr(self, k) > 0:
                raise ValueError(f"{k} must be positive, got {getattr(self, k)}")


def predict_track(x: np.ndarray, t: int, rules: FillRules) -> np.ndarray | None:
    """Position (3,) of a marker at frame t from its labelled frames nearby, or None.

    ``x`` (T, 3) is the marker's trajectory (NaN where missing).  With
    labelled frames on both sides (each within ``max_gap``), a polynomial
    (quadratic when there are three or more samples) through up to
    ``context`` frames per side is evaluated at t; with one side only, the
    last ``context`` frames are extrapolated by at most ``extrapolate`` frames.
    """
    T = len(x)
    ok = np.isfinite(x[:, 0])
    before = [u for u in range(t - 1, max(t - 1 - rules.max_gap, -1), -1) if ok[u]]
    after = [u for u in range(t + 1, min(t + 1 + rules.max_gap, T)) if ok[u]]
    before, after = before[:rules.context], after[:rules.context]
    if before and after:
        u = np.array(before + after)
    elif before and t - before[0] <= rules.extrapolate and len(before) >= 2:
        u = np.array(before)
    elif after and after[0] - t <= rules.extrapolate and len(after) >= 2:
        u = np.array(after)
    else:
        return None
    deg = min(2, len(u) - 1)
    coef = np.polyfit(u - t, x[u], deg)  # (deg + 1, 3), evaluated at 0
    return coef[-1]


def fill_gaps(cameras, xyz_m: np.ndarray, residual_m: np.ndarray, support: np.ndarray,
              unlabeled: list, extras: list, rules: FillRules | None = None,
              refine: bool = True) -> int:
    """Fill labelled markers' missing frames from dots no point used (offline, in place).

    A marker missing at frame t whose position can be predicted from its own
    labelled frames around t (:func:`predict_track`, looking both ways) is
    triangulated from the free dots whose rays pass within ``predict_m`` of
    the prediction — one per camera, the only dot of that camera within
    twice that distance, at least two cameras — when every ray passes within
    ``attach_m`` of the point, the point lies within ``predict_m`` of the
    prediction and no other point of the frame is within ``2 * predict_m``.
    With three or more rays the worst one may be left out once.  This
    recovers the frames the conservative 2-D and overlap rules hold back:
    a fast toe whose segments last one or two frames, the frames before two
    segments' overlap is long enough to link them.

    Returns the number of marker-frames filled.
    """
    from .correspond import _refine, _tri
    from .triangulate import point_ray_distance

    r = rules or FillRules()
    C = len(cameras)
    Rt = np.stack([np.hstack([c.R, c.tvec[:, None]]) for c in cameras])
    centers = np.stack([c.center_m for c in cameras])
    f = np.array([0.5 * (c.fx + c.fy) for c in cameras])
    T, M = xyz_m.shape[:2]
    used = [[np.asarray(u, bool).copy() for u in ex[2]] for ex in extras]
    filled = 0
    for _ in range(r.iterations):
        n_new = 0
        for t in range(T):
            miss = np.flatnonzero(~np.isfinite(xyz_m[t, :, 0]))
            if not len(miss):
                continue
            xy_t, d_t = extras[t][0], extras[t][1]
            for m in miss.tolist():
                q = predict_track(xyz_m[:, m], t, r)
                if q is None or not np.isfinite(q).all():
                    continue
                pick = []
                for c in range(C):
                    if len(d_t[c]) == 0:
                        continue
                    dist = point_ray_distance(centers[c], d_t[c], q)
                    near = np.flatnonzero(dist < r.predict_m)
                    if len(near) != 1 or (dist < 2 * r.predict_m).sum() != 1 \
                            or used[t][c][near[0]]:
                        continue
                    pick.append((c, int(near[0])))
                if len(pick) < 2:
                    continue
                X = None
                for _try in range(2):
                    xy = np.full((C, 1, 2), np.nan)
                    dd = np.full((C, 3), np.nan)
                    for c, k in pick:
                        xy[c, 0] = xy_t[c][k]
                        dd[c] = d_t[c][k]
                    mask = np.isfinite(xy[..., 0])
                    Xc = _tri(Rt, xy, mask)
                    if refine:
                        Xc = _refine(Rt, xy, Xc, mask, f)
                    rd = point_ray_distance(centers, dd, Xc[0])
                    if np.nanmax(rd) < r.attach_m:
                        X = Xc[0]
                        break
                    if len(pick) < 3:
                        break
                    worst = int(np.nanargmax(rd))
                    pick = [(c, k) for c, k in pick if c != worst]
                if X is None or not np.linalg.norm(X - q) < r.predict_m:
                    continue
                others = np.concatenate([np.delete(xyz_m[t], m, axis=0),
                                         np.asarray(unlabeled[t]).reshape(-1, 3)])
                dn = np.linalg.norm(others - X, axis=1)
                if (np.nan_to_num(dn, nan=np.inf) < 2 * r.predict_m).any():
                    continue
                xyz_m[t, m] = X
                residual_m[t, m] = float(np.sqrt(np.nanmean(rd ** 2)))
                support[t, m] = int(sum(1 << c for c, _ in pick))
                for c, k in pick:
                    used[t][c][k] = True
                n_new += 1
        filled += n_new
        if n_new == 0:
            break
    return filled


def reconstruct_frames(cameras, frames_uv, seg_rules: SegmentRules | None = None,
                       match_rules: MatchRules | None = None, label_rules=None,
                       start_pose: str = "auto", dt_frames=None, label: bool = True,
                       progress: bool = False, fill: bool | FillRules = True
                       ) -> Reconstruction:
    """Labelled 3-D markers of a take.

    Parameters
    ----------
    cameras : list of Camera (with extrinsics), C
    frames_uv : list over T of list over C of (N, 2|3) ndarray
        Distorted pixel dots of every frame of every camera (a third column,
        the peak, is ignored).
    seg_rules, match_rules, label_rules : optional rule objects
    start_pose : ``"auto"``, ``"standing"`` or ``"t-pose"``
    dt_frames : (C,) array, optional
        Studio time minus each camera's exposure time, in frames; when given
        the dots are interpolated along their 2-D tracks to studio time.
    label : bool
        Run the labelling pass (otherwise only unlabelled points).
    fill : bool or FillRules
        After labelling, fill labelled markers' missing frames from the dots
        no point used (:func:`fill_gaps`).
    """
    from .label import LabelRules, label_sequence

    t0 = time.perf_counter()
    extras: list = []
    results, timing, counters = group_frames(cameras, frames_uv, seg_rules, match_rules,
                                             dt_frames, progress, extras)
    T = len(results)
    t1 = time.perf_counter()
    if label:
        lab = label_sequence(results, label_rules or LabelRules(), start_pose=start_pose)
    else:
        lab = None
    t2 = time.perf_counter()
    xyz = np.full((T, len(MARKERS), 3), np.nan)
    res = np.full((T, len(MARKERS)), np.nan)
    sup = np.zeros((T, len(MARKERS)), np.int64)
    unl, unl_t = [], []
    for t, fr in enumerate(results):
        lab_t = lab.label_of_point[t] if lab is not None else np.full(len(fr.tids), -1)
        ok = lab_t >= 0
        xyz[t, lab_t[ok]] = fr.xyz_m[ok]
        res[t, lab_t[ok]] = fr.residual_m[ok]
        sup[t, lab_t[ok]] = fr.support[ok]
        unl.append(fr.xyz_m[~ok])
        unl_t.append(fr.tids[~ok])
    timing["labelling_s"] = t2 - t1
    if lab is not None and fill is not False:
        refine = match_rules.refine if match_rules is not None else True
        if not isinstance(fill, FillRules):
            # the studio's [reconstruct] attach_m / predict_m hold for the filling too
            fill = FillRules()
            if match_rules is not None:
                fill = replace(fill, attach_m=match_rules.attach_m,
                               predict_m=match_rules.predict_m or fill.predict_m)
        counters["gaps_filled"] = fill_gaps(cameras, xyz, res, sup, unl, extras, fill, refine)
        timing["filling_s"] = time.perf_counter() - t2
    timing["total_s"] = time.perf_counter() - t0
    timing["ms_per_frame"] = 1e3 * timing["total_s"] / max(T, 1)
    return Reconstruction(results, xyz, res, sup, unl, unl_t,
                          events=lab.events if lab is not None else [], timing=timing,
                          counters=counters)
