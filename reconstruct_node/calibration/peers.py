"""Peer methods for wand extrinsics, measured against ours in the same run.

- :func:`thesis_alternation`: the thesis's refinement (B.2.1): from the same
  initial poses, alternate optimal structure (N-view triangulation) and
  per-camera pose given structure (eq. B.29-B.30), then scale by the mean rod.
- :func:`opencv_route`: pairwise ``cv2.findEssentialMat`` + ``cv2.recoverPose``
  chained to camera 1 (along the best-connected pairs when a camera shares no
  frames with camera 1), each pair scaled by its reconstruction of the rod.
- :func:`aniposelib_route`: aniposelib's bundle adjustment
  (``CameraGroup.bundle_adjust_iter``, extrinsics only) started from the
  OpenCV route, then scaled by the rod (needs ``pip install aniposelib``).

All take and return cameras in the reference camera's frame and wand
observations uv (C, F, 2, 2) whose end order is consistent across cameras.
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from common.camera import Camera, rodrigues, rotation_to_rvec

from . import wand as W


def _with_poses(cameras, Rs, ts):
    return [Camera(c.id, c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.dist.copy(),
                   rotation_to_rvec(R), np.asarray(t, float)) for c, R, t in zip(cameras, Rs, ts)]


def _rebase(cams: list[Camera], ref: int = 0, scale: float = 1.0) -> list[Camera]:
    """Cameras re-expressed in camera ``ref``'s frame, translations multiplied by ``scale``."""
    R0, t0 = cams[ref].R, cams[ref].tvec
    out = []
    for c in cams:
        R = c.R @ R0.T
        t = c.tvec - R @ t0
        out.append(c.with_extrinsics(rotation_to_rvec(R), scale * t))
    return out


def _rescale_by_rod(cams, uv, rod):
    fig = W.wand_figures(cams, uv, rod)
    return _rebase(cams, 0, rod / fig["rod_mean_m"])


def thesis_alternation(cameras: list[Camera], uv_px: np.ndarray, rod_length_m: float,
                       iterations: int = 10) -> list[Camera]:
    """The thesis's alternating structure/pose refinement from our initial poses."""
    init = W.initial_poses(cameras, uv_px, rod_length_m)
    cams = _with_poses(cameras, init.R, init.t)
    C, F = init.seen.shape
    uv = init.uv.reshape(C, F * 2, 2)
    for _ in range(iterations):
        X = W.triangulate_cameras(cams, uv)
        new = []
        for c, cam in enumerate(cams):
            ok = np.isfinite(uv[c]).all(1) & np.isfinite(X).all(1)
            xy = cam.undistort(uv[c][ok])
            P = X[ok]

            def fun(p):
                Xc = P @ rodrigues(p[:3]).T + p[3:]
                return (Xc[:, :2] / Xc[:, 2:] - xy).ravel()

            sol = least_squares(fun, np.r_[cam.rvec, cam.tvec], method="lm")
            new.append(cam.with_extrinsics(sol.x[:3], sol.x[3:]))
        cams = new
    cams = _rebase(cams, 0)
    return _rescale_by_rod(cams, init.uv, rod_length_m)


def opencv_route(cameras: list[Camera], uv_px: np.ndarray, rod_length_m: float,
                 method: str = "RANSAC", threshold_px: float = 1.0) -> list[Camera]:
    """Pairwise OpenCV essential matrices chained to camera 1, scaled by the rod.

    ``method`` is ``"RANSAC"`` (OpenCV's default) or a ``cv2.USAC_*`` name
    such as ``"USAC_MAGSAC"``.
    """
    import cv2

    flag = getattr(cv2, method)
    C, F = uv_px.shape[:2]
    seen = np.isfinite(uv_px).all(axis=(2, 3))
    xy = W._undistort_all(cameras, np.where(seen[..., None, None], uv_px, np.nan))
    f = float(np.mean([c.fx for c in cameras]))
    pairs = {}
    for i in range(C):
        for j in range(C):
            if i == j:
                continue
            m = seen[i] & seen[j]
            if m.sum() < W.MIN_PAIR_FRAMES:
                continue
            x1 = xy[i, m].reshape(-1, 2)
            x2 = xy[j, m].reshape(-1, 2)
            E, mask = cv2.findEssentialMat(x1, x2, np.eye(3), method=flag, prob=0.999,
                                           threshold=threshold_px / f)
            if E is None or E.shape != (3, 3):
                continue
            _, R, t, mask2 = cv2.recoverPose(E, x1, x2, np.eye(3), mask=mask.copy())
            t = t.ravel()
            P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
            P2 = np.hstack([R, t[:, None]])
            Xh = cv2.triangulatePoints(P1, P2, x1.T, x2.T)
            X = (Xh[:3] / Xh[3]).T.reshape(-1, 2, 3)
            L = np.linalg.norm(X[:, 1] - X[:, 0], axis=1)
            good = mask2.ravel().reshape(-1, 2).all(1) & np.isfinite(L)
            if good.sum() < 5:
                continue
            pairs[(i, j)] = (R, t * rod_length_m / np.median(L[good]), int(m.sum()))
    Rs, ts = [None] * C, [None] * C
    Rs[0], ts[0] = np.eye(3), np.zeros(3)
    done = {0}
    while len(done) < C:
        cand = [(n, i, j) for (i, j), (_, _, n) in pairs.items() if i in done and j not in done]
        if not cand:
            raise W.CalibrationError("opencv route: camera graph not connected")
        # prefer a direct pair with camera 1
        _, i, j = max(cand, key=lambda c: (c[1] == 0, c[0]))
        R, t, _ = pairs[(i, j)]
        Rs[j] = R @ Rs[i]
        ts[j] = R @ ts[i] + t
        done.add(j)
    return _with_poses(cameras, Rs, ts)


def aniposelib_route(cameras: list[Camera], uv_px: np.ndarray, rod_length_m: float,
                     start: list[Camera]) -> list[Camera]:
    """aniposelib's iterative bundle adjustment (extrinsics only) from ``start``, scaled by the rod."""
    from aniposelib.cameras import Camera as ACam, CameraGroup

    group = CameraGroup([ACam(matrix=c.K, dist=c.dist.copy(), size=(c.width, c.height),
                              rvec=c.rvec.copy(), tvec=c.tvec.copy(), name=c.id) for c in start])
    C, F = uv_px.shape[:2]
    p2ds = np.asarray(uv_px, float).reshape(C, F * 2, 2)
    group.bundle_adjust_iter(p2ds, only_extrinsics=True, verbose=False)
    out = [c.with_extrinsics(np.asarray(a.get_rotation(), float).ravel(),
                             np.asarray(a.get_translation(), float).ravel())
           for c, a in zip(start, group.cameras)]
    out = _rebase(out, 0)
    return _rescale_by_rod(out, uv_px, rod_length_m)
