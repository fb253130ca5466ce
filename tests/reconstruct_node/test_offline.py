"""Reconstruction core: segments, correspondence, triangulation, labelling, offline pipeline."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.camera import Camera
from common.conventions import MARKERS
from reconstruct_node.correspond import Grouper
from reconstruct_node.evaluate import evaluate
from reconstruct_node.label import LR_PAIRS, Labeller, LabelRules, LabelState, anatomy_labels
from reconstruct_node.offline import reconstruct_frames
from reconstruct_node.segments import SegmentRules, SegmentTracker, match_dots
from reconstruct_node.simdots import project_dots, ring_rig, synthetic_walk
from reconstruct_node.triangulate import refine_nview, triangulate_nview, two_ray_error

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
C3D = DATA / "markers_c3d_trc" / "cmu" / "07_01.c3d"


# -- segments ----------------------------------------------------------------
def test_match_dots_thesis_thresholds():
    rules = SegmentRules()
    pred = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [300.0, 0.0]])
    has_vel = np.array([True, True, False, False])
    uv = np.array([[1.0, 0.0],  # 1 px from seg 0: continues (velocity rule 1.5 px)
                   [101.6, 0.0],  # 1.6 px from seg 1: too far for the velocity rule
                   [205.0, 0.0],  # 5 px from seg 2: fine for the position rule (6 px)
                   [303.0, 0.0], [296.0, 0.0]])  # seg 3: second nearest 4 px < 6 px
    m = match_dots(pred, has_vel, uv, rules)
    assert m.tolist() == [0, -1, 2, -1]


def test_match_dots_unique_claims():
    pred = np.array([[0.0, 0.0], [0.5, 0.0]])
    uv = np.array([[0.25, 0.0], [50.0, 0.0]])
    m = match_dots(pred, np.array([True, True]), uv, SegmentRules())
    assert m.tolist() == [-1, -1]


def test_tracker_follows_moving_dots_and_ends_ambiguous_ones():
    tr = SegmentTracker(SegmentRules())
    ids = []
    for k in range(10):
        uv = np.array([[10.0 + 3 * k, 50.0], [200.0, 50.0 + 0.2 * k]])
        ids.append(tr.step(uv))
    # the moving dot (3 px/frame) breaks once at the start (6 px rule holds), then continues
    a = [i[0] for i in ids]
    b = [i[1] for i in ids]
    assert len(set(b)) == 1
    assert len(set(a[1:])) == 1
    with pytest.raises(ValueError, match="near_px"):
        SegmentRules(near_px=0)


# -- geometry ----------------------------------------------------------------
def test_two_ray_error_and_refinement():
    o1, o2 = np.zeros(3), np.array([1.0, 0, 0])
    d1 = np.array([0, 0, 1.0])
    d2 = np.array([0, 0, 1.0])
    assert two_ray_error(o1, d1, o2, d2) == pytest.approx(0.5)
    d3 = np.array([0, 1.0, 0])
    assert two_ray_error(o1, d1, np.array([0, 0, 0.2]) + [0.1, 0, 0], d3) == pytest.approx(0.05)
    cams = ring_rig(4)
    rng = np.random.default_rng(1)
    X = rng.uniform(-0.5, 0.5, (50, 3)) + [0, 0, 1]
    Rt = np.stack([np.hstack([c.R, c.tvec[:, None]]) for c in cams])
    f = np.array([c.fx for c in cams])
    xy = np.stack([c.undistort(c.project(X)) for c in cams])
    assert np.allclose(triangulate_nview(Rt, xy), X, atol=1e-9)
    noisy = xy + rng.normal(0, 0.3, xy.shape) / f[:, None, None]
    X0 = triangulate_nview(Rt, noisy)
    X1 = refine_nview(Rt, noisy, X0, None, f)

    def cost(Y):
        p = np.einsum("cij,nj->cni", Rt[:, :, :3], Y) + Rt[:, None, :, 3]
        return (((p[..., :2] / p[..., 2:] - noisy) * f[:, None, None]) ** 2).sum()

    assert cost(X1) <= cost(X0) + 1e-12


def test_ghost_of_fig_b4_is_not_reconstructed():
    """Two markers coplanar with two camera centres in one frame, then moving apart."""
    cams = [Camera.look_at("a", 640, 480, 600, (-3, -4, 1.5), (0, 0, 1)),
            Camera.look_at("b", 640, 480, 600, (3, -4, 1.5), (0, 0, 1))]
    T = 40
    t = np.arange(T)
    # both markers in the plane z = 1.5 (which holds both camera centres) at t = 0
    m1 = np.stack([-0.3 + 0.0 * t, 0.0 * t, 1.5 + 0.004 * t], 1)
    m2 = np.stack([0.3 + 0.0 * t, 0.5 + 0.0 * t, 1.5 - 0.004 * t], 1)
    xyz = np.stack([m1, m2], 1)
    frames, _ = project_dots(cams, xyz, noise_px=0.02, occlude=False)
    rec = reconstruct_frames(cams, frames, label=False)
    for k, fr in enumerate(rec.frames):
        if len(fr.tids):
            d = np.linalg.norm(fr.xyz_m[:, None] - xyz[k][None], axis=2).min(axis=1)
            assert (d < 0.01).all(), f"ghost at frame {k}"
    n = sum(len(fr.tids) for fr in rec.frames)
    assert n >= 2 * (T - 5)


# -- labelling ---------------------------------------------------------------
def test_anatomy_labels_a_walk_in_any_order():
    walk = synthetic_walk(2.0)
    rng = np.random.default_rng(0)
    for t in range(0, len(walk), 17):
        perm = rng.permutation(18)
        lab, cost = anatomy_labels(walk[t][perm])
        assert (lab == perm).all(), t
        assert cost < LabelRules().init_max_cost
    with pytest.raises(ValueError, match="start_pose"):
        anatomy_labels(walk[0], "sitting")
    lab, cost = anatomy_labels(walk[0][:10])
    assert (lab == -1).all() and cost == np.inf


def test_labeller_repairs_a_left_right_swap():
    walk = synthetic_walk(3.0)
    st = LabelState()
    lab = Labeller(LabelRules(), st)
    tids = np.arange(18)
    for t in range(60):  # statistics from correctly labelled frames
        out = lab.step(t, tids, walk[t])
    assert (out == np.arange(18)).all()
    a, b = LR_PAIRS[5]  # knees
    st.label_of[a], st.label_of[b] = b, a
    for t in range(60, 100):
        out = lab.step(t, tids, walk[t])
    assert out[a] == a and out[b] == b
    assert any(e["event"] == "swap" for e in st.events)


def test_new_thread_after_occlusion_gets_its_label():
    walk = synthetic_walk(3.0)
    lab = Labeller(LabelRules())
    tids = np.arange(18)
    for t in range(60):
        lab.step(t, tids, walk[t])
    # the left knee disappears, then comes back as a new thread 99
    keep = np.array([i for i in range(18) if i != MARKERS.index("LKNE")])
    for t in range(60, 70):
        lab.step(t, tids[keep], walk[t][keep])
    t2 = tids.copy()
    t2[MARKERS.index("LKNE")] = 99
    out = lab.step(70, t2, walk[70])
    assert out[MARKERS.index("LKNE")] == MARKERS.index("LKNE")



def test_marker_hidden_early_is_not_taken_for_its_mirror():
    """Issue 5 (CMU 07_01): LTOE hidden after 5 frames has too few samples of its own.

    Its new thread must get LTOE (from the mirrored RTOE statistics), and must not
    take RTOE's label when the right toe is hidden in turn.
    """
    walk = synthetic_walk(3.0)
    lab = Labeller(LabelRules())
    tids = np.arange(18)
    lt, rt = MARKERS.index("LTOE"), MARKERS.index("RTOE")
    for t in range(5):
        lab.step(t, tids, walk[t])
    keep = np.array([i for i in range(18) if i != lt])
    for t in range(5, 40):
        lab.step(t, tids[keep], walk[t][keep])
    t2 = tids.copy()
    t2[lt] = 99  # the left toe comes back as a new thread
    for t in range(40, 50):
        out = lab.step(t, t2, walk[t])
    assert out[lt] == lt
    keep = np.array([i for i in range(18) if i != rt])
    for t in range(50, 60):  # the right toe is hidden: its label is free
        out = lab.step(t, t2[keep], walk[t][keep])
    assert out[list(keep).index(lt)] == lt
    assert lab.state.label_of[99] == lt


@pytest.mark.skipif(not C3D.is_file(), reason=f"real data {C3D} not present")
def test_real_walk_session_toes_labelled(tmp_path):
    """Issue 5 regression: the simulated CMU 07_01 session (real detector, body occlusion)."""
    from common.calibration import load_calibration
    from common.markers import read_markers, to_marker_set
    from common.sessions import SessionReader
    from common.sim.session import simulate
    from reconstruct_node.session_io import load_dots

    simulate(f"c3d:{C3D}", tmp_path / "s", noise_px=0.1, seed=0, progress=False)
    gt = tmp_path / "s" / "ground_truth"
    cal = load_calibration(gt / "calibration.toml")
    data = load_dots(SessionReader(tmp_path / "s"), cal)
    cams = data["cameras"]
    rec = reconstruct_frames(cams, data["frames_uv"])
    truth = to_marker_set(read_markers(gt / "markers.c3d"), allow_missing=True)
    T = rec.xyz_m.shape[0]
    a = data["first_frame"] - truth.first_frame
    xyz_t = np.full((T, 18, 3), np.nan)
    lo, hi = max(a, 0), min(a + T, truth.n_frames)
    xyz_t[lo - a:hi - a] = truth.xyz_m[lo:hi]
    ev = evaluate(rec, xyz_t, [cal.camera(c.id) for c in cams], data["frames_uv"])
    assert ev["ghosts"] == 0
    assert ev["right_label_fraction"] >= 0.999
    # issue 5 target (99.33 % before the four-camera triples and the offline gap filling)
    assert ev["reconstructed_fraction"] >= 0.995
    assert ev["rms_over_floor"] <= 1.1
    assert rec.counters["gaps_filled"] > 0


# -- pipeline ----------------------------------------------------------------
def _run(xyz, cams, **kw):
    frames, _ = project_dots(cams, xyz, noise_px=0.1, seed=3, **kw)
    rec = reconstruct_frames(cams, frames)
    return rec, evaluate(rec, xyz, cams, frames)


def _sim_walk(seconds, seed):
    from common.sim.actors import make_actor

    return make_actor("builtin:walk", seconds=seconds, rate_hz=60.0, rng=seed).xyz_m


def _studio_rig(n=4):
    from common.sim.rig import default_rig

    return default_rig(n).cameras  # the simulated studio: distortion, one wide camera


def test_walk_reconstructed_and_labelled():
    cams = _studio_rig(4)
    xyz = _sim_walk(3.0, 0)
    rec, ev = _run(xyz, cams)
    assert ev["ghosts"] == 0
    assert ev["reconstructed_fraction"] >= 0.99
    assert ev["right_label_fraction"] >= 0.999
    assert ev["rms_over_floor"] <= 1.1
    assert any(e["event"] == "initial" for e in rec.events)
    assert rec.xyz_m.shape == (len(xyz), 18, 3)
    ok = np.isfinite(rec.xyz_m[..., 0])
    assert (rec.support[ok] > 0).all() and np.isfinite(rec.residual_m[ok]).all()


def test_starting_mid_walk_is_labelled():
    cams = _studio_rig(4)
    xyz = _sim_walk(5.0, 1)[100:]  # not a standing start
    rec, ev = _run(xyz, cams)
    assert ev["ghosts"] == 0
    assert ev["right_label_fraction"] >= 0.999
    assert ev["labelled_of_seen2"] >= 0.95


def _grouper_frame(cams, grouper, trackers, t, pts):
    from reconstruct_node.offline import rays_of

    sids, xys, ds = [], [], []
    for c, cam in enumerate(cams):
        uv = cam.project(pts)
        s = trackers[c].step(uv)
        xy, d = rays_of(cam, uv)
        grouper.table.add(t, c, s, xy, d)
        sids.append(s)
        xys.append(xy)
        ds.append(d)
    return grouper.step(t, sids, xys, ds)


def test_lone_dots_of_four_cameras_form_a_point_in_one_frame():
    """A fast marker whose segments are new in all four cameras (a toe at toe-off, CMU 07_01).

    Its four rays give four consistent triples; that is not an ambiguity (it was: every dot
    was in more than one triple, so none was linked and the marker-frame was lost).
    """
    cams = ring_rig(4)
    g = Grouper(cams)
    ids = [0]
    trackers = [SegmentTracker(SegmentRules(), ids) for _ in cams]
    fr = _grouper_frame(cams, g, trackers, 0, np.array([[0.1, 0.2, 1.0]]))
    assert len(fr.tids) == 1
    assert bin(int(fr.support[0])).count("1") >= 3
    assert np.linalg.norm(fr.xyz_m[0] - [0.1, 0.2, 1.0]) < 1e-6
    # two markers whose dots pair up two ways in one camera stay ambiguous only where they are
    g = Grouper(cams)
    ids = [0]
    trackers = [SegmentTracker(SegmentRules(), ids) for _ in cams]
    fr = _grouper_frame(cams, g, trackers, 0, np.array([[0.1, 0.2, 1.0], [-0.4, 0.1, 0.5]]))
    assert len(fr.tids) == 2
    d = np.linalg.norm(fr.xyz_m[:, None] - np.array([[0.1, 0.2, 1.0], [-0.4, 0.1, 0.5]])[None],
                       axis=2)
    assert (d.min(axis=1) < 1e-6).all()


def _fill_case(T=12, gap=(5, 7)):
    """Marker 0 moves fast along x; it is missing (never a point) in frames gap[0]..gap[1]."""
    from reconstruct_node.offline import rays_of

    cams = ring_rig(3)
    xyz = np.full((T, 18, 3), np.nan)
    t = np.arange(T)
    xyz[:, 0] = np.stack([0.05 * t + 0.002 * t ** 2, 0.1 + 0 * t, 1.0 + 0.01 * t], axis=1)
    xyz[:, 1] = [0.5, -0.5, 0.3]  # a static marker far away, always a point
    truth = xyz.copy()
    rec = xyz.copy()
    rec[gap[0]:gap[1] + 1, 0] = np.nan
    extras = []
    for k in range(T):
        xy, d, used = [], [], []
        for cam in cams:
            x_, d_ = rays_of(cam, cam.project(truth[k, :2]))
            xy.append(x_)
            d.append(d_)
            used.append(np.array([not (gap[0] <= k <= gap[1]), True]))
        extras.append((xy, d, used))
    return cams, truth, rec, extras


def test_fill_gaps_triangulates_free_dots_at_the_predicted_position():
    from reconstruct_node.offline import FillRules, fill_gaps

    cams, truth, rec, extras = _fill_case()
    res = np.full(rec.shape[:2], np.nan)
    sup = np.zeros(rec.shape[:2], np.int64)
    unl = [np.zeros((0, 3))] * len(rec)
    n = fill_gaps(cams, rec, res, sup, unl, extras, FillRules())
    assert n == 3
    assert np.abs(rec - truth)[np.isfinite(truth)].max() < 1e-6
    assert (sup[5:8, 0] == 7).all()  # three cameras
    # a second free dot near the prediction in every camera: ambiguous, nothing filled
    cams, truth, rec, extras = _fill_case()
    from reconstruct_node.offline import rays_of

    for k in (5, 6, 7):
        xy, d, used = extras[k]
        for c, cam in enumerate(cams):
            x2, d2 = rays_of(cam, cam.project(truth[k, :1] + [0.0, 0.0, 0.025]))
            xy[c] = np.concatenate([xy[c], x2])
            d[c] = np.concatenate([d[c], d2])
            used[c] = np.concatenate([used[c], [False]])
    n = fill_gaps(cams, rec, res, sup, unl, extras, FillRules())
    assert n == 0 and np.isnan(rec[5:8, 0]).all()
    # no prediction without labelled frames near enough
    cams, truth, rec, extras = _fill_case(gap=(3, 10))
    assert fill_gaps(cams, rec, res, sup, unl, extras, FillRules(max_gap=2, extrapolate=0)) == 0
    with pytest.raises(ValueError, match="predict_m"):
        FillRules(predict_m=0)


def test_grouper_rejects_camera_without_extrinsics():
    cam = Camera("x", 640, 480, 600, 600, 320, 240)
    with pytest.raises(ValueError, match="intrinsics only"):
        Grouper([cam, cam])


def test_bad_frames_shape():
    cams = ring_rig(3)
    with pytest.raises(ValueError, match="frames_uv"):
        reconstruct_frames(cams, [[np.zeros((0, 2))] * 2])


@pytest.mark.skipif(not C3D.is_file(), reason=f"real data {C3D} not present")
def test_real_walk_targets():
    from common.markers import read_markers, to_marker_set

    md = to_marker_set(read_markers(C3D))
    xyz = md.xyz_m - np.array([np.nanmean(md.xyz_m[..., 0]), np.nanmean(md.xyz_m[..., 1]), 0])
    rec, ev = _run(xyz, ring_rig(4))
    assert ev["ghosts"] == 0
    assert ev["reconstructed_fraction"] >= 0.995
    assert ev["right_label_fraction"] >= 0.999
    assert ev["rms_over_floor"] <= 1.1


# -- initial labelling from frames with a marker missing (issue 5) ------------
def test_anatomy_labels_with_a_marker_missing():
    walk = synthetic_walk(2.0, 60.0, seed=1)
    rng = np.random.default_rng(4)
    right = 0
    for t in range(0, 120, 10):
        for miss in (8, 12, 16):  # LWRI, LKNE, LTOE
            keep = rng.permutation([i for i in range(18) if i != miss])
            lab, cost = anatomy_labels(walk[t][keep], max_missing=1)
            assert not (lab[lab >= 0] != keep[lab >= 0]).any()  # never a wrong label
            right += cost < LabelRules().init_max_cost and (lab >= 0).sum() >= 14
            # the default keeps the old contract: 18 points needed
            assert anatomy_labels(walk[t][keep])[1] == np.inf
    assert right >= 30  # of 36


def _hidden_walk(hide, frames, seconds=4.0):
    cams = ring_rig(4)
    xyz = _sim_walk(seconds, 3)
    xyz[frames, hide] = np.nan
    dots, _ = project_dots(cams, xyz, noise_px=0.1, seed=5)
    return cams, xyz, dots


def test_live_labelling_of_a_take_whose_first_frames_miss_a_marker():
    """The first 2 s never show LWRI: labelled from 17 points, LWRI labelled when it appears."""
    from reconstruct_node.live import LiveReconstructor

    hide = MARKERS.index("LWRI")
    cams, xyz, dots = _hidden_walk(hide, slice(0, 120))
    rec = LiveReconstructor(cams)
    first, wrist, wrong, n = None, None, 0, 0
    for k, fr in enumerate(dots):
        out = rec.step(k, {c.id: fr[i] for i, c in enumerate(cams)})
        ok = np.isfinite(out.xyz_m[:, 0])
        if ok.any() and first is None:
            first = k
        if ok[hide] and wrist is None:
            wrist = k
        err = np.linalg.norm(out.xyz_m[ok] - xyz[k][ok], axis=1)
        wrong += int((np.nan_to_num(err, nan=1.0) > 0.02).sum())
        n += int(ok.sum())
    ev = [e for e in rec.labeller.state.events if e["event"] == "initial"]
    assert ev and ev[0]["partial"]
    assert first is not None and first < 100  # needed a full frame before: frame >= 120
    assert wrist is not None and 120 <= wrist < 160
    assert wrong <= 0.001 * n


def test_offline_labelling_when_no_frame_has_every_marker():
    hide = MARKERS.index("LTOE")
    cams, xyz, dots = _hidden_walk(hide, slice(None), seconds=3.0)
    rec = reconstruct_frames(cams, dots)
    ev = evaluate(rec, xyz, cams, dots)
    init = [e for e in rec.events if e["event"] == "initial"]
    assert init and init[0]["partial"]
    assert ev["right_label_fraction"] >= 0.999 and ev["wrong_labels"] == 0
    labelled = np.isfinite(rec.xyz_m[..., 0]).mean(axis=0)
    assert labelled[hide] == 0  # no thread takes the label of the marker never seen
    others = np.delete(labelled, hide)
    assert (others > 0.4).all() and (others > 0.9).sum() >= 15  # (RHIP is often occluded)


def test_segment_table_frees_forgotten_rows_as_fast_as_segments_end():
    """Forgotten segments' rows are reclaimed as fast as segments end: 4 cameras each ending
    10 one-frame segments a frame (flickering stray dots) for 2000 frames keep the row pools
    bounded (80,000 segments, 40 alive at a time: compaction keeps the pool at a few
    thousand rows instead of 80,000 blocks)."""
    import numpy as np

    from reconstruct_node.correspond import SegmentTable

    tab = SegmentTable()
    sid = 0
    for t in range(2000):
        for c in range(4):
            ids = np.arange(sid, sid + 10)
            sid += 10
            tab.add(t, c, ids, np.zeros((10, 2)), np.zeros((10, 3)))
        tab.forget_before(t)
    assert len(tab.t0) == 40
    assert tab._top <= 8192 and len(tab.pool_d) <= 8192 and len(tab.pool_xy) <= 8192
