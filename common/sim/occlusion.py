"""Occlusion of bulbs by the actor's own body capsules.

A capsule is the set of points within ``r`` of a segment ``[a, b]``.  A bulb is
hidden from a camera when the sight line from the camera centre to the bulb
passes through a capsule, i.e. when the distance between the segment
``[camera, bulb]`` and the capsule's axis is below its radius.  Capsules that
contain the bulb itself (a wrist brushing a thigh, a marker whose offset is
smaller than its segment's radius) are ignored for that bulb: a bulb on the
surface of a body part is always hidden by it from the far side, because the
sight line then crosses the part's interior.

Letters: M bulbs, K capsules.
"""
from __future__ import annotations

import numpy as np


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (...,) from points ``p`` (..., 3) to segments ``[a, b]`` (..., 3), broadcast."""
    ab = b - a
    L2 = np.sum(ab * ab, axis=-1)
    t = np.sum((p - a) * ab, axis=-1) / np.where(L2 > 1e-18, L2, 1.0)
    t = np.clip(np.where(L2 > 1e-18, t, 0.0), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def segment_distance(p0, p1, q0, q1) -> np.ndarray:
    """Smallest distance (...,) between segments ``[p0, p1]`` and ``[q0, q1]`` (..., 3), broadcast.

    The closest-point algorithm of Ericson, *Real-Time Collision Detection* §5.1.9, with
    the parallel and degenerate cases handled without branches.
    """
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = np.sum(d1 * d1, axis=-1)
    e = np.sum(d2 * d2, axis=-1)
    f = np.sum(d2 * r, axis=-1)
    c = np.sum(d1 * r, axis=-1)
    b = np.sum(d1 * d2, axis=-1)
    eps = 1e-18
    a_ok = a > eps
    e_ok = e > eps
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > eps * np.maximum(a * e, eps), (b * f - c * e) / denom, 0.0)
        s = np.clip(s, 0.0, 1.0)
        t = np.where(e_ok, (b * s + f) / np.where(e_ok, e, 1.0), 0.0)
        # t outside [0, 1]: clamp and recompute s
        t_c = np.clip(t, 0.0, 1.0)
        s = np.where(t != t_c, np.clip((b * t_c - c) / np.where(a_ok, a, 1.0), 0.0, 1.0), s)
        t = t_c
        s = np.where(~e_ok & a_ok, np.clip(-c / np.where(a_ok, a, 1.0), 0.0, 1.0), s)
        s = np.where(a_ok, s, 0.0)
        t = np.where(a_ok, t, np.where(e_ok, np.clip(f / np.where(e_ok, e, 1.0), 0.0, 1.0), 0.0))
    c1 = p0 + s[..., None] * d1
    c2 = q0 + t[..., None] * d2
    return np.linalg.norm(c1 - c2, axis=-1)


def visible_from(center_m: np.ndarray, xyz_m: np.ndarray, cap_a_m: np.ndarray,
                 cap_b_m: np.ndarray, cap_r_m: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
    """Mask (M,) of bulbs ``xyz_m`` (M, 3) not hidden by capsules from a camera at ``center_m``.

    Parameters
    ----------
    center_m : (3,) camera centre, world metres.
    xyz_m : (M, 3) bulb positions (NaN rows are reported not visible).
    cap_a_m, cap_b_m : (K, 3) capsule axis ends.
    cap_r_m : (K,) capsule radii.
    margin_m : float
        Grows every capsule (positive) or shrinks it (negative) for the test.
    """
    xyz = np.asarray(xyz_m, float)
    finite = np.all(np.isfinite(xyz), axis=-1)
    if cap_r_m.size == 0:
        return finite
    P = np.where(finite[:, None], xyz, 0.0)[:, None, :]          # (M, 1, 3)
    A, B = cap_a_m[None], cap_b_m[None]                          # (1, K, 3)
    r = cap_r_m[None] + margin_m
    inside = point_segment_distance(P, A, B) < r                  # (M, K)
    C = np.broadcast_to(np.asarray(center_m, float), P.shape)
    d = segment_distance(C, P, A, B)                              # (M, K)
    hidden = (d < r) & ~inside
    return finite & ~hidden.any(axis=1)
