"""Wand extrinsics on synthetic rigs (projected with common.camera.Camera, no simulator)."""
from __future__ import annotations

import numpy as np
import pytest

from common.camera import Camera
from reconstruct_node.calibration import synthetic as S
from reconstruct_node.calibration import wand as W


def _run(rig, ends, noise=0.1, seed=2, uv=None, true_uv=None, **kw):
    if uv is None:
        uv = S.observe(rig, ends, noise, np.random.default_rng(seed))
    shuffled = S.shuffle_ends(uv)
    kw.setdefault("max_frames", 700)
    res = W.calibrate_wand(S.intrinsics_only(rig), shuffled, 1.5, **kw)
    # the noise floor from the observations in their TRUE order (so that wrongly ordered ends
    # in res.uv_px cannot hide in both figures); frames res dropped as undecidable are dropped too
    truth_uv = np.where(np.isfinite(res.uv_px), uv if true_uv is None else true_uv, np.nan)
    floor = W.wand_figures(rig, truth_uv, 1.5)
    al = S.align_similarity(res.cameras, rig)
    dc, da = S.pose_errors(al, rig)
    return res, floor, dc, da


# -- two-view pieces ------------------------------------------------------------
def test_8point_and_decomposition_recover_relative_pose():
    rng = np.random.default_rng(0)
    X = rng.uniform([-1, -1, 4], [1, 1, 7], (50, 3))
    from common.camera import rodrigues
    R = rodrigues(np.array([0.1, -0.4, 0.05]))
    t = np.array([-1.0, 0.1, 0.2])
    X2 = X @ R.T + t
    x1 = X[:, :2] / X[:, 2:]
    x2 = X2[:, :2] / X2[:, 2:]
    E = W.essential_8point(x1, x2)
    h1 = np.c_[x1, np.ones(50)]
    h2 = np.c_[x2, np.ones(50)]
    assert np.abs((h2 @ E * h1).sum(1)).max() < 1e-10
    Rr, tr, n = W.decompose_essential(E, x1, x2)
    assert n == 50
    assert np.allclose(Rr, R, atol=1e-8)
    assert np.allclose(tr, t / np.linalg.norm(t), atol=1e-8)
    # 5-DOF refinement and the robust wrapper keep the exact answer
    Rr, tr, inl = W.relative_pose(x1, x2)
    assert inl.all() and np.allclose(Rr, R, atol=1e-7)


def test_8point_rejects_bad_shapes():
    with pytest.raises(ValueError, match="x1"):
        W.essential_8point(np.zeros((5, 2)), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="x1 and x2"):
        W.essential_8point(np.zeros((9, 2)), np.zeros((9, 3)))


# -- the default rig: the targets ---------------------------------------
@pytest.fixture(scope="module")
def default_run():
    rig = S.default_rig()
    ends = S.wand_motion(1800, rng=np.random.default_rng(1))
    return rig, _run(rig, ends, max_frames=None)


def test_default_rig_reaches_the_noise_floor(default_run):
    rig, (res, floor, dc, da) = default_run
    q = res.quality
    # the issue: rod-length std and 3-D ray residual <= 1.1x the noise floor
    assert q["rod_std_m"] <= 1.1 * floor["rod_std_m"], (q["rod_std_m"], floor["rod_std_m"])
    assert q["ray_residual_rms_m"] <= 1.1 * floor["ray_residual_rms_m"]
    assert abs(q["rod_mean_m"] - 1.5) < 1e-3
    assert floor["rod_std_m"] < 2e-3  # ~1 mm for VGA cameras 5 m away
    # poses before the floor step (rigidly aligned on camera 1): sub-mm, hundredths of a degree
    assert dc.max() < 1e-3 and da.max() < 0.01, (dc, da)
    assert q["reprojection_rms_px"] < 0.2
    assert res.world == "camera:cam1"
    assert not res.warnings
    assert set(res.per_camera) == {c.id for c in rig}


def test_default_rig_beats_the_thesis_alternation(default_run):
    """Our joint BA must beat the thesis's alternating structure/pose iteration."""
    rig, (res, floor, dc, da) = default_run
    from reconstruct_node.calibration.peers import thesis_alternation

    alt = thesis_alternation(S.intrinsics_only(rig), res.uv_px, 1.5, iterations=10)
    fa = W.wand_figures(alt, res.uv_px, 1.5)
    assert res.quality["ray_residual_rms_m"] <= fa["ray_residual_rms_m"]
    assert res.quality["rod_std_m"] <= fa["rod_std_m"] * 1.01  # rod std barely tells them apart


# -- robustness ------------------------------------------------------------------
def test_spurious_third_dot_and_dropped_frames():
    rig = S.default_rig()
    rng = np.random.default_rng(5)
    ends = S.wand_motion(1200, rng=rng)
    uv = S.observe(rig, ends, 0.1, rng)
    C, F = uv.shape[:2]
    dots = []
    for c in range(C):
        frames = []
        for f in range(F):
            if rng.random() < 0.02:          # dropped frame
                frames.append(None)
                continue
            d = uv[c, f]
            if not np.isfinite(d).all():
                frames.append(np.zeros((0, 2)))
                continue
            if rng.random() < 0.10:          # a third, spurious dot (a reflection)
                d = np.vstack([d, rng.uniform([0, 0], [640, 480])])
            frames.append(d[rng.permutation(len(d))])
        dots.append(frames)
    obs = W.wand_observations(dots)
    true_uv = np.where(np.isfinite(obs), uv, np.nan)  # the same two dots, in their true order
    res, floor, dc, da = _run(rig, ends, uv=obs, true_uv=true_uv)
    assert res.quality["rod_std_m"] <= 1.1 * floor["rod_std_m"]
    assert dc.max() < 2e-3 and da.max() < 0.02


def test_wrongly_matched_ends_are_outliers_not_errors():
    """A few frames where one camera paired a bulb with a reflection: robust loss copes."""
    rig = S.default_rig()
    rng = np.random.default_rng(6)
    ends = S.wand_motion(800, rng=rng)
    uv = S.observe(rig, ends, 0.1, rng)
    bad = rng.choice(uv.shape[1], 30, replace=False)
    uv[2, bad, 0] += rng.choice([-1, 1], (30, 2)) * rng.uniform(10, 40, (30, 2))
    res, floor, dc, da = _run(rig, ends, uv=uv, max_frames=None)
    assert res.quality["outlier_observations"] >= 25
    assert dc.max() < 2e-3 and da.max() < 0.02


def test_camera_seeing_half_the_volume_is_still_calibrated():
    rig = S.default_rig()
    rng = np.random.default_rng(7)
    ends = S.wand_motion(1600, rng=rng)
    uv = S.observe(rig, ends, 0.1, rng)
    mid_y = ends.mean(1)[:, 1]
    uv[3, mid_y > np.median(mid_y)] = np.nan   # camera 4 sees only one half
    res, floor, dc, da = _run(rig, ends, uv=uv)
    assert res.quality["rod_std_m"] <= 1.1 * floor["rod_std_m"]
    assert dc.max() < 2e-3 and da.max() < 0.02


def test_eight_camera_ring_without_frames_shared_with_camera_1():
    rig = S.default_rig(8, ring=True)
    rng = np.random.default_rng(8)
    ends = S.wand_motion(1000, rng=rng)
    uv = S.observe(rig, ends, 0.1, rng)
    # camera 5 (opposite camera 1) never sees the wand together with camera 1
    both = np.isfinite(uv[0]).all((1, 2)) & np.isfinite(uv[4]).all((1, 2))
    uv[4, both] = np.nan
    res, floor, dc, da = _run(rig, ends, uv=uv, max_frames=500)
    assert res.quality["rod_std_m"] <= 1.1 * floor["rod_std_m"]
    assert np.delete(dc, 4).max() < 2e-3 and np.delete(da, 4).max() < 0.02
    # camera 5 saw the wand in few frames, all at the edge of its view: placed, and flagged
    assert dc[4] < 0.01 and da[4] < 0.1
    assert any("camera cam5 is poorly constrained" in w for w in res.warnings)


def test_refine_intrinsics_recovers_focal_and_k1():
    rig = S.default_rig()
    rng = np.random.default_rng(9)
    ends = S.wand_motion(900, rng=rng)
    uv = S.observe(rig, ends, 0.1, rng)
    start = S.intrinsics_only(rig)
    start[2] = Camera(start[2].id, 640, 480, start[2].fx * 1.02, start[2].fy * 1.02, start[2].cx + 3,
                      start[2].cy - 2, start[2].dist + np.array([0.03, 0, 0, 0, 0]))
    plain = W.calibrate_wand(start, uv, 1.5, max_frames=450)
    res = W.calibrate_wand(start, uv, 1.5, refine_intrinsics=True, max_frames=450)
    assert abs(res.cameras[2].fx / rig[2].fx - 1) < 0.003
    assert abs(res.cameras[2].dist[0] - rig[2].dist[0]) < 0.01
    assert res.quality["reprojection_rms_px"] < plain.quality["reprojection_rms_px"]
    assert res.quality["reprojection_rms_px"] < 0.2


# -- operator errors ---------------------------------------------------------------
def test_disconnected_views_name_the_groups():
    rig = S.default_rig()
    ends = S.wand_motion(600, rng=np.random.default_rng(10))
    uv = S.observe(rig, ends, 0.1)
    uv[0:2, 300:] = np.nan
    uv[2:4, :300] = np.nan
    with pytest.raises(W.CalibrationError, match=r"\{cam1, cam2\} \| \{cam3, cam4\} never saw"):
        W.calibrate_wand(S.intrinsics_only(rig), uv, 1.5)


def test_too_few_frames_says_what_to_record():
    rig = S.default_rig()
    uv = S.observe(rig, S.wand_motion(30), 0.1)
    with pytest.raises(W.CalibrationError, match="only .* frames .* record again"):
        W.calibrate_wand(S.intrinsics_only(rig), uv, 1.5)


def test_wand_never_tilted_is_refused():
    rig = S.default_rig()
    uv = S.observe(rig, S.wand_motion(400, tilt_deg=0.0), 0.1)
    with pytest.raises(W.CalibrationError, match="never tilted"):
        W.calibrate_wand(S.intrinsics_only(rig), uv, 1.5)


def test_wand_in_one_plane_is_refused():
    rig = S.default_rig()
    ends = S.wand_motion(400, tilt_deg=30.0)
    ends[..., 0] = 0.2  # every bulb in the plane x = 0.2
    uv = S.observe(rig, ends, 0.1)
    with pytest.raises(W.CalibrationError, match="one plane"):
        W.calibrate_wand(S.intrinsics_only(rig), uv, 1.5)


def test_absurd_results_are_refused():
    rig = S.default_rig()
    collapsed = [c.with_extrinsics(c.rvec, np.zeros(3)) for c in rig]
    q = {"rod_mean_m": 1.5, "reprojection_rms_px": 0.1}
    with pytest.raises(W.CalibrationRefused, match="collapsed"):
        W._check_absurd(collapsed, q, 1.5)
    with pytest.raises(W.CalibrationRefused, match="rod is 1600.0 mm"):
        W._check_absurd(rig, {"rod_mean_m": 1.6, "reprojection_rms_px": 0.1}, 1.5)


def test_bad_arguments():
    rig = S.default_rig()
    with pytest.raises(ValueError, match="uv_px"):
        W.calibrate_wand(rig, np.zeros((4, 10, 3, 2)), 1.5)
    with pytest.raises(ValueError, match="rod_length_m"):
        W.calibrate_wand(rig, np.zeros((4, 10, 2, 2)), -1.0)


def test_cameras_mounted_rolled_180_and_90_degrees():
    """'Higher end first' is wrong for rolled cameras: the end order is solved with the geometry."""
    from common.camera import rodrigues, rotation_to_rvec

    rig = S.default_rig()
    for k, ang in [(2, np.pi), (3, np.pi / 2)]:
        Rr = rodrigues(np.array([0, 0, ang]))
        rig[k] = rig[k].with_extrinsics(rotation_to_rvec(Rr @ rig[k].R), Rr @ rig[k].tvec)
    ends = S.wand_motion(700, rng=np.random.default_rng(4))
    res, floor, dc, da = _run(rig, ends, max_frames=450)
    assert res.quality["rod_std_m"] <= 1.1 * floor["rod_std_m"]
    assert dc.max() < 2e-3 and da.max() < 0.02


def test_minimal_8point_sample_is_exact():
    """8 correspondences: the null vector is the 9th singular vector (regression)."""
    from common.camera import rodrigues

    rng = np.random.default_rng(1)
    X = rng.uniform([-1, -1, 4], [1, 1, 7], (8, 3))
    R = rodrigues(np.array([0.05, 0.3, -0.1]))
    t = np.array([1.0, 0.2, -0.1])
    X2 = X @ R.T + t
    E = W.essential_8point(X[:, :2] / X[:, 2:], X2[:, :2] / X2[:, 2:])
    Et = W.skew(t / np.linalg.norm(t)) @ R
    assert min(np.abs(E - Et).max(), np.abs(E + Et).max()) < 1e-8


def test_bench_rows_have_the_registry_schema():
    from reconstruct_node.calibration.bench import run

    rows = run(quick=True)
    impls = {r["impl"] for r in rows}
    assert {"lumocap (BA, rod)", "opencv USAC_MAGSAC", "thesis alternation x10"} <= impls
    for r in rows:
        assert r["bench"] == "calibrate" and r["ms"] > 0 and r["baseline_impl"] == "opencv USAC_MAGSAC"
    ours = next(r for r in rows if r["impl"] == "lumocap (BA, rod)")
    usac = next(r for r in rows if r["impl"] == "opencv USAC_MAGSAC")
    assert ours["centre_err_max_mm"] < usac["centre_err_max_mm"]
    assert ours["rod_std_mm"] <= 1.1 * ours["rod_std_floor_mm"]


@pytest.mark.parametrize("factor, refused", [(1.3, False), (1.6, True)])
def test_wrong_intrinsics_warn_or_are_refused(factor, refused):
    rig = S.default_rig()
    uv = S.observe(rig, S.wand_motion(600), 0.1)
    bad = [Camera(c.id, 640, 480, c.fx * factor, c.fy * factor, c.cx, c.cy) for c in rig]
    if refused:
        with pytest.raises(W.CalibrationRefused, match="refusing the calibration"):
            W.calibrate_wand(bad, uv, 1.5)
    else:
        res = W.calibrate_wand(bad, uv, 1.5)
        assert any("intrinsics are probably off" in w for w in res.warnings)
