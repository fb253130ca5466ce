"""Grouper bookkeeping: the segment table's id-indexed arrays the kernels read."""
from __future__ import annotations

import numpy as np

from reconstruct_node.correspond import SegmentTable


def test_segment_table_arrays_follow_the_dicts():
    rng = np.random.default_rng(3)
    tab = SegmentTable()
    next_id, live = 0, {0: [], 1: []}
    for t in range(200):
        for cam in (0, 1):
            keep = [s for s in live[cam] if rng.random() < 0.9]  # some segments end
            new = list(range(next_id, next_id + int(rng.integers(0, 4))))
            next_id += len(new)
            live[cam] = keep + new
            sids = np.array(rng.permutation(live[cam]), np.int64)
            tab.add(t, cam, sids, rng.normal(size=(len(sids), 2)), rng.normal(size=(len(sids), 3)))
        if t == 120:
            tab.forget_before(100)
    assert next_id > 64  # the arrays grew
    for s in tab.t0:
        assert tab.cam_a[s] == tab.cam[s]
        assert tab.t0_a[s] == tab.t0[s]
        assert tab.n_a[s] == len(tab.dirs[s])
        assert tab.t0_a[s] + tab.n_a[s] - 1 == tab.t1(s)


def test_dir_window_is_the_segment_rows_while_it_grows():
    """dir_window, dirs and xy (views of the table's pool, whose blocks move as segments grow
    and which compacts when segments are forgotten): always exactly the rows added, against
    a plain dict-of-lists model, C-contiguous for the kernels."""
    rng = np.random.default_rng(8)
    tab = SegmentTable()
    model_d: dict = {}
    model_xy: dict = {}
    t0: dict = {}
    next_id, live = 0, []
    n_compact = 0
    for t in range(700):
        live = [s for s in live if rng.random() < 0.97]
        new = list(range(next_id, next_id + int(rng.integers(0, 3))))
        next_id += len(new)
        live += new
        sids = np.array(rng.permutation(live), np.int64)
        xy, d = rng.normal(size=(len(sids), 2)), rng.normal(size=(len(sids), 3))
        tab.add(t, 0, sids, xy, d)
        for k, s in enumerate(sids.tolist()):
            t0.setdefault(s, t)
            model_d.setdefault(s, []).append(d[k].copy())
            model_xy.setdefault(s, []).append(xy[k].copy())
        if t % 50 == 49:
            pool = tab.pool_d
            tab.forget_before(t - 20)
            n_compact += tab.pool_d is not pool
            for s in [s for s in t0 if t0[s] + len(model_d[s]) - 1 < t - 20]:
                del t0[s], model_d[s], model_xy[s]
        assert sorted(tab.t0) == sorted(t0)
        for s in sids.tolist():
            t1 = tab.t1(s)
            assert t1 == t0[s] + len(model_d[s]) - 1
            np.testing.assert_array_equal(tab.dirs[s], np.array(model_d[s]))
            np.testing.assert_array_equal(tab.xy[s], np.array(model_xy[s]))
            for a, b in ((max(t0[s], t - 30), t1), (max(t0[s], t1 - 4), t1), (t0[s], t1),
                         (int(rng.integers(t0[s], t1 + 1)), t1), (t1, t1)):
                b = max(a, min(b, t1))
                got = tab.dir_window(s, a, b)
                want = np.array(model_d[s])[a - t0[s]:b - t0[s] + 1]
                assert got.shape == want.shape and got.flags["C_CONTIGUOUS"]
                np.testing.assert_array_equal(got, want)
    assert n_compact >= 1 and max(len(v) for v in model_d.values()) > 64  # blocks moved


def test_grouper_candidate_build_invariant_on_a_walk_with_dropouts():
    """build_candidates takes a candidate's dots from thread_of: on a walk with occlusion,
    dropped dots and stray dots, at every check they are exactly the grouper's groups."""
    from common.sim.actors import make_actor
    from common.sim.rig import default_rig
    from reconstruct_node.live import LiveReconstructor
    from reconstruct_node.simdots import project_dots

    cams = default_rig(4).cameras
    xyz = make_actor("builtin:walk", seconds=3.0, rate_hz=60.0, rng=3).xyz_m
    frames, _ = project_dots(cams, xyz, noise_px=0.1, occlude=True, seed=2)
    rng = np.random.default_rng(0)
    lr = LiveReconstructor(cams)
    lr.grouper.verify = True
    n_pts = 0
    for k, fr in enumerate(frames):
        uv = {}
        for i, c in enumerate(cams):
            d = np.asarray(fr[i], float).reshape(-1, 2)
            d = d[rng.random(len(d)) > 0.05]  # dropped dots break segments
            if k % 17 == 5:
                d = np.vstack([d, rng.uniform(0, 600, (2, 2))])  # strays
            uv[c.id] = d
        out = lr.step(k, uv)
        n_pts += int(np.isfinite(out.xyz_m[:, 0]).sum()) + len(out.unlabeled_m)
    assert n_pts > 10 * len(frames)
