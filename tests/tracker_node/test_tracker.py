"""The tracker on rendered sequences (320×240 for speed), lost-track logic and bad input."""
import numpy as np
import pytest

from common.errors import InputError
from tracker_node import armsim
from tracker_node.arm import ArmModel, forward_kinematics
from tracker_node.segment import BackgroundModel
from tracker_node.tracker import ArmTracker

W, H = 320, 240


@pytest.fixture(scope="module")
def scene():
    arm = armsim.default_arm()
    cam = armsim.thesis_camera(W, H)
    rng = np.random.default_rng(0)
    sc = armsim.make_scene(arm, cam, rng=rng, light_drift=0.01)
    bg = BackgroundModel.from_frames([armsim.render_frame(sc, arm.theta0_rad, 0.0, person=False,
                                                          rng=rng) for _ in range(20)])
    return arm, cam, sc, bg


def _run(scene, traj, seconds):
    arm, cam, sc, bg = scene
    rng = np.random.default_rng(1)
    t = np.arange(int(seconds * 30)) / 30
    th = armsim.trajectory(arm, traj, t)
    tr = ArmTracker(arm, cam, bg, 30.0)
    out = []
    for i in range(len(t)):
        other = armsim.other_arm_joints(arm, t[i], th[i]) if traj == "cross" else None
        board = traj == "occlusion" and 1.6 <= t[i] < 2.0
        r = tr.step(armsim.render_frame(sc, th[i], t[i], other_arm=other, board=board, rng=rng))
        err = np.linalg.norm(r.joints_m[3] - forward_kinematics(arm, th[i])[0][3])
        out.append((t[i], r.state, err))
    return out, tr


def test_reach_is_tracked(scene):
    out, _ = _run(scene, "reach", 3.0)
    states = [s for _, s, _ in out]
    err = np.array([e for *_, e in out])
    assert states[0] == "init" and states.count("tracking") / len(states) > 0.9
    assert "lost" not in states
    assert np.sqrt((err ** 2).mean()) < 0.07  # 320×240; 640×480 figures in docs/tracker.md


def test_occlusion_lost_then_recovered(scene):
    out, _ = _run(scene, "occlusion", 3.0)
    during = [s for t, s, _ in out if 1.7 <= t < 2.0]
    after = [(s, e) for t, s, e in out if t >= 2.5]
    assert "lost" in during  # the board hides the whole arm
    assert all(s == "tracking" for s, _ in after)  # back within 0.5 s of the board leaving
    assert max(e for _, e in after) < 0.10


def test_garbage_frames_never_crash(scene):
    arm, cam, sc, bg = scene
    tr = ArmTracker(arm, cam, bg, 30.0)
    rng = np.random.default_rng(2)
    states = []
    for _ in range(12):
        r = tr.step(rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
        assert np.isfinite(r.joints_m).all() and np.isfinite(r.theta_rad).all()
        states.append(r.state)
    assert states[-1] in ("init", "lost") and "tracking" not in states
    tr.init()
    assert tr.state == "init"
    np.testing.assert_allclose(tr.x[:4], arm.theta0_rad)


def test_bad_input(scene):
    arm, cam, sc, bg = scene
    with pytest.raises(ValueError, match="background model is missing"):
        ArmTracker(arm, cam, None)
    with pytest.raises(ValueError, match="background model is 320x240"):
        ArmTracker(arm, armsim.thesis_camera(640, 480), bg)
    away = ArmModel(**{**arm.to_dict(), "shoulder_m": [0.0, 2.5, 1.1]})
    with pytest.raises(InputError, match="outside"):
        ArmTracker(away, cam, bg)
    tr = ArmTracker(arm, cam, bg)
    with pytest.raises(ValueError, match="640x480"):
        tr.step(np.zeros((480, 640, 3), np.uint8))


def test_online_shape_refinement():
    """Lengths supplied 2 cm too long converge (640×480; at 320×240 the forearm does not)."""
    from tracker_node.tracker import TrackerConfig
    arm = armsim.default_arm()
    cam = armsim.thesis_camera(640, 480)
    rng = np.random.default_rng(4)
    sc = armsim.make_scene(arm, cam, rng=rng)
    bg = BackgroundModel.from_frames([armsim.render_frame(sc, arm.theta0_rad, 0.0, person=False,
                                                          rng=rng) for _ in range(10)])
    wrong = arm.with_shape(arm.shape + [0.02, 0.02, 0, 0, 0, 0, 0])
    tr = ArmTracker(wrong, cam, bg, 30.0, TrackerConfig(refine_shape=True))
    t = np.arange(90) / 30
    th = armsim.trajectory(arm, "reach", t)
    for i in range(len(t)):
        r = tr.step(armsim.render_frame(sc, th[i], t[i], rng=rng))
    assert r.cov_diag.shape == (8,) and tr.x.shape == (10,)
    err = np.abs(r.shape[:2] - arm.shape[:2])
    assert err.max() < 0.008, err  # from 2 cm
    hand = forward_kinematics(arm, th[-1])[0][3]
    assert np.linalg.norm(r.joints_m[3] - hand) < 0.03
