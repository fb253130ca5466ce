"""Wand extrinsics: all camera poses from a two-bulb rod waved through the volume.

The method of thesis appendix B.2.1, then past it:

1. per camera and frame the two bulbs (frames with exactly two dots);
   their order is made consistent across cameras frame by frame (a first
   guess by "which end is higher in the image", then fixed epipolarly);
2. for each camera pair with enough common frames: the normalized 8-point
   essential matrix (Longuet-Higgins, eq. B.14-B.18, with Hartley's
   conditioning), decomposition and cheirality, refinement over the 5
   observable DOF (the thesis uses Horn's method; we minimise the robust
   Sampson distance, the first-order geometric error of eq. B.19);
3. every pair is put to metric scale by its own reconstruction of the rod,
   so scales are consistent by construction (the thesis's "consistent
   scales" step), and poses are chained along a maximum spanning tree of the
   camera graph (a camera need not share frames with the reference camera);
4. a joint sparse bundle adjustment of all camera poses (optionally f, c,
   k1) and all wand positions, each wand a midpoint and a direction so that
   the rod length is a hard constraint (which also fixes the global scale),
   with a robust loss (``scipy.optimize.least_squares``, sparse Jacobian; model in
   :mod:`.bundle`, two-view pieces in :mod:`.twoview`, re-exported here).
   This replaces the thesis's alternating structure/pose iteration.

Letters: C cameras, F frames, E = 2 wand ends, M observations.
Coordinates: the reference camera's frame (``world = "camera:<id>"``), metres.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.optimize import least_squares

from common.camera import Camera, rodrigues, rotation_to_rvec
from common.errors import InputError
from reconstruct_node.triangulate import ray_residuals, triangulate_cameras

from .bundle import (_BlockJacobian, _ends, _Problem, _Progress, _project_obs, _residuals,
                     _tangent_basis, _unpack)
from .twoview import (decompose_essential, essential_8point, refine_pose_5dof,  # noqa: F401
                      relative_pose, relative_pose_unordered, sampson_distance, skew,
                      triangulate_pair)

log = logging.getLogger(__name__)

#: fewest frames two cameras must both see the whole wand in to form a graph edge
MIN_PAIR_FRAMES = 15
#: fewest usable frames (whole wand seen by >= 2 cameras)
MIN_FRAMES = 40
#: RMS angle (deg) of the rod directions about their mean below which the wand "was never tilted"
MIN_TILT_DEG = 2.0
#: thickness of the point cloud (3rd / 1st principal std) below which it is "in one plane"
MIN_THICKNESS = 0.03
#: relative rod-length error beyond which a calibration is refused
MAX_ROD_ERROR = 0.05


class CalibrationError(InputError):
    """The recording cannot give a calibration (the message says what to record)."""


class CalibrationRefused(InputError):
    """The calibration converged to something absurd and is not written."""


# ---------------------------------------------------------------------------
# observations
# ---------------------------------------------------------------------------
def wand_observations(dots_per_frame: list[list[np.ndarray | None]]) -> np.ndarray:
    """Two-bulb observations (C, F, 2, 2) from per-camera dot lists; NaN when not exactly 2 dots.

    Parameters
    ----------
    dots_per_frame : list over C of list over F of (K, 2+) arrays or None
        Dots of each camera in each (aligned) frame, pixels.
    """
    C = len(dots_per_frame)
    F = max((len(d) for d in dots_per_frame), default=0)
    uv = np.full((C, F, 2, 2), np.nan)
    for c, frames in enumerate(dots_per_frame):
        for f, d in enumerate(frames):
            if d is not None and len(d) == 2:
                uv[c, f] = np.asarray(d, float)[:, :2]
    return uv


def order_by_height(uv_px: np.ndarray) -> np.ndarray:
    """(C, F, 2, 2) with, in each camera and frame, the end higher in the image (smaller v) first.

    The thesis's rule (the rod was held vertical); :func:`calibrate_wand`
    then fixes the order epipolarly wherever it disagrees between cameras.
    """
    uv = np.array(uv_px, float)
    swap = uv[..., 1, 1] < uv[..., 0, 1]
    uv[swap] = uv[swap][:, ::-1]
    return uv


def camera_groups(pair_counts: np.ndarray, ids: list[str], min_frames: int = MIN_PAIR_FRAMES):
    """Connected groups of camera ids under edges with >= ``min_frames`` common frames."""
    C = len(ids)
    comp = list(range(C))

    def find(i):
        while comp[i] != i:
            comp[i] = comp[comp[i]]
            i = comp[i]
        return i

    for i in range(C):
        for j in range(i + 1, C):
            if pair_counts[i, j] >= min_frames:
                comp[find(i)] = find(j)
    groups: dict[int, list[str]] = {}
    for i in range(C):
        groups.setdefault(find(i), []).append(ids[i])
    return sorted(groups.values(), key=lambda g: ids.index(g[0]))


# ---------------------------------------------------------------------------
# the whole calibration
# ---------------------------------------------------------------------------
@dataclass
class WandResult:
    """A wand calibration and the figures measured on it.

    Attributes
    ----------
    cameras : list of Camera
        With extrinsics in the reference camera's frame (metres).
    world : str
        ``"camera:<reference id>"``.
    frames : (F',) ndarray of int
        Frame indices used (whole wand seen by >= 2 cameras).
    ends_m : (F', 2, 3) ndarray
        Bundle-adjusted wand end points.
    quality : dict
        Summary figures (see :func:`wand_quality`).
    per_camera : dict
        camera id -> figures (observations, reprojection RMS, coverage).
    warnings : list of str
    """

    cameras: list
    world: str
    frames: np.ndarray
    ends_m: np.ndarray
    quality: dict
    per_camera: dict
    warnings: list = field(default_factory=list)
    pairs: list = field(default_factory=list)
    uv_px: np.ndarray | None = None


def _intr_array(cameras: list[Camera]) -> np.ndarray:
    return np.array([[c.fx, c.fy, c.cx, c.cy, c.dist[0], c.dist[1], c.dist[2], c.dist[3],
                      c.dist[4]] for c in cameras], float)


def _undistort_all(cameras, uv):
    """Normalized coords (C, F, 2, 2) of distorted pixels (C, F, 2, 2); NaN kept."""
    xy = np.full_like(uv, np.nan)
    for c, cam in enumerate(cameras):
        flat = uv[c].reshape(-1, 2)
        ok = np.isfinite(flat).all(1)
        out = np.full_like(flat, np.nan)
        if ok.any():
            out[ok] = cam.undistort(flat[ok])
        xy[c] = out.reshape(uv[c].shape)
    return xy


def _fix_order(xy: np.ndarray, uv: np.ndarray, Rs, ts, seen) -> int:
    """Make end order consistent across cameras in each frame; returns swaps made.

    For each frame the anchor is the lowest-index camera seeing the wand; each
    other camera's pair of dots is swapped when that lowers the Sampson
    error with the anchor under the current poses.
    """
    C, F = seen.shape
    anchor = np.where(seen.any(0), np.argmax(seen, axis=0), -1)
    swaps = 0
    for a in range(C):
        fa = anchor == a
        for c in range(C):
            if c == a:
                continue
            m = fa & seen[c]
            if not m.any():
                continue
            R = Rs[c] @ Rs[a].T
            t = ts[c] - R @ ts[a]
            E = skew(t) @ R
            A0, A1 = xy[a, m, 0], xy[a, m, 1]
            B0, B1 = xy[c, m, 0], xy[c, m, 1]
            keep = sampson_distance(E, A0, B0) ** 2 + sampson_distance(E, A1, B1) ** 2
            swap = sampson_distance(E, A0, B1) ** 2 + sampson_distance(E, A1, B0) ** 2
            s = swap < keep
            if s.any():
                idx = np.flatnonzero(m)[s]
                xy[c, idx] = xy[c, idx, ::-1]
                uv[c, idx] = uv[c, idx, ::-1]
                swaps += int(s.sum())
    return swaps


def _final_order(cams: list[Camera], uv: np.ndarray, seen: np.ndarray, f_px: float) -> tuple[int, int]:
    """End order of the frames in ``seen`` (C, F) under final cameras; uv (C, F, 2, 2) in place.

    Epipolar against the anchor camera first, then, in frames seen by >= 3
    cameras, by the consensus of all (swap where the other order reprojects
    better).  Two-camera frames whose two orders both fit within 3 px (rod in
    an epipolar plane) cannot be decided: their second camera is set to NaN.
    Returns (swaps, frames dropped).
    """
    C, F = seen.shape
    if not seen.any():
        return 0, 0
    xy = _undistort_all(cams, np.where(seen[..., None, None], uv, np.nan))
    Rs = np.stack([c.R for c in cams])
    ts = np.stack([c.tvec for c in cams])
    swaps = _fix_order(xy, uv, Rs, ts, seen)
    multi = seen.sum(0) >= 3
    for _ in range(2):
        sub = np.where((seen & multi[None])[..., None, None], uv, np.nan)
        X = triangulate_cameras(cams, sub.reshape(C, F * 2, 2)).reshape(F, 2, 3)
        n = 0
        for c, cam in enumerate(cams):
            m = seen[c] & multi & np.isfinite(X).all(axis=(1, 2))
            if not m.any():
                continue
            p0, p1 = cam.project(X[m, 0]), cam.project(X[m, 1])
            o = uv[c, m]
            keep = ((p0 - o[:, 0]) ** 2).sum(1) + ((p1 - o[:, 1]) ** 2).sum(1)
            swp = ((p0 - o[:, 1]) ** 2).sum(1) + ((p1 - o[:, 0]) ** 2).sum(1)
            idx = np.flatnonzero(m)[swp < keep]
            uv[c, idx] = uv[c, idx, ::-1]
            n += len(idx)
        swaps += n
        if n == 0:
            break
    # two-camera frames: decided by the epipolar test above unless both orders fit
    dropped = 0
    two = np.flatnonzero(seen.sum(0) == 2)
    if len(two):
        thr2 = 2 * (3.0 / f_px) ** 2
        xy = _undistort_all(cams, np.where(seen[..., None, None], uv, np.nan))
        for f in two:
            a, b = np.flatnonzero(seen[:, f])
            R = Rs[b] @ Rs[a].T
            E = skew(ts[b] - R @ ts[a]) @ R
            A, B = xy[a, f], xy[b, f]
            keep = (sampson_distance(E, A, B) ** 2).sum()
            swp = (sampson_distance(E, A, B[::-1]) ** 2).sum()
            if keep < thr2 and swp < thr2:
                uv[b, f] = np.nan
                dropped += 1
    return swaps, dropped


def _triangulate_frames(Rs, ts, xy, seen):
    """Least-squares ray intersection of both ends in every frame: (F, 2, 3), NaN if < 2 cams.

    Uses the lead's :func:`reconstruct_node.triangulate.triangulate_nview`.
    """
    from reconstruct_node.triangulate import triangulate_nview

    C, F = seen.shape
    P = np.stack([np.hstack([Rs[c], ts[c][:, None]]) for c in range(C)])
    out = np.full((F, 2, 3), np.nan)
    pts = xy.reshape(C, F * 2, 2)
    mask = np.repeat(seen, 2, axis=1)
    X = triangulate_nview(P, np.where(mask[..., None], pts, 0.0), mask)
    good = mask.sum(0) >= 2
    out.reshape(F * 2, 3)[good] = np.asarray(X)[good]
    return out


def wand_figures(cameras: list[Camera], uv_px: np.ndarray, rod_length_m: float) -> dict:
    """The thesis's figures of a calibration on wand observations uv (C, F, 2, 2).

    Each bulb is triangulated on its own from every camera seeing it (as the
    live reconstruction will): 'global' = rod length mean/std over frames
    where both bulbs were reconstructed, 'local' = RMS perpendicular distance
    of the rays to their point (3-D ray residual).

    Returns
    -------
    dict with ``rod_mean_m``, ``rod_std_m``, ``rod_rms_error_m``,
    ``ray_residual_rms_m``, ``frames``, and arrays ``rod_m`` (F,),
    ``mid_m`` (F, 3), ``X_m`` (F, 2, 3), ``ray_m`` (C, F, 2).
    """
    C, F = uv_px.shape[:2]
    seen = np.isfinite(uv_px).all(axis=(2, 3))
    uv = np.where(seen[..., None, None], uv_px, np.nan)
    X = triangulate_cameras(cameras, uv.reshape(C, F * 2, 2)).reshape(F, 2, 3)
    X[np.isfinite(X).all(-1).sum(-1) < 2] = np.nan  # both bulbs or neither
    rod = np.linalg.norm(X[:, 1] - X[:, 0], axis=1)
    ray = ray_residuals(cameras, uv.reshape(C, F * 2, 2), X.reshape(F * 2, 3)).reshape(C, F, 2)
    ok = np.isfinite(rod)
    rr = ray[np.isfinite(ray)]
    return {
        "frames": int(ok.sum()),
        "rod_mean_m": float(np.mean(rod[ok])) if ok.any() else math.nan,
        "rod_std_m": float(np.std(rod[ok])) if ok.any() else math.nan,
        "rod_rms_error_m": float(np.sqrt(np.mean((rod[ok] - rod_length_m) ** 2))) if ok.any() else math.nan,
        "ray_residual_rms_m": float(np.sqrt(np.mean(rr ** 2))) if rr.size else math.nan,
        "rod_m": rod, "mid_m": X.mean(axis=1), "X_m": X, "ray_m": ray,
    }


def coverage_fraction(uv_px: np.ndarray, width: int, height: int, grid=(8, 6)) -> float:
    """Fraction of a ``grid`` of image cells holding at least one observation of uv (N, 2)."""
    uv = uv_px[np.isfinite(uv_px).all(1)]
    if not len(uv):
        return 0.0
    gx = np.clip((uv[:, 0] + 0.5) / width * grid[0], 0, grid[0] - 1).astype(int)
    gy = np.clip((uv[:, 1] + 0.5) / height * grid[1], 0, grid[1] - 1).astype(int)
    return len(set(zip(gx.tolist(), gy.tolist()))) / (grid[0] * grid[1])


@dataclass
class InitialPoses:
    """Result of :func:`initial_poses` (all arrays over the C cameras and F frames).

    Attributes
    ----------
    uv : (C, F, 2, 2) ndarray
        Pixels with the end order made consistent across cameras; NaN = unused.
    xy : (C, F, 2, 2) ndarray
        The same, undistorted normalized.
    seen : (C, F) bool ndarray
    usable : (F,) bool ndarray
        Whole wand seen by >= 2 cameras.
    R, t : (C, 3, 3), (C, 3) ndarray
        World (reference camera) -> camera, metric (scaled by the rod).
    pairs : dict
        (i, j) -> relative pose figures.
    swaps : int
        End-order swaps made.
    """

    uv: np.ndarray
    xy: np.ndarray
    seen: np.ndarray
    usable: np.ndarray
    R: np.ndarray
    t: np.ndarray
    pairs: dict
    swaps: int


def _is_planar(x1: np.ndarray, x2: np.ndarray, scale: float) -> bool:
    """Whether correspondences (N, 2) fit a homography to within ~2 px (a planar scene)."""
    import cv2

    H, _ = cv2.findHomography(x1, x2, cv2.LMEDS)
    if H is None:
        return False
    h = np.c_[x1, np.ones(len(x1))] @ H.T
    err = np.linalg.norm(h[:, :2] / h[:, 2:] - x2, axis=1)
    return bool(np.median(err) < 2.0 * scale)


def _resect(cameras, xy, seen, Rs, ts, done: set, scale: float) -> bool:
    """Pose of one more camera by PnP on wand ends triangulated by the cameras in ``done``.

    Used when a camera's pairwise views are degenerate for the 8-point
    algorithm (few frames in a small region); returns whether one was added.
    """
    import cv2

    C, F = seen.shape
    idx = sorted(done)
    sub_seen = seen[idx]
    X = _triangulate_frames(np.stack([Rs[i] for i in idx]), np.stack([ts[i] for i in idx]),
                            xy[idx], sub_seen)
    okX = np.isfinite(X).all(axis=(1, 2))
    best = None
    for c in range(C):
        if c in done:
            continue
        m = okX & seen[c]
        if m.sum() >= 6 and (best is None or m.sum() > best[1]):
            best = (c, int(m.sum()))
    if best is None:
        return False
    c = best[0]
    m = okX & seen[c]
    obj = X[m].reshape(-1, 3)
    img = xy[c, m].reshape(-1, 2)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, np.eye(3), None,
                                             reprojectionError=4.0 * scale,
                                             flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < 0.5 * len(obj):
        return False
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], np.eye(3), None, rvec, tvec)
    Rs[c] = rodrigues(rvec.ravel())
    ts[c] = tvec.ravel()
    done.add(c)
    return True


def initial_poses(cameras: list[Camera], uv_px: np.ndarray, rod_length_m: float, *,
                  reference: int = 0, rng: np.random.Generator | None = None,
                  progress: Callable[[str], None] | None = None) -> InitialPoses:
    """Thesis steps 1-3: pairwise poses, consistent (rod) scales, chained to the reference.

    See :func:`calibrate_wand` for the parameters and errors raised.
    """
    say = progress or (lambda s: None)
    rng = np.random.default_rng(0) if rng is None else rng
    C, F = uv_px.shape[:2]
    ids = [c.id for c in cameras]
    uv = order_by_height(uv_px)
    seen = np.isfinite(uv).all(axis=(2, 3))
    for c in range(C):
        # coincident dots carry no order and no geometry
        bad = seen[c] & (np.linalg.norm(uv[c, :, 0] - uv[c, :, 1], axis=1) < 1.0)
        seen[c, bad] = False
    uv[~seen] = np.nan
    usable = seen.sum(0) >= 2
    n_usable = int(usable.sum())
    if n_usable < MIN_FRAMES:
        raise CalibrationError(
            f"only {n_usable} frames show the whole wand (exactly two dots) in two or more cameras; "
            f"need at least {MIN_FRAMES}: record again, waving the wand slowly through the whole "
            f"volume for about a minute, both bulbs visible to several cameras at once")
    xy = _undistort_all(cameras, uv)
    f_mean = float(np.mean([0.5 * (c.fx + c.fy) for c in cameras]))
    scale = 1.0 / f_mean

    # -- pairwise relative poses ------------------------------------------
    counts = np.zeros((C, C), int)
    for i in range(C):
        for j in range(C):
            counts[i, j] = int(np.sum(seen[i] & seen[j])) if i != j else 0
    groups = camera_groups(counts, ids)
    never = [ids[c] for c in range(C) if not seen[c].any()]
    if len(groups) > 1:
        desc = " | ".join("{" + ", ".join(g) + "}" for g in groups)
        extra = f" (cameras that never saw the whole wand: {', '.join(never)})" if never else ""
        raise CalibrationError(
            f"the cameras' wand views do not connect: the groups {desc} never saw the wand together "
            f"(fewer than {MIN_PAIR_FRAMES} common frames){extra}; record a pass where the wand is "
            f"seen by cameras of both groups at the same time")
    say(f"wand: {n_usable} usable frames, {C} cameras; pairwise essential matrices")
    pairs = {}
    planar = []
    for i in range(C):
        for j in range(i + 1, C):
            m = seen[i] & seen[j]
            if m.sum() < MIN_PAIR_FRAMES:
                continue
            x1 = xy[i, m].reshape(-1, 2)
            x2 = xy[j, m].reshape(-1, 2)
            if _is_planar(x1, x2, scale):
                planar.append((ids[i], ids[j]))
                continue
            R, t, inl = relative_pose(x1, x2, scale, rng)
            if inl.mean() < 0.8:
                # "higher end first" disagrees between these cameras (a camera mounted rolled):
                # solve the per-frame end order together with the geometry
                R2, t2, inl2, x2b = relative_pose_unordered(x1.reshape(-1, 2, 2),
                                                            x2.reshape(-1, 2, 2), scale, rng)
                if inl2.mean() > inl.mean():
                    R, t, inl, x2 = R2, t2, inl2, x2b.reshape(-1, 2)
            # scale by the rod: each frame's two ends triangulated in this pair
            X1, z1, z2 = triangulate_pair(R, t, x1, x2)
            X1 = X1.reshape(-1, 2, 3)
            ok = inl.reshape(-1, 2).all(1) & (z1.reshape(-1, 2) > 0).all(1) & (z2.reshape(-1, 2) > 0).all(1)
            if ok.sum() < MIN_PAIR_FRAMES // 2:
                continue
            L = np.linalg.norm(X1[ok, 1] - X1[ok, 0], axis=1)
            if inl.mean() < 0.5 or np.std(L) > 0.2 * np.median(L):
                continue  # degenerate views (e.g. wand in a small region): resection below
            s = rod_length_m / float(np.median(L))
            pairs[(i, j)] = dict(R=R, t=t * s, n=int(m.sum()), inliers=float(inl.mean()),
                                 rod_rel_std=float(np.std(L) / np.median(L)))
    # -- chain along a maximum spanning tree from the reference -------------
    Rs = [None] * C
    ts = [None] * C
    Rs[reference], ts[reference] = np.eye(3), np.zeros(3)
    done = {reference}
    while len(done) < C:
        best = None
        for (i, j), pr in pairs.items():
            if (i in done) != (j in done):
                w = pr["n"] * pr["inliers"]
                if best is None or w > best[0]:
                    best = (w, i, j)
        if best is None and _resect(cameras, xy, seen, Rs, ts, done, scale):
            continue
        if best is None and planar:
            raise CalibrationError(
                f"all wand positions seen by cameras {sorted({c for p in planar for c in p})} lie "
                f"in one plane (their views are related by a homography): record again, moving "
                f"the wand up and down and towards/away from the cameras too")
        if best is None:
            left = [ids[c] for c in range(C) if c not in done]
            raise CalibrationError(
                f"cameras {left} could not be related to camera {ids[reference]}: their common "
                f"views with the others gave no consistent geometry; record more frames where they "
                f"see the wand together with other cameras")
        _, i, j = best
        pr = pairs[(i, j)]
        if i in done:   # x_j = R x_i + t
            Rs[j] = pr["R"] @ Rs[i]
            ts[j] = pr["R"] @ ts[i] + pr["t"]
            done.add(j)
        else:           # x_i = R' (x_j - t)
            Rinv = pr["R"].T
            Rs[i] = Rinv @ Rs[j]
            ts[i] = Rinv @ (ts[j] - pr["t"])
            done.add(i)
    Rs = np.stack(Rs)
    ts = np.stack(ts)

    # -- end order consistent across cameras ------------------------------
    swaps = _fix_order(xy, uv, Rs, ts, seen)
    say(f"wand: initial poses chained; {swaps} end-order swaps fixed")
    return InitialPoses(uv, xy, seen, usable, Rs, ts, pairs, swaps)


def calibrate_wand(cameras: list[Camera], uv_px: np.ndarray, rod_length_m: float, *,
                   refine_intrinsics: bool = False, reference: int = 0,
                   progress: Callable[[str], None] | None = None,
                   max_frames: int | None = None,
                   rng: np.random.Generator | None = None) -> WandResult:
    """Extrinsics of all cameras from wand observations.

    Parameters
    ----------
    cameras : list of C Camera
        Intrinsics (extrinsics, if any, are ignored).
    uv_px : (C, F, 2, 2) ndarray
        Per camera and frame the two bulbs' distorted pixels, NaN where the
        camera did not see exactly two dots; frames aligned across cameras.
        End order need not be consistent (it is fixed here).
    rod_length_m : float
        Distance between the bulb centres.
    refine_intrinsics : bool
        Also refine f (fx, fy together), c and k1 of every camera.
    reference : int
        Index of the camera whose frame is the world (``camera:<id>``).
    progress : callable, optional
        Called with a short text at each stage (the CLI prints it to stderr).
    max_frames : int, optional
        Subsample the usable frames evenly to at most this many for the
        bundle adjustment (all frames are still used for the figures).

    Returns
    -------
    WandResult

    Raises
    ------
    CalibrationError
        Too few frames, cameras whose views do not connect (naming the
        groups), a wand never tilted or moved in one plane only.
    CalibrationRefused
        A result that is absurd (cameras collapsed, rod length off > 5 %).
    """
    say = progress or (lambda s: None)
    t_start = time.perf_counter()
    uv_px = np.asarray(uv_px, float)
    if uv_px.ndim != 4 or uv_px.shape[2:] != (2, 2):
        raise ValueError(f"uv_px must be (C, F, 2, 2), got {uv_px.shape}")
    C, F = uv_px.shape[:2]
    if len(cameras) != C:
        raise ValueError(f"cameras: {len(cameras)} cameras for {C} rows of uv_px")
    if not (rod_length_m > 0 and math.isfinite(rod_length_m)):
        raise ValueError(f"rod_length_m must be positive, got {rod_length_m}")
    if C < 2:
        raise CalibrationError("wand calibration needs at least 2 cameras")
    ids = [c.id for c in cameras]
    rng = np.random.default_rng(0) if rng is None else rng

    init = initial_poses(cameras, uv_px, rod_length_m, reference=reference, rng=rng, progress=say)
    uv, xy, seen, usable, Rs, ts, pairs, swaps = (init.uv, init.xy, init.seen, init.usable, init.R,
                                                 init.t, init.pairs, init.swaps)
    n_usable = int(usable.sum())
    f_mean = float(np.mean([0.5 * (c.fx + c.fy) for c in cameras]))

    # -- initial structure -------------------------------------------------
    X = _triangulate_frames(Rs, ts, xy, seen)
    frames = np.flatnonzero(usable & np.isfinite(X).all(axis=(1, 2)))
    # points behind cameras mean a bad initial pose for that frame: drop those frames
    frames_all = frames
    if max_frames is not None and len(frames) > max_frames:
        # keep every frame of the cameras that saw the wand rarely, thin out the rest evenly
        n_obs = seen[:, frames].sum(1)
        rare = (seen[:, frames] & (n_obs < max_frames / 2)[:, None]).any(0)
        rest = np.flatnonzero(~rare)
        k = max(max_frames - int(rare.sum()), 0)
        pick = rest[np.linspace(0, len(rest) - 1, k).round().astype(int)] if k and len(rest) else []
        frames = frames[np.union1d(np.flatnonzero(rare), pick).astype(int)]
    Xf = X[frames]
    mid0 = Xf.mean(axis=1)
    d0 = Xf[:, 1] - Xf[:, 0]
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    _check_degenerate(Xf, d0)

    # -- sparse bundle adjustment ------------------------------------------
    sub = seen[:, frames]
    cam_i, slot_i = np.nonzero(sub)
    M2 = len(cam_i)
    cam = np.repeat(cam_i, 2)
    frm = np.repeat(slot_i, 2)
    end = np.tile([0, 1], M2)
    uvo = uv[cam_i, frames[slot_i]].reshape(-1, 2)
    e1, e2 = _tangent_basis(d0)
    free = np.array([c for c in range(C) if c != reference], int)
    prob = _Problem(_intr_array(cameras), reference, cam, frm, end, uvo, float(rod_length_m),
                    d0, e1, e2, False, free)
    rv0 = np.stack([rotation_to_rvec(R) for R in Rs])
    tv0 = ts.copy()
    p0 = np.concatenate([np.c_[rv0[free], tv0[free]].ravel(),
                         np.c_[mid0, np.zeros((len(frames), 2))].ravel()])
    say(f"wand: bundle adjustment of {C} cameras and {len(frames)} wand positions "
        f"({len(cam)} observations)")
    t0 = time.perf_counter()
    sol = least_squares(_residuals, p0, jac=_BlockJacobian(prob, len(frames)),
                        args=(prob, rv0, tv0), loss="huber", f_scale=1.0, method="trf",
                        x_scale="jac", max_nfev=40, xtol=1e-8, ftol=1e-7,
                        callback=_Progress(say, "pass 1", len(cam)))
    rv, tv, _, mid, d = _unpack(prob, sol.x, rv0, tv0)
    # end order by consensus of all cameras: swap where the other order reprojects better
    X = _ends(mid, d, prob.rod)
    pr0 = _project_obs(prob.intr, rv, tv, cam_i, X[slot_i, 0])
    pr1 = _project_obs(prob.intr, rv, tv, cam_i, X[slot_i, 1])
    o = uvo.reshape(-1, 2, 2)
    keep = ((pr0 - o[:, 0]) ** 2).sum(1) + ((pr1 - o[:, 1]) ** 2).sum(1)
    swp = ((pr0 - o[:, 1]) ** 2).sum(1) + ((pr1 - o[:, 0]) ** 2).sum(1)
    s = swp < keep
    if s.any():
        o[s] = o[s, ::-1]
        fi = frames[slot_i[s]]
        uv[cam_i[s], fi] = uv[cam_i[s], fi, ::-1]
        swaps += int(s.sum())
    uvo = o.reshape(-1, 2)
    res = np.concatenate([pr0 - o[:, 0], pr1 - o[:, 1]], axis=1).reshape(-1, 2)
    err = np.linalg.norm(res, axis=1)
    sigma = 1.4826 * np.median(err) / 1.1774  # Rayleigh median -> per-axis sigma
    inlier = err < max(6.0 * sigma, 1.0)
    say(f"wand: pass 1 rms {np.sqrt(np.mean(err ** 2)):.3f} px, {int((~inlier).sum())} outlier "
        f"observations, {time.perf_counter() - t0:.1f} s")
    # second pass: inliers only, plain least squares (optimal for Gaussian dot noise)
    keep_obs = inlier
    prob2 = _Problem(prob.intr, reference, cam[keep_obs], frm[keep_obs], end[keep_obs],
                     uvo[keep_obs], prob.rod, d, *_tangent_basis(d), refine_intrinsics, free)
    p1 = [np.c_[rv[free], tv[free]].ravel()]
    if refine_intrinsics:
        p1.append(np.zeros(4 * C))
    p1.append(np.c_[mid, np.zeros((len(frames), 2))].ravel())
    p1 = np.concatenate(p1)
    t0 = time.perf_counter()
    sol2 = least_squares(_residuals, p1, jac=_BlockJacobian(prob2, len(frames)),
                         args=(prob2, rv, tv), loss="linear", method="trf", x_scale="jac",
                         max_nfev=40, xtol=1e-10, ftol=1e-9,
                         callback=_Progress(say, "pass 2", int(keep_obs.sum())))
    rv, tv, intr, mid, d = _unpack(prob2, sol2.x, rv, tv)
    err2 = np.linalg.norm(sol2.fun.reshape(-1, 2), axis=1)
    log.debug("BA pass 2: %s nfev=%d cost=%.6g", sol2.message, sol2.nfev, sol2.cost)
    say(f"wand: pass 2 rms {np.sqrt(np.mean(err2 ** 2)):.3f} px, {time.perf_counter() - t0:.1f} s")

    out_cams = []
    for c, cam0 in enumerate(cameras):
        I = intr[c]
        out_cams.append(Camera(cam0.id, cam0.width, cam0.height, float(I[0]), float(I[1]),
                               float(I[2]), float(I[3]), I[4:9].copy(), rv[c].copy(), tv[c].copy()))
    ends = _ends(mid, d, prob.rod)

    # -- end order of the frames left out of the adjustment -----------------
    if len(frames) < len(frames_all):
        rest = np.zeros(F, bool)
        rest[np.setdiff1d(frames_all, frames)] = True
        s2, dropped = _final_order(out_cams, uv, seen & rest[None], f_mean)
        swaps += s2
        if dropped:
            say(f"wand: {dropped} two-camera frames outside the adjustment have an ambiguous end "
                f"order (rod in an epipolar plane) and are left out of the figures")

    # -- figures -----------------------------------------------------------
    uv_fig = uv.copy()
    bad = ~keep_obs.reshape(-1, 2).all(1)
    uv_fig[cam_i[bad], frames[slot_i[bad]]] = np.nan
    fig = wand_figures(out_cams, uv_fig, rod_length_m)
    # global scale from the rod (thesis's last step): the mean of the freely triangulated rods
    # is made exactly the given length (the BA's hard constraint leaves it a few um off)
    k = rod_length_m / fig["rod_mean_m"] if math.isfinite(fig["rod_mean_m"]) else 1.0
    if abs(k - 1) < MAX_ROD_ERROR:
        for c in out_cams:
            c.tvec = c.tvec * k
        fig = wand_figures(out_cams, uv_fig, rod_length_m)
    per_cam = {}
    warnings = []
    n_obs = seen.sum(1)
    for c, cc in enumerate(out_cams):
        mk = prob2.cam == c
        e = err2[mk]
        cov = coverage_fraction(uv[c].reshape(-1, 2), cc.width, cc.height)
        per_cam[cc.id] = {
            "wand_frames": int(n_obs[c]),
            "reprojection_rms_px": float(np.sqrt(np.mean(e ** 2))) if e.size else math.nan,
            "outliers": int(np.sum((cam == c) & ~keep_obs)),
            "coverage": cov,
            "ray_residual_rms_m": float(np.sqrt(np.nanmean(fig["ray_m"][c] ** 2)))
            if np.isfinite(fig["ray_m"][c]).any() else math.nan,
        }
        reasons = []
        if n_obs[c] < 0.2 * n_obs.max():
            reasons.append(f"saw the whole wand in only {n_obs[c]} frames")
        if cov < 0.3:
            reasons.append(f"wand seen over only {cov:.0%} of its image")
        if reasons:
            warnings.append(f"camera {cc.id} is poorly constrained: {'; '.join(reasons)} — wave the "
                            f"wand where it looks, all over its image")
    quality = {
        "rod_length_m": float(rod_length_m),
        "frames_usable": n_usable,
        "frames_adjusted": int(len(frames)),
        "observations": int(len(cam)),
        "outlier_observations": int((~keep_obs).sum()),
        "end_order_swaps": swaps,
        "reprojection_rms_px": float(np.sqrt(np.mean(err2 ** 2))),
        "rod_mean_m": fig["rod_mean_m"], "rod_std_m": fig["rod_std_m"],
        "rod_rms_error_m": fig["rod_rms_error_m"],
        "ray_residual_rms_m": fig["ray_residual_rms_m"],
        "refined_intrinsics": bool(refine_intrinsics),
        "seconds": time.perf_counter() - t_start,
    }
    _check_absurd(out_cams, quality, rod_length_m)
    if quality["reprojection_rms_px"] > 1.0 or quality["rod_std_m"] > 0.01 * rod_length_m:
        warnings.append(
            f"the calibration fits poorly (reprojection {quality['reprojection_rms_px']:.2f} px rms, "
            f"rod std {quality['rod_std_m'] / rod_length_m:.1%} of its length): the intrinsics are "
            f"probably off — recalibrate them or use --refine-intrinsics")
    say(f"wand: done in {quality['seconds']:.1f} s: rod {fig['rod_mean_m'] * 1e3:.2f} ± "
        f"{fig['rod_std_m'] * 1e3:.2f} mm, ray residual {fig['ray_residual_rms_m'] * 1e3:.3f} mm")
    pair_list = [{"cameras": [ids[i], ids[j]], "common_frames": pr["n"],
                  "inlier_fraction": pr["inliers"], "rod_rel_std": pr["rod_rel_std"]}
                 for (i, j), pr in pairs.items()]
    return WandResult(out_cams, f"camera:{ids[reference]}", frames_all, ends, quality, per_cam,
                      warnings, pair_list, uv)


def _check_degenerate(X: np.ndarray, d: np.ndarray) -> None:
    """Raise CalibrationError for a wand never tilted or moved in one plane."""
    S = (d[:, :, None] * d[:, None, :]).mean(0)
    w, V = np.linalg.eigh(S)
    axis = V[:, -1]
    ang = np.degrees(np.arccos(np.clip(np.abs(d @ axis), 0, 1)))
    rms = float(np.sqrt(np.mean(ang ** 2)))
    if rms < MIN_TILT_DEG:
        raise CalibrationError(
            f"the wand was never tilted (its direction varies by only {rms:.1f}° rms): record "
            f"again, tilting the wand in different directions (±30° or more) as you wave it")
    P = X.reshape(-1, 3)
    P = P - P.mean(0)
    s = np.linalg.svd(P, compute_uv=False) / math.sqrt(len(P))
    if s[2] < MIN_THICKNESS * s[0]:
        raise CalibrationError(
            f"all wand positions lie in one plane (thickness {s[2] / s[0]:.1%} of its extent): "
            f"record again, moving the wand up and down and towards/away from the cameras too")


def _check_absurd(cams: list[Camera], q: dict, rod: float) -> None:
    C = np.stack([c.center_m for c in cams])
    dd = np.linalg.norm(C[:, None] - C[None], axis=2)
    iu = np.triu_indices(len(C), 1)
    if dd[iu].min() < 0.1 * rod:
        raise CalibrationRefused(
            f"refusing the calibration: camera centres collapsed (closest pair "
            f"{dd[iu].min() * 1e3:.1f} mm apart for a {rod:.3f} m rod)")
    err = abs(q["rod_mean_m"] - rod) / rod if math.isfinite(q["rod_mean_m"]) else math.inf
    if err > MAX_ROD_ERROR:
        raise CalibrationRefused(
            f"refusing the calibration: the reconstructed rod is {q['rod_mean_m'] * 1e3:.1f} mm "
            f"long for {rod * 1e3:.1f} mm given ({err:.1%} off, limit {MAX_ROD_ERROR:.0%})")
    if not q["rod_std_m"] <= MAX_ROD_ERROR * rod:
        raise CalibrationRefused(
            f"refusing the calibration: the reconstructed rod length varies by "
            f"{q['rod_std_m'] * 1e3:.1f} mm (std) for a {rod * 1e3:.1f} mm rod (limit "
            f"{MAX_ROD_ERROR:.0%}); check the intrinsics (or use --refine-intrinsics) and the recording")
    if not q["reprojection_rms_px"] < 5.0:
        raise CalibrationRefused(
            f"refusing the calibration: reprojection RMS {q['reprojection_rms_px']:.2f} px "
            f"(limit 5 px); check the intrinsics and the recording")
