"""Arm model: ARM.toml validation, eq. 2.1 kinematics, contour and exact Jacobians."""
import numpy as np
import pytest

from common.camera import Camera
from common.errors import InputError
from tracker_node.arm import (ArmModel, arm_contour, arm_from_dict, check_shoulder_in_view,
                              forward_kinematics, forward_kinematics_matrix, load_arm, save_arm,
                              sample_points)

ARM = ArmModel(0.30, 0.27, 0.18, 0.055, 0.045, 0.042, 0.032, shoulder_m=[0.0, 0.0, 1.0],
               theta0_rad=[-0.3, 0.9, 1.2, 1.0])


def thesis_cam():
    eye = np.array([1.25, 0.0, 1.35])
    return Camera.look_at("arm", 640, 480, 554.0, eye, eye + [-1, 0, -np.tan(np.pi / 6)],
                          dist=[-0.05, 0.01, 0.001, -0.001, 0.0])


def test_zero_pose_points_along_x():
    J, _ = forward_kinematics(ARM, np.zeros(4))
    np.testing.assert_allclose(J - ARM.shoulder_m, [[0, 0, 0], [0.30, 0, 0], [0.57, 0, 0],
                                                    [0.75, 0, 0]], atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_matches_eq_2_1_product(seed):
    th = np.random.default_rng(seed).uniform(-2, 2, 4)
    J, _ = forward_kinematics(ARM, th)
    P0 = np.array([[0.30, 0, 0], [0.57, 0, 0], [0.75, 0, 0]])
    np.testing.assert_allclose(forward_kinematics_matrix(ARM, th, P0) + ARM.shoulder_m, J[1:],
                               atol=1e-12)


def test_elbow_rotation_is_about_z_through_elbow():
    J, _ = forward_kinematics(ARM, [0, 0, 0, np.pi / 2])
    np.testing.assert_allclose(J[2] - ARM.shoulder_m, [0.30, 0.27, 0], atol=1e-12)


def _fd(fun, th, h=1e-6):
    cols = []
    for i in range(4):
        e = np.zeros(4)
        e[i] = h
        cols.append((fun(th + e) - fun(th - e)) / (2 * h))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("seed", range(4))
def test_jacobians_exact(seed):
    th = ARM.theta0_rad + np.random.default_rng(seed).normal(0, 0.3, 4)
    _, dJ = forward_kinematics(ARM, th)
    np.testing.assert_allclose(dJ, _fd(lambda t: forward_kinematics(ARM, t)[0], th), atol=1e-8)
    cam = thesis_cam()
    c = arm_contour(ARM, cam, th)
    np.testing.assert_allclose(c.d_ends, _fd(lambda t: arm_contour(ARM, cam, t).ends_px, th),
                               rtol=1e-5, atol=1e-4)
    uv, duv, off = sample_points(c)
    assert uv.shape == (100, 2) and off.shape == (100,)
    np.testing.assert_allclose(duv, _fd(lambda t: sample_points(arm_contour(ARM, cam, t))[0], th),
                               rtol=1e-5, atol=1e-4)


def test_contour_geometry():
    cam = thesis_cam()
    c = arm_contour(ARM, cam, ARM.theta0_rad)
    # the upper-arm sides are on either side of the projected axis, by r/z * f
    axis = c.joints_px[1] - c.joints_px[0]
    n = np.array([-axis[1], axis[0]]) / np.linalg.norm(axis)
    side_p = (c.ends_px[0].mean(0) - c.joints_px[:2].mean(0)) @ n
    side_m = (c.ends_px[1].mean(0) - c.joints_px[:2].mean(0)) @ n
    assert side_p > 5 and side_m < -5
    # the hand-tip line is centred on the projected hand tip
    np.testing.assert_allclose(c.ends_px[4].mean(0), c.joints_px[3], atol=1.0)
    check_shoulder_in_view(ARM, cam)


def test_shoulder_outside_view():
    cam = thesis_cam()
    far = ArmModel(**{**ARM.to_dict(), "shoulder_m": [0.0, 3.0, 1.0]})
    with pytest.raises(InputError, match="shoulder_m"):
        check_shoulder_in_view(far, cam)


def test_toml_round_trip_and_errors(tmp_path):
    p = tmp_path / "arm.toml"
    save_arm(ARM, p)
    back = load_arm(p)
    np.testing.assert_allclose(back.shape, ARM.shape)
    np.testing.assert_allclose(back.theta0_rad, ARM.theta0_rad)
    d = ARM.to_dict()
    for bad, key in [({**d, "L_fore_m": -1.0}, "L_fore_m"), ({**d, "shoulder_m": [1, 2]}, "shoulder_m"),
                     ({**d, "colour": 3}, "colour"), ({k: v for k, v in d.items() if k != "L_hand_m"},
                                                      "L_hand_m"),
                     ({**d, "theta0_rad": [0, 0, 0, "x"]}, "theta0_rad")]:
        with pytest.raises(InputError, match=key):
            arm_from_dict(bad, "arm.toml")
    with pytest.raises(InputError, match="does not exist"):
        load_arm(tmp_path / "none.toml")


@pytest.mark.parametrize("exact", [True, False])
def test_numba_contour_matches_numpy(exact):
    from tracker_node.arm import contour_ends
    cam = thesis_cam()
    rng = np.random.default_rng(9)
    for _ in range(5):
        th = ARM.theta0_rad + rng.normal(0, 0.4, 4)
        c = arm_contour(ARM, cam, th, exact)
        e, d = contour_ends(ARM, cam, th, exact)
        np.testing.assert_allclose(e, c.ends_px, atol=1e-9)
        np.testing.assert_allclose(d, c.d_ends, atol=1e-9)
