"""Accuracy of a reconstruction against ground truth, and the noise floor.

The *noise floor* is the error of the best one can do with the same dots:
optimal triangulation (eq. B.28 followed by reprojection-error refinement)
with the true calibration and the true correspondences.  True
correspondences are recovered by projecting the true markers with the true
calibration and giving each the nearest dot within ``assoc_px`` of its
projection, unless that dot is also the nearest dot of another marker (a
merged blob).  The floor triangulation is not robust: a dot displaced by a
partly overlapping blob is used, which the reconstruction's outlier test may
leave out — so the reconstruction can come out below the floor.

Letters: T frames, C cameras, M markers.
"""
from __future__ import annotations

import numpy as np

from .triangulate import refine_nview, triangulate_nview


def true_correspondences(cameras, frames_uv, truth_xyz_m: np.ndarray, assoc_px: float = 1.5
                         ) -> np.ndarray:
    """Distorted pixel observation (T, C, M, 2) of every true marker, NaN where none."""
    T, Mk, _ = truth_xyz_m.shape
    C = len(cameras)
    out = np.full((T, C, Mk, 2), np.nan)
    for c, cam in enumerate(cameras):
        proj = cam.project(truth_xyz_m.reshape(-1, 3)).reshape(T, Mk, 2)
        for t in range(T):
            uv = np.asarray(frames_uv[t][c], float).reshape(-1, 2)[:, :2] \
                if len(frames_uv[t][c]) else np.zeros((0, 2))
            if len(uv) == 0:
                continue
            d = np.linalg.norm(proj[t][:, None] - uv[None], axis=2)  # (M, N)
            d = np.nan_to_num(d, nan=np.inf)
            j = d.argmin(axis=1)
            dm = d[np.arange(Mk), j]
            claims = np.bincount(j[dm < assoc_px], minlength=len(uv))
            ok = (dm < assoc_px) & (claims[j] == 1)
            out[t, c, ok] = uv[j[ok]]
    return out


def noise_floor_xyz(cameras, obs_uv: np.ndarray) -> np.ndarray:
    """Optimal triangulation (T, M, 3) of true correspondences ``obs_uv (T, C, M, 2)``."""
    T, C, Mk, _ = obs_uv.shape
    Rt = np.stack([np.hstack([c.R, c.tvec[:, None]]) for c in cameras])
    f = np.array([0.5 * (c.fx + c.fy) for c in cameras])
    xy = np.stack([cameras[c].undistort(obs_uv[:, c].reshape(-1, 2)).reshape(T * Mk, 2)
                   for c in range(C)])
    X = triangulate_nview(Rt, xy)
    X = refine_nview(Rt, xy, X, None, f, iterations=5)
    return X.reshape(T, Mk, 3)


def evaluate(recon, truth_xyz_m: np.ndarray, cameras_true, frames_uv, labels=None,
             right_m: float = 0.02, ghost_m: float = 0.03, first_frame: int = 0) -> dict:
    """Figures of a :class:`~reconstruct_node.offline.Reconstruction` against the truth.

    Parameters
    ----------
    recon : Reconstruction
    truth_xyz_m : (T, M, 3) ndarray, true markers in ``recon.labels`` order
    cameras_true : list of Camera
        The true calibration (for the noise floor).
    frames_uv : the dots given to the reconstruction
    right_m : float
        A labelled marker within this distance of the true marker of its
        label carries the right label.
    ghost_m : float
        A reconstructed point farther than this from every true marker is a ghost.

    Returns
    -------
    dict with ``rms_m``, ``floor_rms_m``, ``rms_over_floor``,
    ``reconstructed_fraction`` (of the marker-frames seen by ≥ 2 cameras),
    ``right_label_fraction``, ``ghosts``, ``seen2`` and per-marker counts.
    """
    truth = np.asarray(truth_xyz_m, float)
    T = min(len(truth), recon.xyz_m.shape[0])
    truth = truth[:T]
    obs = true_correspondences(cameras_true, frames_uv[:T], truth)
    seen = np.isfinite(obs[..., 0]).sum(axis=1)  # (T, M)
    seen2 = seen >= 2
    floor = noise_floor_xyz(cameras_true, obs)
    X = recon.xyz_m[:T]
    err = np.linalg.norm(X - truth, axis=2)
    ferr = np.linalg.norm(floor - truth, axis=2)
    have = np.isfinite(err)
    right = have & (err < right_m)
    # reconstructed (with or without label): any point near the true marker
    pts = [np.concatenate([X[t][np.isfinite(X[t, :, 0])], recon.unlabeled[t].reshape(-1, 3)])
           for t in range(T)]
    near_any = np.zeros(truth.shape[:2], bool)
    ghosts = 0
    for t in range(T):
        if len(pts[t]) == 0:
            continue
        d = np.linalg.norm(pts[t][:, None] - truth[t][None], axis=2)
        d = np.where(np.isfinite(d), d, np.inf)
        near_any[t] |= (d < right_m).any(axis=0)
        ghosts += int((d.min(axis=1) > ghost_m).sum())
    both = seen2 & right & np.isfinite(ferr)
    rms = float(np.sqrt(np.mean(err[both] ** 2))) if both.any() else float("nan")
    frms = float(np.sqrt(np.mean(ferr[both] ** 2))) if both.any() else float("nan")
    n2 = int(seen2.sum())
    return {
        "frames": int(T),
        "seen2": n2,
        "rms_m": rms,
        "floor_rms_m": frms,
        "rms_over_floor": rms / frms if frms > 0 else float("nan"),
        "reconstructed_fraction": float((seen2 & near_any).sum() / max(n2, 1)),
        "labelled_of_seen2": float((seen2 & have).sum() / max(n2, 1)),
        "right_label_fraction": float(right.sum() / max(have.sum(), 1)),
        "wrong_labels": int((have & ~right).sum()),
        "ghosts": ghosts,
        "missing_per_marker": {n: int(v) for n, v in zip(
            labels or recon.labels, (seen2 & ~near_any).sum(axis=0))},
    }
