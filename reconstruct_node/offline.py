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
from dataclasses import dataclass, field

import numpy as np

from common.conventions import MARKERS

from .correspond import FrameResult, Grouper, MatchRules, SegmentTable
from .segments import SegmentRules, SegmentTracker


def rays_of(cam, uv_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalized undistorted coordinates (N, 2) and world unit rays (N, 3) of pixels.

    Gauss-Newton (5 iterations: machine precision for lens distortion) in the
    numba kernel :func:`reconstruct_node._kernels.undistort_rays`
    (numpy reference: ``undistort_rays_ref``, ``Camera.undistort``).
    """
    from ._kernels import undistort_rays

    return undistort_rays(cam, uv_px, iterations=5)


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
                 progress: bool = False) -> tuple[list[FrameResult], dict, dict]:
    """Passes 1 and 2: segments and 3-D points of every frame (unlabelled)."""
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
        results.append(grouper.step(t, sids_t, xy_t, d_t))
        if progress and (t % 500 == 0 or t == T - 1):
            print(f"reconstruct: frame {t + 1}/{T}", file=sys.stderr, flush=True)
    t_grp = time.perf_counter()
    timing = {"segments_s": t_seg - t_start, "grouping_s": t_grp - t_seg}
    counters = dict(grouper.counters, segments=n_segments)
    return results, timing, counters


def reconstruct_frames(cameras, frames_uv, seg_rules: SegmentRules | None = None,
                       match_rules: MatchRules | None = None, label_rules=None,
                       start_pose: str = "auto", dt_frames=None, label: bool = True,
                       progress: bool = False) -> Reconstruction:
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
    """
    from .label import LabelRules, label_sequence

    t0 = time.perf_counter()
    results, timing, counters = group_frames(cameras, frames_uv, seg_rules, match_rules,
                                             dt_frames, progress)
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
    timing["total_s"] = time.perf_counter() - t0
    timing["ms_per_frame"] = 1e3 * timing["total_s"] / max(T, 1)
    return Reconstruction(results, xyz, res, sup, unl, unl_t,
                          events=lab.events if lab is not None else [], timing=timing,
                          counters=counters)
