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


def test_drop_outliers_kernel_matches_reference():
    from reconstruct_node._kernels import drop_outliers_nb
    from reconstruct_node.correspond import Grouper, _refine, _tri

    cams = _cams(dist=(0, 0, 0, 0, 0))
    gr = Grouper(cams)
    n_dropped = 0
    for seed in range(6):
        P, xy, mask, f = _problem(seed=seed, N=60)
        rng = np.random.default_rng(seed)
        # some rays displaced by 0.3-3 px (a merged blob): the outlier rule's cases
        off = rng.random(mask.shape) < 0.15
        xy = xy + np.where(off[..., None], rng.normal(0, 1.5, xy.shape) / f[:, None, None], 0.0)
        mask = mask & np.isfinite(xy).all(axis=2)
        X = _refine(gr.Rt, xy, _tri(gr.Rt, xy, mask), mask, gr.f)
        for thr in (0.6, 0.2, 2.0):
            gr.rules = type(gr.rules)(outlier_px=thr)
            ref = gr._drop_outliers(np.ascontiguousarray(xy), mask, X)
            got, nbad = drop_outliers_nb(gr.Rt, np.ascontiguousarray(xy), mask, X, gr.f, thr)
            np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
            np.testing.assert_allclose(got[np.isfinite(ref)], ref[np.isfinite(ref)], atol=1e-12)
            same = (ref == X) | (np.isnan(ref) & np.isnan(X))
            changed = int((~same).any(axis=1).sum())
            assert nbad == changed
            n_dropped += nbad
    assert n_dropped > 0


def test_attach_choices_matches_reference():
    from reconstruct_node._kernels import attach_choices, attach_choices_ref

    n_ok = 0
    for seed in range(10):
        centers, Rt, D, mask, xyz = _frame(seed, P=12)
        rng = np.random.default_rng(seed)
        L = int(rng.integers(1, 12))
        cams = rng.integers(0, 4, L)
        # lone rays through candidate points (some twice per camera: ambiguous) and random ones
        tgt = rng.integers(0, len(xyz), L)
        rays = np.nan_to_num(xyz[tgt]) - centers[cams] + rng.normal(0, 0.002, (L, 3))
        rays[rng.random(L) < 0.3] = rng.normal(size=3)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        held = rng.random(mask.shape) < 0.3
        for P in (1, 2, len(xyz)):
            for me, amb in ((0.007, 0.01), (0.05, 0.06)):
                got = attach_choices(centers, cams, rays, xyz[:P], held[:, :P], me, amb)
                ref = attach_choices_ref(centers, cams, rays, xyz[:P], held[:, :P], me, amb)
                np.testing.assert_array_equal(got[0], ref[0])
                np.testing.assert_array_equal(got[1], ref[1])
                np.testing.assert_allclose(got[2], ref[2], rtol=1e-12, atol=1e-15)
                n_ok += int(got[0].sum())
    assert n_ok > 0


def test_tracker_kernel_step_matches_reference():
    from reconstruct_node.segments import SegmentRules, SegmentTracker

    rng = np.random.default_rng(11)
    for rules in (SegmentRules(), SegmentRules(accel=False, slow=False)):
        a, b = SegmentTracker(rules, [0]), SegmentTracker(rules, [0])
        pos = rng.uniform(0, 100, (12, 2))
        vel = rng.normal(0, 0.8, (12, 2))
        n_cont = 0
        for t in range(200):
            pos += vel
            vel += rng.normal(0, 0.3, vel.shape)
            keep = rng.random(len(pos)) > 0.1  # dots missing now and then
            uv = (pos[keep] + rng.normal(0, 0.05, (int(keep.sum()), 2))).round(1)
            uv = uv[rng.permutation(len(uv))]
            if t % 37 == 5:
                uv = uv[:0]  # an empty frame
            first_new = a._ids[0]
            got = a.step(uv)
            ref = b.step_ref(uv)
            np.testing.assert_array_equal(got, ref)
            assert a.ended == b.ended and a._ids == b._ids
            np.testing.assert_array_equal(a.hist, b.hist)
            np.testing.assert_array_equal(a.n, b.n)
            n_cont += int((got < first_new).sum())
        assert n_cont > 1000  # the continuation rules were exercised, not only new segments


def test_two_ray_error_matrix_matches_reference():
    from reconstruct_node._kernels import two_ray_error_matrix

    rng = np.random.default_rng(8)
    o1, o2 = np.array([0.0, -5, 1.5]), np.array([4.0, 3, 2.0])
    for A, B in ((0, 3), (1, 1), (7, 12)):
        d1 = rng.normal(size=(A, 3))
        d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
        d2 = rng.normal(size=(B, 3))
        d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
        if A and B:
            d2[0] = d1[0]  # parallel rays
        got = two_ray_error_matrix(o1, d1, o2, d2)
        ref = two_ray_error(o1, d1[:, None], o2, d2[None])
        assert got.shape == (A, B)
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-15)


def test_safe_pairs_kernel_matches_reference():
    from reconstruct_node.correspond import Grouper

    gr = Grouper(_cams(dist=(0, 0, 0, 0, 0)))
    rng = np.random.default_rng(9)
    n_pairs = 0
    for trial in range(400):
        A, B = rng.integers(1, 7, 2)
        M = rng.choice([0.001, 0.002, 0.0029, 0.005, 0.02, np.inf], (A, B),
                       p=[0.1, 0.1, 0.05, 0.15, 0.3, 0.3])
        if trial % 5 == 0:
            M[rng.random((A, B)) < 0.1] = np.nan
        with np.errstate(invalid="ignore"):
            ref = gr._safe_pairs_ref(M)
        got = gr._safe_pairs(M)
        assert got == [(int(i), int(j)) for i, j in ref]
        n_pairs += len(got)
    assert n_pairs > 50
    assert gr._safe_pairs(np.zeros((0, 3))) == []


def test_residual_support_matches_reference():
    from reconstruct_node._kernels import residual_support, residual_support_ref

    rng = np.random.default_rng(12)
    for P in (0, 1, 25):
        mask = rng.random((4, P)) > 0.4
        dist = rng.uniform(0, 0.005, (4, P))
        dist[rng.random((4, P)) < 0.1] = np.nan
        dist[rng.random((4, P)) < 0.05] = np.inf
        got = residual_support(mask, dist)
        ref = residual_support_ref(mask, dist)
        np.testing.assert_array_equal(got[0], ref[0])  # NaN where no finite ray, as nanmean
        np.testing.assert_array_equal(got[1], ref[1])
        assert got[1].dtype == np.int64


def test_triple_candidates_match_reference():
    from reconstruct_node._kernels import triple_candidates, triple_candidates_ref

    cams = _cams(dist=(0, 0, 0, 0, 0))
    Rt = np.stack([np.hstack([c.R, c.tvec[:, None]]) for c in cams])
    centers = np.stack([c.center_m for c in cams])
    rng = np.random.default_rng(13)
    n_found = 0
    for trial in range(12):
        X = rng.uniform([-1, -1, 0.1], [1, 1, 1.9], (int(rng.integers(1, 8)), 3))
        cam, xy, D = [], [], []
        for c in range(4):
            for x in X:
                if rng.random() < 0.3:
                    continue  # not seen by this camera
                p = Rt[c, :, :3] @ (x + rng.normal(0, 0.002 * (trial % 3), 3)) + Rt[c, :, 3]
                xy.append(p[:2] / p[2])
                cam.append(c)
        if len(cam) < 3:
            continue
        cam, xy = np.array(cam, np.int64), np.array(xy)
        D = np.stack([np.r_[xy[m], 1.0] @ cams[cam[m]].R for m in range(len(cam))])
        D /= np.linalg.norm(D, axis=1, keepdims=True)
        for amb in (0.01, 0.05):
            idx, dm = triple_candidates(Rt, centers, cam, xy, D, amb)
            idx_r, dm_r = triple_candidates_ref(Rt, centers, cam, xy, D, amb)
            np.testing.assert_array_equal(idx, idx_r)
            np.testing.assert_allclose(dm, dm_r, rtol=1e-9, atol=1e-12)
            n_found += len(idx)
    assert n_found > 10


def test_any_pair_within_matches_reference():
    from reconstruct_node._kernels import any_pair_within

    rng = np.random.default_rng(14)
    seen = set()
    for trial in range(300):
        xyz = rng.uniform(0, 0.2, (int(rng.integers(0, 9)), 3))
        if len(xyz) and trial % 4 == 0:
            xyz[0] = np.nan
        dd = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
        np.fill_diagonal(dd, np.inf)
        ref = bool(np.triu(dd < 0.03).any())
        assert any_pair_within(xyz, 0.03) == ref
        seen.add(ref)
    assert seen == {True, False}


def test_build_candidates_matches_reference():
    """The grouper's candidate build (dots of each thread, jump suspects, triangulation cache)."""
    from common.sim.rig import default_rig
    from reconstruct_node._kernels import build_candidates, build_candidates_ref

    cams = default_rig(4).cameras
    Rt = np.stack([np.hstack([c.R, c.tvec[:, None]]) for c in cams])
    rng = np.random.default_rng(11)
    for P_true, n_extra in ((0, 3), (1, 0), (12, 6)):
        pts = rng.normal([0, 0, 1.0], [0.4, 0.4, 0.5], (P_true, 3))
        row_tid, row_cam, xy = [], [], []
        for p in range(P_true):
            for c in rng.choice(4, int(rng.integers(1, 5)), replace=False):
                q = Rt[c, :, :3] @ pts[p] + Rt[c, :, 3]
                xy.append(q[:2] / q[2] + rng.normal(0, 1e-4, 2))
                row_tid.append(100 + p)
                row_cam.append(int(c))
        for _ in range(n_extra):  # lone dots of threads that are not candidates
            xy.append(rng.normal(0, 0.3, 2))
            row_tid.append(int(rng.integers(500, 600)))
            row_cam.append(int(rng.integers(0, 4)))
        N = len(xy)
        xy_all = np.array(xy, float).reshape(N, 2)
        if N > 2:
            xy_all[1] = np.nan  # a non-finite dot
        d_all = rng.normal(size=(N, 3))
        row_tid = np.array(row_tid, np.int64)
        row_cam = np.array(row_cam, np.int64)
        started = rng.random(N) < 0.3
        pred = np.array([100 + p for p in range(0, P_true, 2)], np.int64)
        tids = np.array([100 + p for p in rng.permutation(P_true)] + [999], np.int64)
        state = {}
        for impl, f in (("nb", build_candidates), ("ref", build_candidates_ref)):
            ckeys = np.full((2 * len(tids) + 2, 4), -1, np.int64)
            cX = np.zeros((2 * len(tids) + 2, 3))
            # first build of half the candidates, then of all: the first half from the cache
            out1 = f(4, tids[: len(tids) // 2], row_tid, row_cam, started, pred, xy_all, d_all,
                     Rt, ckeys, cX, 0)
            out2 = f(4, tids, row_tid, row_cam, started, pred, xy_all, d_all, Rt, ckeys, cX,
                     out1[-1])
            state[impl] = (out1, out2, ckeys, cX)
        (a1, a2, ak, ax), (b1, b2, bk, bx) = state["nb"], state["ref"]
        for u, v in zip(a1 + a2, b1 + b2):
            np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
        n = a2[-1]
        assert n == len(tids)  # every candidate triangulated once
        np.testing.assert_array_equal(ak[:n], bk[:n])
        np.testing.assert_array_equal(ax[:n], bx[:n])
        X0 = a2[5]
        # the points are B.28 of the candidates' dots, as triangulate_nview_nb
        ok = np.isfinite(a2[0]).all(axis=2) & a2[2]
        np.testing.assert_array_equal(X0, triangulate_nview_nb(Rt, a2[0], ok))
        seen = (ok.sum(axis=0) >= 2)
        assert np.isfinite(X0[seen]).all() and np.isnan(X0[~seen]).all()


def test_segments_conflict_matches_reference():
    from reconstruct_node._kernels import segments_conflict, segments_conflict_ref

    rng = np.random.default_rng(5)
    S = 300
    cam = rng.integers(0, 4, S).astype(np.int64)
    t0 = rng.integers(0, 500, S).astype(np.int64)
    n = rng.integers(1, 40, S).astype(np.int64)
    hits = 0
    for _ in range(400):
        A = rng.choice(S, int(rng.integers(0, 6)), replace=False).astype(np.int64)
        B = rng.choice(S, int(rng.integers(0, 60)), replace=False).astype(np.int64)
        got = segments_conflict(A, B, cam, t0, n)
        assert got == segments_conflict_ref(A, B, cam, t0, n)
        hits += got
    assert 50 < hits < 350  # both answers exercised


def test_attach_select_matches_reference():
    """The attach choice with its re-triangulation test, against the numpy code it replaced."""
    from reconstruct_node._kernels import attach_select, attach_select_ref

    cams = _cams(dist=(0, 0, 0, 0, 0))
    Rt = np.stack([np.hstack([c.R, c.tvec[:, None]]) for c in cams])
    centers = np.stack([c.center_m for c in cams])
    counts = {"ok": 0, "refused": 0}
    for seed in range(12):
        rng = np.random.default_rng(seed)
        P = int(rng.integers(1, 14))
        pts = rng.uniform([-1, -1, 0.1], [1, 1, 1.9], (P, 3))

        def project(c, x):
            q = Rt[c, :, :3] @ x + Rt[c, :, 3]
            return q[:2] / q[2]

        held = rng.random((4, P)) > 0.45
        held[:2, 0] = True
        X = np.full((4, P, 2), np.nan)
        D = np.full((4, P, 3), np.nan)
        for c in range(4):
            for p in np.flatnonzero(held[c]):
                X[c, p] = project(c, pts[p]) + rng.normal(0, 2e-4, 2)
                d = pts[p] - centers[c]
                D[c, p] = d / np.linalg.norm(d)
        if P > 2:
            X[int(np.flatnonzero(held[:, 2])[0]) if held[:, 2].any() else 0, 2] = np.nan
        mask = np.isfinite(X[..., 0])
        xyz = triangulate_nview_nb(Rt, X, mask)
        L = int(rng.integers(1, 10))
        lc = rng.integers(0, 4, L).astype(np.int64)
        tgt = rng.integers(0, P, L)
        lp = pts[tgt] + rng.normal(0, 0.003, (L, 3))  # some too far for attach_m
        lp[rng.random(L) < 0.2] += rng.normal(0, 0.3, 3)
        xyl = np.array([project(int(c), x) for c, x in zip(lc, lp)]).reshape(L, 2)
        Dl = lp - centers[lc]
        Dl /= np.linalg.norm(Dl, axis=1, keepdims=True)
        for me, amb, att in ((0.007, 0.01, 0.0035), (0.05, 0.06, 0.02), (0.05, 0.06, 1e-4)):
            got = attach_select(centers, Rt, lc, Dl, xyl, np.ascontiguousarray(xyz), X, D,
                                held, me, amb, att)
            ref = attach_select_ref(centers, Rt, lc, Dl, xyl, np.ascontiguousarray(xyz), X, D,
                                    held, me, amb, att)
            np.testing.assert_array_equal(got[0], ref[0])
            np.testing.assert_array_equal(got[1], ref[1])
            from reconstruct_node._kernels import attach_choices
            pre = attach_choices(centers, lc, Dl, np.ascontiguousarray(xyz), held, me, amb)[0]
            counts["ok"] += int(got[0].sum())
            counts["refused"] += int((pre & ~got[0]).sum())
    assert counts["ok"] > 0 and counts["refused"] > 0  # both outcomes of the geometric test


def test_predict_claims_matches_reference():
    from reconstruct_node._kernels import predict_claims, predict_claims_ref

    n_claims = n_own = 0
    for seed in range(30):
        rng = np.random.default_rng(seed)
        L, Q = int(rng.integers(1, 12)), int(rng.integers(1, 8))
        d = rng.uniform(0, 0.06, (L, Q))
        d[rng.random((L, Q)) < 0.1] = np.inf
        if Q > 1 and L > 1:
            d[1, :2] = d[0, 0]  # a tie
        cams = rng.integers(0, 3, L).astype(np.int64)
        own = np.where(rng.random(L) < 0.2, rng.integers(0, Q, L), -1).astype(np.int64)
        for pm in (0.02, 0.05):
            got = predict_claims(d, cams, own, pm, 2 * pm)
            np.testing.assert_array_equal(got, predict_claims_ref(d, cams, own, pm, 2 * pm))
            n_claims += int(((got >= 0) & (own < 0)).sum())
            n_own += int((own >= 0).sum())
    assert n_claims > 0 and n_own > 0


def test_table_append_and_compact_match_reference():
    """table_append / table_compact against their numpy references: the id-indexed arrays,
    the pools (every row), the returned top and new count, and the two 'grow first' answers
    (which change nothing); segments run long enough that their blocks move twice."""
    from reconstruct_node._kernels import (table_append, table_append_ref, table_compact,
                                           table_compact_ref)

    rng = np.random.default_rng(2)

    def fresh():
        return [np.zeros(50, np.int64) for _ in range(5)] + [np.zeros((700, 2)),
                                                             np.zeros((700, 3))]

    arrs = {"nb": fresh(), "ref": fresh()}
    tops = {"nb": 0, "ref": 0}
    live: list = []
    n_moved = n_full = 0
    for t in range(80):
        live = [s for s in live if rng.random() < 0.93]
        live += [int(s) for s in rng.choice(np.arange(50), 3, replace=False)
                 if s not in live and rng.random() < 0.3 and arrs["ref"][2][s] == 0]
        ids = np.array(rng.permutation(live), np.int64)
        xy, d = rng.normal(size=(len(ids), 2)), rng.normal(size=(len(ids), 3))
        cam = int(rng.integers(0, 4))
        before = [a.copy() for a in arrs["nb"]]
        a = table_append(ids, t, cam, xy, d, *arrs["nb"], tops["nb"])
        b = table_append_ref(ids, t, cam, xy, d, *arrs["ref"], tops["ref"])
        assert a == b
        if a[0] < 0:
            n_full += 1
            for u, v in zip(arrs["nb"], before):
                np.testing.assert_array_equal(u, v)
            break
        tops = {"nb": a[0], "ref": b[0]}
        for u, v in zip(arrs["nb"], arrs["ref"]):
            np.testing.assert_array_equal(u, v)
        n_moved += int((arrs["nb"][4] > 8).sum())
    assert n_moved > 0 and n_full == 1  # blocks moved; the pool ran out (asked to grow)
    assert table_append(np.array([50], np.int64), 0, 0, np.zeros((1, 2)), np.zeros((1, 3)),
                        *arrs["nb"], tops["nb"]) == (-1, 0)  # an id beyond the arrays
    for u, v in zip(arrs["nb"], arrs["ref"]):
        np.testing.assert_array_equal(u, v)
    keep = np.array([s for s in range(50) if arrs["nb"][2][s] and s % 3], np.int64)
    new = {k: (np.zeros((700, 2)), np.zeros((700, 3))) for k in arrs}
    old_off, old_pool = arrs["nb"][3].copy(), arrs["nb"][6].copy()
    ta = table_compact(keep, *arrs["nb"][2:5], *arrs["nb"][5:], *new["nb"])
    tb = table_compact_ref(keep, *arrs["ref"][2:5], *arrs["ref"][5:], *new["ref"])
    assert ta == tb and 0 < ta < tops["nb"]
    for u, v in zip(arrs["nb"] + list(new["nb"]), arrs["ref"] + list(new["ref"])):
        np.testing.assert_array_equal(u, v)
    for s in keep.tolist():  # every kept segment's rows moved with their values
        o, o1, n = old_off[s], arrs["nb"][3][s], arrs["nb"][2][s]
        np.testing.assert_array_equal(new["nb"][1][o1:o1 + n], old_pool[o:o + n])


def test_rays_point_matches_reference():
    from reconstruct_node._kernels import rays_point, rays_point_ref

    cams = _cams(dist=(0, 0, 0, 0, 0))
    Rt = np.stack([np.hstack([c.R, c.tvec[:, None]]) for c in cams])
    centers = np.stack([c.center_m for c in cams])
    rng = np.random.default_rng(4)
    for k in range(40):
        K = int(rng.integers(1, 5))
        cs = rng.choice(4, K, replace=False).astype(np.int64)
        X = rng.uniform([-1, -1, 0.1], [1, 1, 1.9], 3)
        q = np.einsum("kij,j->ki", Rt[cs, :, :3], X) + Rt[cs, :, 3]
        xy = q[:, :2] / q[:, 2:] + rng.normal(0, 1e-3, (K, 2))
        D = X - centers[cs] + rng.normal(0, 0.003, (K, 3))
        D /= np.linalg.norm(D, axis=1, keepdims=True)
        if k % 7 == 3:
            xy[0] = np.nan  # a dot without coordinates: its ray still counts
        got = rays_point(Rt, centers, cs, xy, D)
        ref = rays_point_ref(Rt, centers, cs, xy, D)
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_array_equal(got[1], ref[1])
