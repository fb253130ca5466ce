"""Projected 2-D dots of known 3-D markers: the reconstruction stage's own test bench.

This is not the studio simulator (``common.sim`` renders images and runs the
real detector); it projects marker positions straight through
:class:`common.camera.Camera` with Gaussian pixel noise, a body-occlusion
model and optional per-camera time offsets, which is what the reconstruction
tests and benchmarks need, fast and with exact ground truth.

Body occlusion: the body is a set of capsules (torso, head, upper arms,
forearms, thighs, shins) built from the 18 markers themselves; a marker is
hidden from a camera when the sight line from the camera stops more than
``margin_m`` short of the marker inside a capsule.
"""
from __future__ import annotations

import numpy as np

from common.camera import Camera
from common.conventions import MARKER_INDEX as MI

_CAPSULES = (  # (a, b, radius)
    (("LSHO", "RSHO"), ("LHIP", "RHIP"), 0.13),
    (("FHEAD", "LHEAD", "RHEAD"), ("FHEAD", "LHEAD", "RHEAD"), 0.09),
    (("LSHO",), ("LELB",), 0.045), (("RSHO",), ("RELB",), 0.045),
    (("LELB",), ("LWRI",), 0.035), (("RELB",), ("RWRI",), 0.035),
    (("LHIP",), ("LKNE",), 0.065), (("RHIP",), ("RKNE",), 0.065),
    (("LKNE",), ("LANK",), 0.045), (("RKNE",), ("RANK",), 0.045),
)


def ring_rig(n: int = 4, radius_m: float = 5.0, height_m: float = 2.5, f_px: float = 600.0,
             width: int = 640, height: int = 480, target=(0.0, 0.0, 0.9),
             k1: float = 0.0) -> list[Camera]:
    """``n`` VGA cameras on a circle around the capture volume, looking at ``target``."""
    if n < 2:
        raise ValueError(f"n must be at least 2, got {n}")
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n + np.pi / n
        eye = (radius_m * np.cos(a), radius_m * np.sin(a), height_m + 0.25 * (i % 2))
        cams.append(Camera.look_at(f"cam{i + 1}", width, height, f_px, eye, target,
                                   dist=np.array([k1, 0, 0, 0, 0.0])))
    return cams


def _seg_seg_dist(p0, p1, q0, q1):
    """Distance between segments p0p1 and q0q1 (broadcast, (..., 3))."""
    u, v, w = p1 - p0, q1 - q0, p0 - q0
    a = (u * u).sum(-1)
    b = (u * v).sum(-1)
    c = (v * v).sum(-1)
    d = (u * w).sum(-1)
    e = (v * w).sum(-1)
    den = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(den > 1e-12, (b * e - c * d) / den, 0.0)
    s = np.clip(np.nan_to_num(s), 0, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        tq = np.where(c > 1e-12, (b * s + e) / c, 0.0)
    tq = np.clip(np.nan_to_num(tq), 0, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(a > 1e-12, (b * tq - d) / a, 0.0)
    s = np.clip(np.nan_to_num(s), 0, 1)
    return np.linalg.norm(p0 + s[..., None] * u - q0 - tq[..., None] * v, axis=-1)


def occlusion(cameras, xyz_m: np.ndarray, margin_m: float = 0.10) -> np.ndarray:
    """Hidden mask (T, C, 18) of the 18-marker set ``xyz_m (T, 18, 3)`` by the body capsules."""
    xyz = np.asarray(xyz_m, float)
    T, M, _ = xyz.shape
    hidden = np.zeros((T, len(cameras), M), bool)
    caps = []
    for a, b, r in _CAPSULES:
        pa = xyz[:, [MI[n] for n in a]].mean(axis=1)
        pb = xyz[:, [MI[n] for n in b]].mean(axis=1)
        caps.append((pa, pb, r))
    for ci, cam in enumerate(cameras):
        o = cam.center_m
        d = xyz - o
        L = np.linalg.norm(d, axis=2, keepdims=True)
        end = o + d * np.clip((L - margin_m) / L, 0, 1)  # stop margin_m short of the marker
        start = np.broadcast_to(o, xyz.shape)
        for pa, pb, r in caps:
            dist = _seg_seg_dist(start, end, pa[:, None, :], pb[:, None, :])
            hidden[:, ci] |= np.nan_to_num(dist, nan=np.inf) < r
    return hidden


def project_dots(cameras, xyz_m: np.ndarray, noise_px: float = 0.1, occlude: bool = True,
                 merge_px: float = 1.0, time_offsets_frames=None, drop_rate: float = 0.0,
                 seed: int = 0):
    """Per-frame, per-camera dots of marker trajectories.

    Parameters
    ----------
    cameras : list of Camera
    xyz_m : (T, M, 3) ndarray, NaN where a marker does not exist
    noise_px : float
        Standard deviation of the Gaussian noise added to each coordinate.
    occlude : bool
        Apply the body-occlusion model (needs the 18-marker set, M = 18).
    merge_px : float
        Dots closer than this in one image merge into one (their mean), as
        blobs do.
    time_offsets_frames : (C,) array, optional
        Camera c samples the motion at ``t + offset[c]`` frames (linear
        interpolation): unsynchronized cameras.
    drop_rate : float
        Probability that a dot is not detected.
    seed : int

    Returns
    -------
    frames : list over T of list over C of (N, 2) float ndarray (shuffled)
    truth_uv : list over T of list over C of (N,) int ndarray
        Marker index of each dot (-1 for merged dots).
    """
    rng = np.random.default_rng(seed)
    xyz = np.asarray(xyz_m, float)
    T, M, _ = xyz.shape
    C = len(cameras)
    off = np.zeros(C) if time_offsets_frames is None else np.asarray(time_offsets_frames, float)
    frames = [[None] * C for _ in range(T)]
    truth = [[None] * C for _ in range(T)]
    for c, cam in enumerate(cameras):
        tt = np.clip(np.arange(T) + off[c], 0, T - 1)
        i0 = np.floor(tt).astype(int)
        i1 = np.minimum(i0 + 1, T - 1)
        a = (tt - i0)[:, None, None]
        xc = (1 - a) * xyz[i0] + a * xyz[i1]
        hid = occlusion([cam], xc)[:, 0] if (occlude and M == 18) else np.zeros((T, M), bool)
        uv = cam.project(xc.reshape(-1, 3)).reshape(T, M, 2)
        vis = np.isfinite(uv).all(axis=2) & ~hid
        vis &= cam.in_image(uv.reshape(-1, 2), margin=1.0).reshape(T, M)
        if drop_rate > 0:
            vis &= rng.random((T, M)) >= drop_rate
        for t in range(T):
            idx = np.flatnonzero(vis[t])
            p = uv[t, idx] + rng.normal(0, noise_px, (len(idx), 2))
            lab = idx.copy()
            if merge_px > 0 and len(idx) > 1:
                d = np.linalg.norm(p[:, None] - p[None], axis=2)
                np.fill_diagonal(d, np.inf)
                close = np.argwhere(np.triu(d < merge_px))
                if len(close):
                    keep = np.ones(len(idx), bool)
                    for i, j in close:
                        if keep[i] and keep[j]:
                            p[i] = 0.5 * (p[i] + p[j])
                            lab[i] = -1
                            keep[j] = False
                    p, lab = p[keep], lab[keep]
            order = rng.permutation(len(p))
            frames[t][c] = p[order]
            truth[t][c] = lab[order]
    return frames, truth


def synthetic_walk(seconds: float = 4.0, rate_hz: float = 60.0, speed_m_s: float = 1.2,
                   seed: int = 0) -> np.ndarray:
    """A crude walking figure (T, 18, 3) of the 18-marker set, for tests without real data.

    Walks along +X through the origin; legs and arms swing with a 1 Hz gait
    cycle, the head bobs.  Dimensions of an adult of about 1.75 m.
    """
    rng = np.random.default_rng(seed)
    T = int(round(seconds * rate_hz))
    t = np.arange(T) / rate_hz
    ph = 2 * np.pi * 1.0 * t
    x0 = -speed_m_s * seconds / 2 + speed_m_s * t
    bob = 0.02 * np.cos(2 * ph)
    out = np.zeros((T, 18, 3))

    def put(name, x, y, z):
        out[:, MI[name]] = np.stack([x0 + x, np.broadcast_to(y, T), z + bob], axis=1)

    put("FHEAD", 0.10, 0.0, 1.68)
    put("LHEAD", 0.02, 0.075, 1.66)
    put("RHEAD", 0.02, -0.075, 1.66)
    put("NECK", -0.13, 0.0, 1.50)
    put("LSHO", 0.0, 0.19, 1.45)
    put("RSHO", 0.0, -0.19, 1.45)
    for side, sgn, phase in (("L", 1, 0.0), ("R", -1, np.pi)):
        sw = 0.45 * np.sin(ph + phase + np.pi)  # arms opposite to the legs
        el = np.stack([0.29 * np.sin(sw), np.full(T, sgn * 0.21), 1.45 - 0.29 * np.cos(sw)], 1)
        fo = sw + 0.3 + 0.2 * np.sin(ph + phase + np.pi)
        wr = el + np.stack([0.26 * np.sin(fo), np.full(T, sgn * 0.01), -0.26 * np.cos(fo)], 1)
        out[:, MI[side + "ELB"]] = el + np.stack([x0, np.zeros(T), bob], 1)
        out[:, MI[side + "WRI"]] = wr + np.stack([x0, np.zeros(T), bob], 1)
        hip = np.array([0.0, sgn * 0.12, 0.95])
        th = 0.4 * np.sin(ph + phase)
        kn_bend = 0.5 * np.clip(np.sin(ph + phase + 1.2), 0, None)
        kne = hip + np.stack([0.45 * np.sin(th), np.zeros(T), -0.45 * np.cos(th)], 1)
        sh = th - kn_bend
        ank = kne + np.stack([0.43 * np.sin(sh), np.zeros(T), -0.43 * np.cos(sh)], 1)
        lift = np.maximum(0, 0.08 - ank[:, 2])
        ank[:, 2] += lift
        kne[:, 2] += lift
        toe = ank + np.array([0.14, 0.0, -0.05])
        out[:, MI[side + "HIP"]] = hip + np.stack([x0, np.zeros(T), bob], 1)
        out[:, MI[side + "KNE"]] = kne + np.stack([x0, np.zeros(T), bob], 1)
        out[:, MI[side + "ANK"]] = ank + np.stack([x0, np.zeros(T), bob], 1)
        out[:, MI[side + "TOE"]] = toe + np.stack([x0, np.zeros(T), bob], 1)
    # pelvis/trunk yaw and lateral sway about the walking line, so that no two markers
    # move by the same pure translation (which real bodies never do)
    yaw = 0.12 * np.sin(ph)[:, None]
    sway = 0.03 * np.sin(ph + 0.5)[:, None]
    rel = out - np.stack([x0, np.zeros(T), np.zeros(T)], 1)[:, None, :]
    c, s_ = np.cos(yaw), np.sin(yaw)
    x, y = rel[..., 0].copy(), rel[..., 1].copy()
    rel[..., 0] = c * x - s_ * y
    rel[..., 1] = s_ * x + c * y + sway
    out = rel + np.stack([x0, np.zeros(T), np.zeros(T)], 1)[:, None, :]
    out += rng.normal(0, 0.002, (1, 18, 3))  # a little asymmetry
    return out
