"""World frame from a three-bulb right-angle triangle on the floor (SPEC §4, thesis B.1.3).

The bulb centres define the plane z = 0; the origin is the bulb at the right
angle; X runs along the leg of length A, Y along the leg of length B; Z is up
(towards the cameras).  Legs A and B differ by at least 0.1 m so that they can
be told apart.

The triangle is static, so each camera's three dots are first tracked and
averaged over all frames where it sees exactly three (noise drops as
1/sqrt(frames)); the dots are matched across cameras by the epipolar geometry
of the wand calibration, triangulated with every camera, and the frame built.

Letters: C cameras, F frames.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from common.camera import Camera, rotation_to_rvec
from common.errors import InputError
from reconstruct_node.triangulate import ray_residuals, triangulate_cameras

from .wand import CalibrationError, sampson_distance, skew

#: most a measured leg may differ from the one given
MAX_LEG_ERROR = 0.05
#: most the measured corner angle may differ from 90°
MAX_ANGLE_ERROR_DEG = 5.0
MIN_FRAMES = 5


def parse_triangle(text: str) -> tuple[float, float]:
    """``"AxB"`` (metres) → (A, B); InputError unless both positive and |A - B| >= 0.1 m."""
    try:
        a, b = (float(x) for x in str(text).lower().split("x"))
    except ValueError:
        raise InputError(f"--triangle {text!r}: expected AxB in metres, e.g. 1.5x1.0") from None
    if not (a > 0 and b > 0 and math.isfinite(a) and math.isfinite(b)):
        raise InputError(f"--triangle {text!r}: legs must be positive")
    if abs(a - b) < 0.1 - 1e-9:
        raise InputError(f"--triangle {text!r}: legs must differ by at least 0.1 m so that they "
                         f"can be told apart (SPEC §4)")
    return a, b


def average_static_dots(frames_uv: list[np.ndarray | None], k: int = 3,
                        max_jump_px: float = 3.0) -> tuple[np.ndarray, int]:
    """Mean positions (k, 2) of k static dots over frames with exactly k dots, and frames used.

    Dots are put in the order of the first such frame by nearest neighbour;
    a frame where any dot moved more than ``max_jump_px`` from the running
    mean is dropped (someone walked through, a reflection).
    """
    ref = None
    acc = []
    for d in frames_uv:
        if d is None or len(d) != k:
            continue
        d = np.asarray(d, float)[:, :2]
        if ref is None:
            ref = d.copy()
            acc.append(d)
            continue
        best = min(itertools.permutations(range(k)),
                   key=lambda p: float(np.sum((d[list(p)] - ref) ** 2)))
        d = d[list(best)]
        if np.max(np.linalg.norm(d - ref, axis=1)) > max_jump_px:
            continue
        acc.append(d)
        ref = np.mean(acc, axis=0)
    if not acc:
        return np.full((k, 2), np.nan), 0
    return np.mean(acc, axis=0), len(acc)


@dataclass
class FloorResult:
    """The floor frame and the cameras moved into it.

    Attributes
    ----------
    cameras : list of Camera
        Extrinsics in the floor frame.
    points_m : (3, 3) ndarray
        Bulbs (origin, X end, Y end) in the *input* calibration's frame.
    transform : (3, 3) ndarray, (3,) ndarray
        ``R_f, o``: x_floor = R_f (x_in - o).
    quality : dict
    warnings : list of str
    """

    cameras: list
    points_m: np.ndarray
    R_f: np.ndarray
    origin_m: np.ndarray
    quality: dict
    warnings: list = field(default_factory=list)


def floor_frame(P: np.ndarray, legs_m: tuple[float, float], up_hint_m: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, list[int], dict, list[str]]:
    """The floor frame of three bulb centres P (3, 3) (any order).

    Parameters
    ----------
    P : (3, 3) ndarray
        Bulb centres, metres.
    legs_m : (A, B)
    up_hint_m : (3,) ndarray
        A point above the floor (e.g. the mean camera centre): Z points to it.

    Returns
    -------
    R_f : (3, 3) ndarray
        Rows are the floor X, Y, Z axes in P's frame.
    origin : (3,) ndarray
    order : list of int
        Indices of P that are (origin, end of leg A, end of leg B).
    figures : dict
    warnings : list of str
    """
    A, B = legs_m
    angles = []
    for i in range(3):
        u, v = P[(i + 1) % 3] - P[i], P[(i + 2) % 3] - P[i]
        angles.append(math.degrees(math.acos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))))
    o = int(np.argmin([abs(a - 90) for a in angles]))
    j, k = (o + 1) % 3, (o + 2) % 3
    lj, lk = np.linalg.norm(P[j] - P[o]), np.linalg.norm(P[k] - P[o])
    # which leg is A: the assignment with the smaller length mismatch
    if abs(lj - A) + abs(lk - B) > abs(lk - A) + abs(lj - B):
        j, k, lj, lk = k, j, lk, lj
    found = (f"found a triangle with legs {lj:.3f} m and {lk:.3f} m at {angles[o]:.1f}° "
             f"(sides {sorted(np.linalg.norm(P[[1, 2, 0]] - P, axis=1).round(3).tolist())})")
    if abs(angles[o] - 90) > MAX_ANGLE_ERROR_DEG:
        raise CalibrationError(f"the three bulbs do not form a right angle: {found}; is it the "
                               f"floor triangle, lying flat?")
    if abs(lj - A) > MAX_LEG_ERROR * A or abs(lk - B) > MAX_LEG_ERROR * B:
        raise CalibrationError(f"the triangle does not match --triangle {A}x{B}: {found}; check "
                               f"the legs given (A along X, B along Y, metres) and the wand's "
                               f"rod length")
    x = (P[j] - P[o]) / lj
    n = np.cross(P[j] - P[o], P[k] - P[o])
    n /= np.linalg.norm(n)
    if n @ (np.asarray(up_hint_m, float) - P[o]) < 0:
        n = -n
    y = np.cross(n, x)
    warnings = []
    if y @ (P[k] - P[o]) < 0:
        warnings.append("the triangle lies mirrored: leg B points along -Y of a right-handed, Z-up "
                        "frame; turn it over (leg B 90° counter-clockwise from leg A seen from above)")
    R_f = np.stack([x, y, n])
    origin = P[o].copy()
    if not warnings:
        # least-squares fit of the ideal triangle (Kabsch, no scale): every bulb's error is
        # averaged into the frame instead of trusting the origin and X bulbs exactly
        M = np.array([[0.0, 0.0, 0.0], [A, 0.0, 0.0], [0.0, B, 0.0]])
        Q = P[[o, j, k]]
        mc, qc = M.mean(0), Q.mean(0)
        U, _, Vt = np.linalg.svd((M - mc).T @ (Q - qc))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        Rk = Vt.T @ D @ U.T          # Q ~ Rk M + tk
        if Rk[:, 2] @ n > 0.99:      # same handedness and side as the plain construction
            R_f = Rk.T
            origin = qc - Rk @ mc
    figures = {"leg_a_m": float(lj), "leg_b_m": float(lk), "corner_deg": float(angles[o]),
               "leg_a_error_m": float(lj - A), "leg_b_error_m": float(lk - B)}
    return R_f, origin, [o, j, k], figures, warnings


def transform_cameras(cameras: list[Camera], R_f: np.ndarray, origin: np.ndarray) -> list[Camera]:
    """Cameras re-expressed in the frame x_new = R_f (x_old - origin)."""
    out = []
    for c in cameras:
        R = c.R @ R_f.T
        t = c.R @ origin + c.tvec
        out.append(c.with_extrinsics(rotation_to_rvec(R), t))
    return out


def match_dots(cameras: list[Camera], dots_uv: np.ndarray) -> np.ndarray:
    """Reorder each camera's k dots (C, k, 2) to match the reference (most-seen) camera's.

    For every camera, the permutation of its dots with the least epipolar
    (Sampson) error against the reference camera under the calibration;
    NaN rows stay NaN.  Returns the reordered copy.
    """
    C, k = dots_uv.shape[:2]
    ok = np.isfinite(dots_uv).all(axis=(1, 2))
    if ok.sum() < 2:
        raise CalibrationError(
            f"the triangle's {k} bulbs were seen by {int(ok.sum())} camera(s) "
            f"({[c.id for c, o in zip(cameras, ok) if o]}); need two or more: place it where "
            f"several cameras see all three bulbs")
    ref = int(np.flatnonzero(ok)[0])
    out = dots_uv.copy()
    xr = cameras[ref].undistort(dots_uv[ref])
    for c in np.flatnonzero(ok):
        if c == ref:
            continue
        R = cameras[c].R @ cameras[ref].R.T
        t = cameras[c].tvec - R @ cameras[ref].tvec
        E = skew(t) @ R
        xc = cameras[c].undistort(dots_uv[c])
        best = min(itertools.permutations(range(k)),
                   key=lambda p: float(np.sum(sampson_distance(E, xr, xc[list(p)]) ** 2)))
        out[c] = dots_uv[c][list(best)]
    return out


def calibrate_floor(cameras: list[Camera], frames_uv: list[list[np.ndarray | None]],
                    legs_m: tuple[float, float]) -> FloorResult:
    """Move calibrated cameras into the floor frame of the triangle.

    Parameters
    ----------
    cameras : list of C Camera
        With extrinsics (e.g. from :func:`~reconstruct_node.calibration.wand.calibrate_wand`).
    frames_uv : list over C of list over F of (K, 2+) arrays or None
        Every camera's dots in every frame (pixels).
    legs_m : (A, B)
        Leg lengths, A along X, B along Y.

    Returns
    -------
    FloorResult
    """
    if len(frames_uv) != len(cameras):
        raise ValueError(f"frames_uv: {len(frames_uv)} cameras for {len(cameras)} cameras")
    missing = [c.id for c in cameras if not c.has_extrinsics]
    if missing:
        raise InputError(f"cameras {missing} have no extrinsics: run `lumocap calibrate wand` first")
    C = len(cameras)
    mean_uv = np.full((C, 3, 2), np.nan)
    used = np.zeros(C, int)
    for c in range(C):
        m, n = average_static_dots(frames_uv[c])
        if n >= MIN_FRAMES:
            mean_uv[c], used[c] = m, n
    counts = {cam.id: {} for cam in cameras}
    for c, cam in enumerate(cameras):
        for d in frames_uv[c]:
            if d is not None:
                counts[cam.id][len(d)] = counts[cam.id].get(len(d), 0) + 1
    if (used > 0).sum() < 2:
        seen = "; ".join(f"{cid}: " + (", ".join(f"{n}x {k} dots" for k, n in sorted(h.items()))
                                        or "no frames") for cid, h in counts.items())
        raise CalibrationError(
            f"fewer than two cameras saw exactly three dots in {MIN_FRAMES}+ frames ({seen}); "
            f"place the triangle where several cameras see all three bulbs, and nothing else lit")
    uv = match_dots(cameras, mean_uv)
    P = triangulate_cameras(cameras, uv)
    ray = ray_residuals(cameras, uv, P)
    up = np.mean([c.center_m for c in cameras], axis=0)
    R_f, o, order, fig, warnings = floor_frame(P, legs_m, up)
    new = transform_cameras(cameras, R_f, o)
    quality = dict(fig)
    quality.update({"frames_per_camera": {cam.id: int(u) for cam, u in zip(cameras, used)},
                    "ray_residual_rms_m": float(np.sqrt(np.nanmean(ray ** 2))),
                    "legs_m": [float(legs_m[0]), float(legs_m[1])]})
    return FloorResult(new, P[order], R_f, o, quality, warnings)
