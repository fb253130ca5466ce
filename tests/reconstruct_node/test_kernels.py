"""numba kernels of the live step against their numpy references."""
from __future__ import annotations

import numpy as np
import pytest

from common.camera import Camera
from reconstruct_node._kernels import (refine_nview_nb, triangulate_nview_nb, two_ray_error_stats,
                                       undistort_rays, undistort_rays_ref)
from reconstruct_node.triangulate import refine_nview, triangulate_nview, two_ray_error


def _cams(dist=(-0.25, 0.08, 0.001, -0.0015, -0.01)):
    from common.sim.rig import default_rig

    cams = default_rig(4).cameras
    out = []
    for c in cams:
        d = dict(id=c.id, width=c.width, height=c.height, fx=c.fx, fy=c.fy, cx=c.cx, cy=c.cy,
                 dist=np.array(dist, float), rvec=c.rvec, tvec=c.tvec)
        out.append(Camera(**d))
    return out


def test_undistort_rays_matches_reference():
    rng = np.random.default_rng(0)
    for cam in _cams() + _cams(dist=(0, 0, 0, 0, 0)):
        uv = rng.uniform([0, 0], [cam.width, cam.height], (50, 2))
        xy, d = undistort_rays(cam, uv)
        xy_r, d_r = undistort_rays_ref(cam, uv)
        np.testing.assert_allclose(xy, xy_r, atol=1e-12)
        np.testing.assert_allclose(d, d_r, atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    xy, d = undistort_rays(cam, np.zeros((0, 2)))
    assert xy.shape == (0, 2) and d.shape == (0, 3)


def _problem(seed=1, N=40):
    cams = _cams(dist=(0, 0, 0, 0, 0))
    rng = np.random.default_rng(seed)
    X = rng.uniform([-1, -1, 0.1], [1, 1, 1.9], (N, 3))
    P = np.stack([np.hstack([c.R, c.tvec[:, None]]) for c in cams])
    p = np.einsum("cij,nj->cni", P[:, :, :3], X) + P[:, None, :, 3]
    xy = p[..., :2] / p[..., 2:3] + rng.normal(0, 2e-4, (len(cams), N, 2))
    mask = rng.random((len(cams), N)) > 0.3
    mask[:, :3] = False
    mask[0, :3] = True  # one view only: NaN
    xy[1, 5] = np.nan  # NaN observation: not used
    f = np.array([c.fx for c in cams])
    return P, xy, mask, f


def test_triangulate_kernel_matches_reference():
    P, xy, mask, _ = _problem()
    ref = triangulate_nview(P, xy, mask)
    ok = np.isfinite(xy).all(axis=2) & mask
    got = triangulate_nview_nb(P, np.ascontiguousarray(xy), np.ascontiguousarray(ok))
    assert np.array_equal(np.isnan(ref), np.isnan(got))
    fin = np.isfinite(ref)
    np.testing.assert_allclose(got[fin], ref[fin], atol=1e-9)


def test_refine_kernel_matches_reference():
    P, xy, mask, f = _problem(seed=3)
    X0 = triangulate_nview(P, xy, mask)
    X0 = X0 + 0.003  # start off the optimum so the iterations matter
    ref = refine_nview(P, xy, X0, mask, f, iterations=3)
    got = refine_nview_nb(P, np.ascontiguousarray(xy), X0, mask, f ** 2, 3)
    assert np.array_equal(np.isnan(ref), np.isnan(got))
    fin = np.isfinite(ref)
    np.testing.assert_allclose(got[fin], ref[fin], atol=1e-7)


def test_two_ray_error_stats_matches_reference():
    rng = np.random.default_rng(5)
    o1, o2 = np.array([0.0, -5, 1.5]), np.array([4.0, 3, 2.0])
    d1 = rng.normal(size=(40, 3))
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    d2 = rng.normal(size=(40, 3))
    d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
    d2[7] = d1[7]  # parallel rays: half their separation
    e = two_ray_error(o1, d1, o2, d2)
    emax, emean = two_ray_error_stats(o1, d1, o2, d2)
    assert emax == pytest.approx(e.max(), abs=1e-12) and emean == pytest.approx(e.mean(), abs=1e-12)
    assert two_ray_error_stats(o1, d1[:0], o2, d2[:0]) == (np.inf, np.inf)


def _frame(seed=4, P=30, C=4):
    """Candidates of one frame: rays of 2-4 cameras through points, some ghosts and NaNs."""
    cams = _cams(dist=(0, 0, 0, 0, 0))
    rng = np.random.default_rng(seed)
    Rt = np.stack([np.hstack([c.R, c.tvec[:, None]]) for c in cams])
    centers = np.stack([c.center_m for c in cams])
    X = rng.uniform([-1, -1, 0.1], [1, 1, 1.9], (P, 3))
    D = X[None] - centers[:, None] + rng.normal(0, 0.004, (C, P, 3))
    D /= np.linalg.norm(D, axis=2, keepdims=True)
    mask = rng.random((C, P)) > 0.4
    mask[:, 0] = [True, True, False, False]  # a two-view candidate...
    mask[:, 1] = [False, False, True, True]
    D[0, 0] = X[1] - centers[0]  # ...whose camera-0 ray passes through candidate 1
    D[0, 0] /= np.linalg.norm(D[0, 0])
    D[~mask] = np.nan
    xyz = X + rng.normal(0, 0.003, X.shape)
    xyz[5] = np.nan  # a failed triangulation
    xyz[6] = centers[2] - 0.5 * (X[6] - centers[2])  # behind camera 2
    return centers, Rt, np.ascontiguousarray(D), mask, xyz


def test_check_geometry_matches_reference():
    from reconstruct_node._kernels import check_geometry, check_geometry_ref

    for seed in range(5):
        centers, Rt, D, mask, xyz = _frame(seed)
        for thr in (0.002, 0.007):
            dist, bad = check_geometry(centers, Rt, D, xyz, mask, thr)
            dist_r, bad_r = check_geometry_ref(centers, Rt, D, xyz, mask, thr)
            np.testing.assert_array_equal(bad, bad_r)
            np.testing.assert_allclose(dist, dist_r, rtol=1e-12, atol=1e-15)
            assert bad.any() and not bad.all()
    d0, b0 = check_geometry(centers, Rt, D[:, :0], xyz[:0], mask[:, :0], 0.007)
    assert d0.shape == (4, 0) and b0.shape == (4, 0)


def test_ghost_candidates_matches_reference():
    from reconstruct_node._kernels import ghost_candidates, ghost_candidates_ref

    hits = 0
    for seed in range(8):
        centers, Rt, D, mask, xyz = _frame(seed)
        for attach, amb in ((0.0035, 0.01), (0.05, 0.01), (0.2, 0.05)):
            got = ghost_candidates(centers, D, mask, xyz, attach, amb)
            ref = ghost_candidates_ref(centers, D, mask, xyz, attach, amb)
            np.testing.assert_array_equal(got, ref)
            hits += int(got.sum())
    assert hits > 0  # the planted ghost (and others at loose thresholds) are found


def test_lone_ray_distances_matches_reference():
    from reconstruct_node._kernels import lone_ray_distances, lone_ray_distances_ref

    centers, Rt, D, mask, xyz = _frame(2)
    rng = np.random.default_rng(0)
    cams = rng.integers(0, 4, 12)
    rays = rng.normal(size=(12, 3))
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    rays[3] = np.nan
    got = lone_ray_distances(centers, cams, rays, xyz)
    ref = lone_ray_distances_ref(centers, cams, rays, xyz)
    assert np.isinf(got[3]).all() and np.isinf(got[:, 5]).all()
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-15)


def test_match_dots_kernel_matches_reference():
    from reconstruct_node.segments import SegmentRules, match_dots, match_dots_ref

    rng = np.random.default_rng(3)
    n_cont = 0
    for trial in range(300):
        S, N = rng.integers(0, 25, 2)
        uv = rng.uniform(0, 60, (N, 2)).round(int(rng.integers(0, 3)))  # rounding: ties
        pick = rng.integers(0, max(N, 1), S)
        pred = (uv[pick] if N else rng.uniform(0, 60, (S, 2))) + rng.normal(0, 1.5, (S, 2))
        has_vel = rng.random(S) > 0.5
        for rules in (SegmentRules(), SegmentRules(slow=False)):
            got = match_dots(pred, has_vel, uv, rules)
            ref = match_dots_ref(pred, has_vel, uv, rules)
            np.testing.assert_array_equal(got, ref)
            n_cont += int((got >= 0).sum())
    assert n_cont > 100
    uv = np.array([[1.0, 1.0], [np.nan, 2.0]])  # non-finite input: the numpy path
    np.testing.assert_array_equal(match_dots(np.array([[1.0, 1.2]]), np.array([True]), uv,
                                             SegmentRules()),
                                  match_dots_ref(np.array([[1.0, 1.2]]), np.array([True]), uv,
                                                 SegmentRules()))
