"""Segmentation: numba kernels against the numpy references, the 3σ rules, adaptation."""
import numpy as np
import pytest

from tracker_node import _kernels
from tracker_node.segment import (BackgroundModel, Segmenter, bilinear_grad, blur_cv2, blur_numpy,
                                  segment_update_numpy)


def _bg(rng, h=60, w=80, n=10, noise=2.0):
    base = rng.uniform(40, 120, (h, w, 3))
    frames = [np.clip(base + rng.normal(0, noise, base.shape), 0, 255).astype(np.uint8)
              for _ in range(n)]
    return base, frames


@pytest.mark.parametrize("alpha", [0.0, 0.05])
def test_kernel_matches_numpy(alpha):
    rng = np.random.default_rng(1)
    base, frames = _bg(rng)
    bg = BackgroundModel.from_frames(frames)
    frame = np.clip(base + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8)
    m1, v1, m2, v2 = bg.mean.copy(), bg.var.copy(), bg.mean.copy(), bg.var.copy()
    f1 = np.zeros(bg.shape, np.float32)
    f2 = np.zeros(bg.shape, np.float32)
    n1 = _kernels.segment_update(frame, m1, v1, 3.0, alpha, 1.0, f1, 0, 60, 0, 80, 1, 0, 0, 0, 0, 0)
    n2 = segment_update_numpy(frame, m2, v2, 3.0, alpha, 1.0, f2)
    assert n1 == n2 and 0 < n1 < f1.size
    np.testing.assert_array_equal(f1, f2)
    np.testing.assert_allclose(m1, m2, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(v1, v2, rtol=1e-4, atol=1e-4)


def test_background_statistics():
    rng = np.random.default_rng(2)
    base, frames = _bg(rng, n=40)
    bg = BackgroundModel.from_frames(frames)
    np.testing.assert_allclose(bg.mean, base, atol=2.0)
    assert 2.5 < np.median(bg.var) < 5.5  # noise 2 DN, rounding
    with pytest.raises(ValueError, match="at least 2"):
        BackgroundModel.from_frames(frames[:1])


def test_three_sigma_rules_shadow_is_background():
    rng = np.random.default_rng(3)
    base, frames = _bg(rng, noise=1.5)
    seg = Segmenter(BackgroundModel.from_frames(frames), alpha=0.0)
    f = np.clip(base, 0, 255).astype(np.uint8)
    f[10:20, 10:20, 0] = np.clip(base[10:20, 10:20, 0] - 30, 0, 255)  # shadow: darker Y
    f[30:40, 10:20, 0] = np.clip(base[30:40, 10:20, 0] + 30, 0, 255)  # brighter: person
    f[10:20, 40:50, 1] = np.clip(base[10:20, 40:50, 1] + 20, 0, 255)  # chroma change
    seg(f)
    fg = seg.fg
    assert fg[10:20, 10:20].mean() < 0.05
    assert fg[30:40, 10:20].mean() > 0.95
    assert fg[10:20, 40:50].mean() > 0.95
    assert fg[45:, 60:].mean() < 0.05


def test_adaptive_update_follows_lighting():
    rng = np.random.default_rng(4)
    base, frames = _bg(rng, noise=1.0)
    fixed = Segmenter(BackgroundModel.from_frames(frames), alpha=0.0)
    adapt = Segmenter(BackgroundModel.from_frames(frames), alpha=0.05)
    for k in range(120):  # +15 % brightness, slowly
        g = 1 + 0.15 * k / 120
        f = np.clip(base * [g, 1, 1] + rng.normal(0, 1.0, base.shape), 0, 255).astype(np.uint8)
        fixed(f)
        adapt(f)
    assert fixed.fg.mean() > 0.5
    assert adapt.fg.mean() < 0.05


def test_blur_and_roi_match_reference():
    rng = np.random.default_rng(5)
    img = (rng.uniform(size=(50, 70)) > 0.5).astype(np.float32)
    np.testing.assert_allclose(blur_cv2(img, 3.0), blur_numpy(img, 3.0), atol=1e-5)
    base, frames = _bg(rng)
    bgm = BackgroundModel.from_frames(frames)
    f = frames[0].copy()
    f[20:40, 20:50, 0] = 250
    full = Segmenter(bgm, alpha=0.0)(f)
    roi = Segmenter(bgm, alpha=0.0)(f, roi=(25, 15, 55, 45))
    np.testing.assert_allclose(roi[15:45, 25:55], full[15:45, 25:55], atol=1e-6)
    ref = Segmenter(bgm, alpha=0.0, impl="numpy")(f)
    np.testing.assert_allclose(ref, full, atol=1e-5)


def test_bilinear_kernel_matches_numpy_and_gradient():
    rng = np.random.default_rng(6)
    img = blur_cv2(rng.uniform(size=(40, 50)).astype(np.float32), 2.0)
    uv = np.column_stack([rng.uniform(-2, 51, 200), rng.uniform(-2, 41, 200)])
    v1, g1 = bilinear_grad(img, uv, "numba")
    v2, g2 = bilinear_grad(img, uv, "numpy")
    np.testing.assert_allclose(v1, v2, atol=1e-6, equal_nan=True)
    np.testing.assert_allclose(g1, g2, atol=1e-6)
    inside = np.isfinite(v1)
    assert 0 < inside.sum() < 200
    eps = 1e-4  # the gradient is the derivative of the interpolant (away from pixel lines)
    p = np.array([[10.3, 12.6]])
    vp, _ = bilinear_grad(img, p + [eps, 0])
    vm, _ = bilinear_grad(img, p - [eps, 0])
    _, g = bilinear_grad(img, p)
    assert abs((vp - vm)[0] / (2 * eps) - g[0, 0]) < 1e-4


def test_errors():
    rng = np.random.default_rng(7)
    _, frames = _bg(rng)
    seg = Segmenter(BackgroundModel.from_frames(frames))
    with pytest.raises(ValueError, match="80x60"):
        seg(np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        seg(np.zeros((60, 80, 3), np.float32))
    with pytest.raises(ValueError, match="background model is missing"):
        Segmenter(None)
