"""Synthetic rigs and wand/triangle recordings for tests and benchmarks.

Independent of the simulator (``common.sim``): points are projected with
:class:`common.camera.Camera` and Gaussian pixel noise is added, so a test can
tell calibration error apart from detector error.

Default rig: 4 cameras, 640x480, on a 180° arc 5 m from the centre of a
3 m x 5 m floor, 2.6 m high, looking at (0, 0, 1); f ≈ 800 px (one camera
wider, f ≈ 560 px), radial distortion.  World: Z up, floor z = 0.
"""
from __future__ import annotations

import numpy as np

from common.camera import Camera

FLOOR_M = (3.0, 5.0)


def default_rig(n: int = 4, radius_m: float = 5.0, arc_deg: float = 180.0, height_m: float = 2.6,
                ring: bool = False) -> list[Camera]:
    """n cameras on an arc (or a full ring) around the volume centre, looking at (0, 0, 1)."""
    cams = []
    span = 360.0 * (n - 1) / n if ring else arc_deg
    for k in range(n):
        a = np.radians(-90.0 + (span * k / max(n - 1, 1)) - (0 if not ring else 0))
        eye = np.array([radius_m * np.cos(a), radius_m * np.sin(a), height_m])
        wide = (k == 1)
        f = 560.0 if wide else 800.0 + 15.0 * k
        dist = np.array([-0.22 if wide else -0.12, 0.08 if wide else 0.03, 0, 0, 0])
        cams.append(Camera.look_at(f"cam{k + 1}", 640, 480, f, eye, (0.0, 0.0, 1.0),
                                   dist=dist, cx=319.5 + 4 * k, cy=239.5 - 3 * k))
    return cams


def wand_motion(n_frames: int = 3600, rod_length_m: float = 1.5, rate_hz: float = 60.0,
                rng: np.random.Generator | None = None, tilt_deg: float = 35.0,
                half_volume: bool = False) -> np.ndarray:
    """Wand end points (F, 2, 3): a smooth random walk over the floor volume, tilted ±tilt_deg.

    The midpoint wanders over the 3 m x 5 m floor at 0.5-1.9 m height; the
    direction wanders about vertical.  End 0 is the lower end.
    """
    rng = np.random.default_rng(1) if rng is None else rng
    t = np.arange(n_frames) / rate_hz
    # sums of random sinusoids: smooth, covers the volume
    def wander(lo, hi, k=6):
        w = rng.uniform(0.02, 0.25, k) * 2 * np.pi
        ph = rng.uniform(0, 2 * np.pi, k)
        a = rng.uniform(0.5, 1.0, k)
        s = (a[:, None] * np.sin(w[:, None] * t[None] + ph[:, None])).sum(0) / a.sum()
        s = (s - s.min()) / max(np.ptp(s), 1e-9)
        return lo + (hi - lo) * s

    x = wander(-FLOOR_M[0] / 2 + 0.3, FLOOR_M[0] / 2 - 0.3)
    y = wander(-FLOOR_M[1] / 2 + 0.3, (0.0 if half_volume else FLOOR_M[1] / 2) - 0.3)
    z = wander(0.5 + rod_length_m / 2 * 0.5, 1.9)
    tx = np.radians(tilt_deg) * (2 * wander(0, 1) - 1)
    ty = np.radians(tilt_deg) * (2 * wander(0, 1) - 1)
    d = np.stack([np.sin(tx), np.sin(ty), np.ones_like(tx)], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    mid = np.stack([x, y, z], axis=1)
    return np.stack([mid - d * rod_length_m / 2, mid + d * rod_length_m / 2], axis=1)


def observe(cameras: list[Camera], points_m: np.ndarray, noise_px: float = 0.1,
            rng: np.random.Generator | None = None, margin_px: float = 2.0) -> np.ndarray:
    """Noisy distorted pixels (C, F, K, 2) of points (F, K, 3); a frame is NaN in a camera
    unless it sees all K points."""
    rng = np.random.default_rng(2) if rng is None else rng
    F, K = points_m.shape[:2]
    out = np.full((len(cameras), F, K, 2), np.nan)
    for c, cam in enumerate(cameras):
        uv = cam.project(points_m.reshape(-1, 3))
        ok = cam.in_image(uv, margin_px) & np.isfinite(uv).all(1)
        uv = uv + rng.normal(0, noise_px, uv.shape)
        uv = uv.reshape(F, K, 2)
        full = ok.reshape(F, K).all(1)
        out[c, full] = uv[full]
    return out


def shuffle_ends(uv: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
    """uv (C, F, 2, 2) with the two dots in random order per camera and frame (as a detector gives)."""
    rng = np.random.default_rng(3) if rng is None else rng
    out = uv.copy()
    s = rng.random(uv.shape[:2]) < 0.5
    out[s] = out[s][:, ::-1]
    return out


def intrinsics_only(cameras: list[Camera]) -> list[Camera]:
    return [Camera(c.id, c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.dist.copy()) for c in cameras]


def pose_errors(est: list[Camera], true: list[Camera]) -> tuple[np.ndarray, np.ndarray]:
    """Per camera centre error (m) and orientation error (deg), est and true in the same frame."""
    dc, da = [], []
    for e, t in zip(est, true):
        dc.append(float(np.linalg.norm(e.center_m - t.center_m)))
        Rd = e.R @ t.R.T
        da.append(float(np.degrees(np.arccos(np.clip((np.trace(Rd) - 1) / 2, -1, 1)))))
    return np.array(dc), np.array(da)


def align_similarity(est: list[Camera], true: list[Camera]) -> list[Camera]:
    """est cameras moved rigidly (no scale) so that est's reference camera frame matches true's.

    Expresses est (in ``camera:<ref>`` coordinates) in the true world by the
    true pose of the first camera: x_world = R0' (x_ref - t0).
    """
    R0, t0 = true[0].R, true[0].tvec
    out = []
    for e in est:
        R = e.R @ R0
        t = e.R @ t0 + e.tvec
        from common.camera import rotation_to_rvec
        out.append(e.with_extrinsics(rotation_to_rvec(R), t))
    return out


def write_dots_session(path, cameras: list[Camera], dots: list[list[np.ndarray | None]],
                       rate_hz: float = 60.0, t0_ns: int = 1_700_000_000_000_000_000) -> None:
    """A session with one ``dots/<cam>`` stream per camera (synchronized, trigger 0).

    ``dots[c][f]`` is camera c's (K, 2) dots in frame f, or None for a dropped frame.
    """
    from common.messages import encode, topic
    from common.sessions import SessionWriter

    w = SessionWriter(path, rate_hz=rate_hz, fsync_interval_s=60.0)
    try:
        for c, cam in enumerate(cameras):
            tp = topic("dots", cam.id)
            seq = 0
            lost = 0
            for f, d in enumerate(dots[c]):
                if d is None:
                    lost += 1
                    continue
                d = np.asarray(d, float).reshape(-1, 2)
                arr = np.c_[d, np.full(len(d), 200.0)].astype(np.float32)
                t_ns = t0_ns + int(round(f * 1e9 / rate_hz))
                w.write(tp, encode("dots", f"capture-{cam.id}", seq, t_ns, cam=cam.id, frame=f,
                                   width=cam.width, height=cam.height, dots=arr, dropped=lost,
                                   trigger=0), t_ns + 2_000_000)
                seq += 1
                lost = 0
    finally:
        w.close()


def dots_lists(uv: np.ndarray) -> list[list[np.ndarray]]:
    """Per camera and frame dot arrays (K, 2) of uv (C, F, K, 2); empty where NaN."""
    out = []
    for c in range(uv.shape[0]):
        out.append([u if np.isfinite(u).all() else np.zeros((0, 2)) for u in uv[c]])
    return out
