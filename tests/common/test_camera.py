"""common.camera agrees with OpenCV (projectPoints, undistortPoints) to 1e-6 px."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from common.camera import Camera, rodrigues, rotation_to_rvec

TERM = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)


def cameras():
    """Lenses from none to strong, the thesis model, and tangential terms."""
    base = dict(width=640, height=480, rvec=[0.3, -0.2, 0.1], tvec=[0.1, -0.2, 4.0])
    yield Camera("pinhole", fx=800, fy=800, cx=319.5, cy=239.5, dist=np.zeros(5), **base)
    yield Camera("webcam", fx=820, fy=815, cx=325.0, cy=236.0,
                 dist=[-0.25, 0.08, 0.001, -0.0005, -0.01], **base)
    yield Camera("wide", fx=420, fy=421, cx=318.0, cy=242.0,
                 dist=[-0.32, 0.12, -0.0008, 0.0007, -0.02], **base)
    yield Camera.from_thesis("thesis", 640, 480, f=780.0, cx=320.0, cy=240.0, k1=-0.18,
                             rvec=[0.3, -0.2, 0.1], tvec=[0.1, -0.2, 4.0])


CAMS = list(cameras())


def points_in_view(cam, n=400, seed=0):
    """World points that project inside the image (undistortion is well posed there)."""
    rng = np.random.default_rng(seed)
    xy = np.column_stack([rng.uniform(-0.35, 0.35, n), rng.uniform(-0.27, 0.27, n)])
    z = rng.uniform(2.0, 6.0, n)
    p_cam = np.column_stack([xy * z[:, None], z])
    return (p_cam - cam.tvec) @ cam.R  # R.T (p - t)


@pytest.mark.parametrize("cam", CAMS, ids=lambda c: c.id)
def test_project_agrees_with_cv2_projectPoints(cam):
    X = points_in_view(cam)
    uv = cam.project(X)
    ref, _ = cv2.projectPoints(X.reshape(-1, 1, 3), cam.rvec, cam.tvec, cam.K, cam.dist)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-6, rtol=0)


@pytest.mark.parametrize("cam", CAMS, ids=lambda c: c.id)
def test_undistort_agrees_with_cv2_undistortPoints(cam):
    uv = cam.project(points_in_view(cam, seed=1))
    xy = cam.undistort(uv)
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist, None, None, None,
                              TERM).reshape(-1, 2)
    # compare in pixels (normalized * focal length)
    np.testing.assert_allclose(xy * [cam.fx, cam.fy], ref * [cam.fx, cam.fy], atol=1e-6, rtol=0)
    ref_px = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist, None, cam.K, None,
                                 TERM).reshape(-1, 2)
    np.testing.assert_allclose(cam.undistort_pixels(uv), ref_px, atol=1e-6, rtol=0)


@pytest.mark.parametrize("cam", CAMS, ids=lambda c: c.id)
def test_undistort_inverts_distort(cam):
    rng = np.random.default_rng(2)
    xy = np.column_stack([rng.uniform(-0.35, 0.35, 300), rng.uniform(-0.27, 0.27, 300)])
    uv = cam.normalized_to_pixels(xy)
    np.testing.assert_allclose(cam.undistort(uv) * cam.fx, xy * cam.fx, atol=1e-6)


def test_thesis_model_is_f_c_k1():
    c = Camera.from_thesis("t", 640, 480, f=700.0, cx=310.0, cy=250.0, k1=-0.2)
    assert c.fx == c.fy == 700.0 and (c.cx, c.cy) == (310.0, 250.0)
    np.testing.assert_array_equal(c.dist, [-0.2, 0, 0, 0, 0])
    # eq. 2.13: distorted = ideal * (1 + k1 r^2), pixels = f * distorted + c
    x, y = 0.2, -0.1
    r2 = x * x + y * y
    u, v = c.normalized_to_pixels(np.array([[x, y]]))[0]
    assert u == pytest.approx(700 * x * (1 - 0.2 * r2) + 310, abs=1e-9)
    assert v == pytest.approx(700 * y * (1 - 0.2 * r2) + 250, abs=1e-9)


@pytest.mark.parametrize("cam", CAMS, ids=lambda c: c.id)
def test_rays_pass_through_the_points(cam):
    X = points_in_view(cam, n=100, seed=3)
    o, d = cam.rays(cam.project(X))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(o, np.broadcast_to(cam.center_m, o.shape), atol=1e-12)
    v = X - o
    t = (v * d).sum(1)
    assert (t > 0).all()  # in front of the camera
    np.testing.assert_allclose(o + t[:, None] * d, X, atol=1e-8)


def test_projection_matrix_and_centre():
    cam = CAMS[0]
    X = points_in_view(cam, 20)
    h = np.column_stack([X, np.ones(len(X))]) @ cam.P.T
    np.testing.assert_allclose(h[:, :2] / h[:, 2:], cam.project(X), atol=1e-9)
    np.testing.assert_allclose(cam.R @ cam.center_m + cam.tvec, 0, atol=1e-12)


def test_behind_camera_is_nan_and_nan_propagates():
    cam = CAMS[1]
    behind = cam.center_m - 2.0 * cam.R[2]  # 2 m behind along the optical axis
    assert np.isnan(cam.project(behind[None])).all()
    out = cam.undistort(np.array([[np.nan, np.nan], [320.0, 240.0]]))
    assert np.isnan(out[0]).all() and np.isfinite(out[1]).all()


def test_rodrigues_agrees_with_cv2():
    rng = np.random.default_rng(4)
    for r in [np.zeros(3), np.array([1e-14, 0, 0]), *rng.normal(size=(20, 3))]:
        np.testing.assert_allclose(rodrigues(r), cv2.Rodrigues(r)[0], atol=1e-12)
        np.testing.assert_allclose(rodrigues(rotation_to_rvec(rodrigues(r))), rodrigues(r),
                                   atol=1e-12)


def test_look_at_centres_the_target():
    cam = Camera.look_at("c", 640, 480, 600.0, eye_m=[3.0, -4.0, 2.5], target_m=[0.0, 0.5, 1.0])
    np.testing.assert_allclose(cam.project(np.array([[0.0, 0.5, 1.0]]))[0], [319.5, 239.5],
                               atol=1e-9)
    np.testing.assert_allclose(cam.center_m, [3.0, -4.0, 2.5], atol=1e-12)
    above = cam.project(np.array([[0.0, 0.5, 1.5]]))[0]
    assert above[1] < 239.5  # world up is image up
    with pytest.raises(ValueError):
        Camera.look_at("c", 640, 480, 600.0, eye_m=[0, 0, 3.0], target_m=[0, 0, 0.0])


def test_bad_camera_arguments():
    with pytest.raises(ValueError, match="dist"):
        Camera("c", 640, 480, 1, 1, 0, 0, dist=np.zeros(6))
    with pytest.raises(ValueError, match="rvec and tvec"):
        Camera("c", 640, 480, 1, 1, 0, 0, rvec=np.zeros(3))
    with pytest.raises(ValueError, match="intrinsics only"):
        Camera("c", 640, 480, 1, 1, 0, 0).project(np.zeros((1, 3)))


def test_in_image_bounds():
    cam = CAMS[0]
    m = cam.in_image(np.array([[-0.5, -0.5], [639.5, 479.5], [-0.6, 10], [10, 479.6]]))
    assert m.tolist() == [True, True, False, False]


def test_rotation_cache_follows_rvec():
    """Camera.R is cached per rvec value: a changed (in place or reassigned) rvec gives its R."""
    cam = Camera.look_at("c", 640, 480, 500.0, (3.0, 0.0, 1.0), (0.0, 0.0, 1.0))
    R0 = cam.R.copy()
    assert cam.R is cam.R  # cached
    cam.rvec[0] += 0.1  # in place
    np.testing.assert_allclose(cam.R, rodrigues(cam.rvec))
    assert not np.allclose(cam.R, R0)
    cam.rvec = cam.rvec - np.array([0.1, 0.0, 0.0])  # reassigned
    np.testing.assert_allclose(cam.R, R0, atol=1e-12)
