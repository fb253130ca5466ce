"""Dot detector: numba kernel against the numpy reference, tie-breaking, caps, rejection, accuracy."""
import numpy as np
import pytest

from capture_node import spots
from capture_node.detect import ESTIMATORS, Detector, detect_reference


def _random_frame(rng, shape, n, dtype=np.uint8, plateaus=True):
    img, uv, pk = spots.render(shape, n, rng, dtype=dtype)
    if plateaus:
        # saturated square and a U-shaped plateau; flat lamp-like blob
        y, x = shape[0] // 3, shape[1] // 3
        img[y:y + 4, x:x + 4] = np.iinfo(dtype).max
        return img
    return img


@pytest.mark.parametrize("estimator", sorted(ESTIMATORS))
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_kernel_matches_reference(estimator, dtype):
    rng = np.random.default_rng(11)
    for shape, n in (((60, 80), 6), ((97, 131), 12)):
        for _ in range(3):
            img = _random_frame(rng, shape, n, dtype)
            H, W = shape
            for thr in (6.0, 25.0):
                d = Detector(W, H, threshold=thr, background=8.0, estimator=estimator)
                got = d.detect(img)
                ref, over, rej = detect_reference(img, thr, 8.0, estimator=estimator,
                                                  return_counts=True)
                assert got.shape == ref.shape
                np.testing.assert_allclose(got, ref, atol=2e-4)
                assert d.overflow == over and d.last_rejected == rej


def test_kernel_matches_reference_pure_noise_low_threshold():
    """Many maxima, many ties: uniform noise with a threshold near the background."""
    rng = np.random.default_rng(3)
    img = rng.integers(0, 12, (64, 96)).astype(np.uint8)
    d = Detector(96, 64, threshold=0.5, background=4.0, max_dots=4096, estimator="logparabola")
    got = d.detect(img)
    ref = detect_reference(img, 0.5, 4.0, estimator="logparabola", max_dots=4096)
    assert len(got) > 50
    np.testing.assert_allclose(got, ref, atol=1e-5)


def test_background_image_and_mask_match_reference():
    rng = np.random.default_rng(5)
    img, uv, _ = spots.render((80, 120), 8, rng)
    bg = np.full((80, 120), 8.0)
    bg[:, 60:] = 12.0
    mask = np.ones((80, 120), np.uint8)
    mask[:, :30] = 0
    d = Detector(120, 80, threshold=20.0, background=bg, mask=mask)
    got = d.detect(img)
    ref = detect_reference(img, 20.0, bg, mask=mask)
    np.testing.assert_allclose(got, ref, atol=2e-4)
    assert (got[:, 0] >= 29).all()
    n_masked = int((uv[:, 0] < 29.5).sum())
    assert len(got) == 8 - n_masked


def test_plateau_yields_one_dot():
    img = np.full((40, 40), 8, np.uint8)
    img[10:16, 10:16] = 250  # saturated square: a plateau in the blurred image
    # U-shaped plateau: two arms whose tops are both "first" in their neighbourhoods
    img[25:32, 20] = 200
    img[25:32, 26] = 200
    img[31, 20:27] = 200
    d = Detector(40, 40, threshold=20, background=8.0, max_width_px=30, max_elongation=10)
    dots = d.detect(img)
    ref = detect_reference(img, 20, 8.0, max_width_px=30, max_elongation=10)
    np.testing.assert_allclose(dots, ref, atol=1e-5)
    near_sq = np.hypot(dots[:, 0] - 12.5, dots[:, 1] - 12.5) < 2
    assert near_sq.sum() == 1
    np.testing.assert_allclose(dots[near_sq][0, :2], [12.5, 12.5], atol=1e-6)


def test_two_pixel_tie_is_refined_not_snapped():
    """An accidental tie of the integer blur must not move the dot to the tie's centroid."""
    img = np.full((21, 21), 8, np.uint8)
    img[9:12, 9:13] = [[40, 90, 90, 40], [90, 200, 200, 90], [40, 90, 90, 40]]
    dots = Detector(21, 21, threshold=10, background=8.0).detect(img)
    assert len(dots) == 1
    np.testing.assert_allclose(dots[0, :2], [10.5, 10.0], atol=0.02)


def test_max_dots_cap_and_overflow():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 60, (120, 160)).astype(np.uint8)
    d = Detector(160, 120, threshold=1.0, background=20.0, max_dots=50)
    dots = d.detect(img)
    assert len(dots) == 50
    assert d.overflow > 100
    full = Detector(160, 120, threshold=1.0, background=20.0, max_dots=100000).detect(img)
    assert d.overflow == len(full) - 50
    # the brightest are kept
    assert dots[:, 2].min() >= np.sort(full[:, 2])[-50] - 1e-6


def test_rejects_big_and_elongated_blobs():
    shape = (80, 120)
    big = spots.spot_expectation(shape, [[30, 40]], [150], sigma_px=6.0)
    streak = spots.spot_expectation(shape, [[80 + k * 0.5, 40] for k in range(24)], [60],
                                    sigma_px=1.0)
    good = spots.spot_expectation(shape, [[100, 20]], [150]) - 8.0
    img = np.clip(np.rint(big + streak - 8.0 + good), 0, 255).astype(np.uint8)
    d = Detector(120, 80, threshold=15, background=8.0)
    dots = d.detect(img)
    assert len(dots) == 1
    np.testing.assert_allclose(dots[0, :2], [100, 20], atol=0.05)
    assert d.last_rejected >= 2


def test_bad_frames_raise_value_error():
    d = Detector(64, 48)
    with pytest.raises(ValueError, match="shape"):
        d.detect(np.zeros((40, 64), np.uint8))
    with pytest.raises(ValueError, match="dtype"):
        d.detect(np.zeros((48, 64), np.float32))
    with pytest.raises(ValueError, match="grayscale"):
        d.detect(np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="estimator"):
        Detector(64, 48, estimator="nope")


def test_accuracy_and_false_positives():
    """Default estimator near the Cramer-Rao bound, all spots found, none on noise frames."""
    rng = np.random.default_rng(2)
    d = Detector(320, 240)  # automatic background and threshold
    errs, crb2, found, total = [], [], 0, 0
    for _ in range(25):
        img, uv, peaks = spots.render((240, 320), 30, rng)
        dots = d.detect(img)
        dist = np.linalg.norm(dots[:, None, :2] - uv[None], axis=2)
        j = dist.argmin(axis=0)
        ok = dist[j, np.arange(len(uv))] < 1.0
        found += int(ok.sum())
        total += len(uv)
        assert len(dots) == len(uv)
        errs.append(dots[j[ok], :2] - uv[ok])
        crb2 += [spots.cramer_rao_px(p, n_phase=4) ** 2 for p in peaks[ok]]
    assert found == total
    e = np.concatenate(errs)
    rms = np.sqrt((e ** 2).mean(axis=0))
    crb = np.sqrt(np.mean(crb2))
    assert (rms < 1.25 * crb).all(), (rms, crb)
    for _ in range(10):
        noise = spots.add_noise(np.full((240, 320), spots.BACKGROUND_DN), rng)
        assert len(d.detect(noise)) == 0


def test_profile_jacobian_table_and_fast_model_match_exact():
    """The tabulated first Gauss-Newton step and the two-exponential model against scipy erf."""
    from capture_node import _kernels as K
    from capture_node.detect import _int_gauss_ref

    n = 2 * K.MARGINAL_RADIUS + 1
    scr = np.empty((8, n + 1))
    rng = np.random.default_rng(4)
    for phi, s in [(p, K.PROFILE_S0) for p in rng.uniform(2.0, 4.0, 40)] + [
            (2.0, K.PROFILE_S0), (4.0, K.PROFILE_S0), (1.5, K.PROFILE_S0), (3.3, 0.9), (2.7, 1.7)]:
        x0 = 17
        K._profile_jac(x0, n, x0 + phi, s, scr)
        g, du, ds = _int_gauss_ref(x0 + np.arange(n, dtype=np.float64), x0 + phi, s)
        np.testing.assert_allclose(scr[2, :n], g, atol=1e-6)
        np.testing.assert_allclose(scr[3, :n], du, atol=2e-6)
        np.testing.assert_allclose(scr[4, :n], ds, atol=2e-6)


@pytest.mark.parametrize("thr", [6.0, 20.0, 130.0])
def test_strip_word_path_matches_reference(thr):
    """Word path (uint8, width % 8 == 0; strips of 8 rows, a partial last strip, spots across
    strip boundaries and at the left/right edges) and, for thr >= 127 DN, the row path."""
    rng = np.random.default_rng(21)
    H, W = 123, 160
    img, uv, _ = spots.render((H, W), 30, rng)
    img[7:10, 0:3] = 200  # across a strip boundary, at the left edge
    img[64:66, W - 2:] = 180  # at the right edge
    d = Detector(W, H, threshold=thr, background=8.0)
    got = d.detect(img)
    ref, over, rej = detect_reference(img, thr, 8.0, return_counts=True)
    assert got.shape == ref.shape and (thr > 100 or len(ref) >= 25)
    np.testing.assert_allclose(got, ref, atol=2e-4)
    assert d.last_rejected == rej


def _matches_reference(img, thr, estimator):
    """Assert the kernel's dots and rejected count on ``img`` (background 8 DN, lax shape limits)
    equal the reference's; returns the number of dots."""
    H, W = img.shape
    kw = dict(estimator=estimator, max_dots=4096, max_width_px=40.0, max_elongation=40.0)
    d = Detector(W, H, threshold=thr, background=8.0, **kw)
    got = d.detect(img)
    ref, over, rej = detect_reference(img, thr, 8.0, return_counts=True, **kw)
    assert got.shape == ref.shape, (W, H, thr)
    np.testing.assert_allclose(got, ref, atol=2e-4)
    assert d.last_rejected == rej
    return len(ref)


def test_word_path_random_blobs_at_edges_and_strip_boundaries_match_reference():
    """Word path (uint8, width % 8 == 0) on small frames with random rectangular blobs, many of
    them wider than 16 columns, cut by the frame's edges or by strip boundaries, against the
    reference: every tile shape (several words, the first and last columns, one-row strips)."""
    rng = np.random.default_rng(2)
    checked = 0
    for _ in range(150):
        W = int(rng.choice([24, 32, 40, 48, 64, 96]))
        H = int(rng.integers(9, 60))
        img = rng.normal(8.0, 2.0, (H, W)).clip(0, 255).astype(np.uint8)
        for _ in range(int(rng.integers(1, 8))):
            h = int(rng.integers(1, 6))
            w = int(rng.choice([1, 2, 3, 5, 8, 15, 17, 20, 30]))
            y = int(rng.integers(0, H))
            x = int(rng.choice([rng.integers(0, 4), rng.integers(W - 4, W), rng.integers(0, W)]))
            blk = img[y:y + h, x:x + w]
            blk[...] = np.maximum(blk, rng.integers(40, 255, blk.shape))
        thr = float(rng.choice([6.0, 20.0, 60.0]))
        est = str(rng.choice(["logparabola", "gauss"]))
        checked += _matches_reference(img, thr, est)
    assert checked > 400
    # cold pixels at exactly the raw threshold beside a few hot ones: blurred maxima at the very
    # edge of the hot pixels' dilated bounding box, where a box one pixel short misses dots
    rt = 28  # floor(background 8 + threshold 20)
    edge_dots = 0
    for _ in range(200):
        W = int(rng.choice([24, 32, 64]))
        H = int(rng.integers(9, 40))
        img = np.full((H, W), 8, np.uint8)
        for _ in range(6):
            y, x = int(rng.integers(0, H)), int(rng.integers(0, W))
            p = img[y:y + 5, x:x + 6]
            u = rng.random(p.shape)
            p[u < 0.7] = rt
            p[u < 0.1] = rt + 1
        edge_dots += _matches_reference(img, 20.0, "logparabola")
    assert edge_dots > 200


def test_frame_types_alternate_on_one_detector():
    """The typed entry point kept per frame dtype: uint8 / uint16, writeable / read-only frames
    (replayed frames are read-only) and non-contiguous views on one detector all match the
    reference; a byte-swapped frame is refused."""
    rng = np.random.default_rng(8)
    H, W = 60, 80
    d = Detector(W, H, threshold=20.0, background=8.0)
    frames = []
    for dtype in (np.uint8, np.uint16, np.uint8):
        img = _random_frame(rng, (H, W), 8, dtype, plateaus=False)
        frames.append(img)
        ro = img.copy()  # (read-only frames share the writeable ones' compiled kernel)
        ro.flags.writeable = False
        frames.append(ro)
        wide = np.zeros((H, 2 * W), dtype)
        wide[:, ::2] = img
        frames.append(wide[:, ::2])  # not contiguous
    for img in frames:
        got = d.detect(img)
        ref = detect_reference(np.ascontiguousarray(img), 20.0, 8.0)
        assert got.shape == ref.shape and len(ref) >= 6
        np.testing.assert_allclose(got, ref, atol=2e-4)
    with pytest.raises(ValueError, match="dtype"):
        d.detect(frames[0].astype(">u2"))


def test_warm_up_on_a_blank_frame_does_not_stand_as_the_background():
    """The node warms the kernels on a blank frame; the automatic threshold must come from the
    first real frame, not from that blank one (level 0, threshold at its floor: the whole noisy
    background of a real frame is then above it, and every noise maximum is a candidate that
    the shape test has to reject, for BACKGROUND_EVERY frames)."""
    rng = np.random.default_rng(5)
    img, uv, _ = spots.render((240, 320), 12, rng)
    warm = Detector(320, 240, max_dots=4096)
    warm.detect(np.zeros((240, 320), np.uint8))
    warm.detect(img)  # what a node did before restart_background existed
    assert warm.background_level == 0.0 and warm.last_rejected > 100
    warm.restart_background()
    fresh = Detector(320, 240, max_dots=4096)
    want = fresh.detect(img)
    got = warm.detect(img)
    assert warm.background_level == fresh.background_level > 5.0
    assert warm.last_rejected == fresh.last_rejected < 5
    assert len(got) == len(want) == 12
    np.testing.assert_array_equal(got, want)


def test_writeable_read_only_and_unaligned_frames_share_one_specialisation():
    """The frame is typed read-only and unaligned for numba: writeable, read-only (replayed)
    and unaligned uint8 frames run the same compiled kernel (each specialisation costs ~20 s of
    cold compilation) and give the same dots."""
    from capture_node import _kernels

    rng = np.random.default_rng(21)
    H, W = 60, 80
    img = _random_frame(rng, (H, W), 8, np.uint8, plateaus=False)
    ro = img.copy()
    ro.flags.writeable = False
    buf = np.zeros(H * W + 1, np.uint8)[1:]  # data one byte past an aligned allocation
    un = buf.reshape(H, W)
    un[:] = img
    assert not un.view(np.uint64).flags.aligned
    d = Detector(W, H, threshold=20.0, background=8.0)
    got = [d.detect(f) for f in (img, ro, un)]
    ref = detect_reference(img, 20.0, 8.0)
    assert len(ref) >= 6
    for g in got:
        np.testing.assert_array_equal(g, got[0])
        np.testing.assert_allclose(g, ref, atol=2e-4)
    assert len(d._entry) == 1
    k = _kernels.detect_select
    if hasattr(k, "overloads"):  # not with NUMBA_DISABLE_JIT
        u8 = [sig for sig in k.overloads if sig[0].dtype.name == "uint8"]
        assert len(u8) == 1 and not u8[0][0].mutable and not u8[0][0].aligned


def test_visit_stamps_cleared_before_they_overflow():
    """The plateau flood stamps are cleared by the kernel when the flood id reaches its limit
    (stale stamps from earlier frames would otherwise hide this frame's plateaus)."""
    rng = np.random.default_rng(4)
    H, W = 60, 80
    d = Detector(W, H, threshold=6.0, background=8.0, estimator="logparabola", max_dots=4096)
    d._params[10] = 5  # a limit a few frames reach (two plateau floods a frame at least)
    cleared = 0
    for i in range(6):
        img = _random_frame(rng, (H, W), 8, np.uint8)
        img[5:9, 5:9] = 250  # a saturated plateau: one flood a frame at least
        before = d._params[8]
        got = d.detect(img)
        ref = detect_reference(img, 6.0, 8.0, estimator="logparabola", max_dots=4096)
        np.testing.assert_allclose(got, ref, atol=1e-5)
        cleared += d._params[8] < before
    assert cleared >= 1


def test_detect_copy_false_returns_a_view_of_the_detectors_buffer():
    """``detect(frame, copy=False)`` gives the same dots as a copy, as a view of the detector's
    own buffer (nothing allocated per call for the result), overwritten by the next call."""
    rng = np.random.default_rng(8)
    H, W = 60, 80
    a = _random_frame(rng, (H, W), 6, np.uint8, plateaus=False)
    b = _random_frame(rng, (H, W), 3, np.uint8, plateaus=False)
    d = Detector(W, H, threshold=20.0, background=8.0)
    ref_a = d.detect(a)
    ref_b = d.detect(b)
    assert len(ref_a) != len(ref_b)
    va = d.detect(a, copy=False)
    np.testing.assert_array_equal(va, ref_a)
    assert va.base is d._dots and va.dtype == np.float32
    vb = d.detect(b, copy=False)
    np.testing.assert_array_equal(vb, ref_b)
    assert np.shares_memory(va, vb)  # the view is valid until the next call only
    c = d.detect(a)  # the default is a copy of its own
    assert not np.shares_memory(c, d._dots)
    np.testing.assert_array_equal(c, ref_a)


def test_kernel_leaves_a_non_contiguous_frame_untouched():
    """The typed entry point does not check the layout: the kernel checks the strides and
    returns N = -1 for a frame that is not C-contiguous, without writing anything; detect()
    then passes a contiguous copy (same dots as the contiguous frame)."""
    rng = np.random.default_rng(9)
    H, W = 60, 80
    d = Detector(W, H, threshold=20.0, background=8.0)
    for dtype in (np.uint8, np.uint16):
        img = _random_frame(rng, (H, W), 6, dtype, plateaus=False)
        want = d.detect(img)
        assert len(want) >= 4
        wide = np.zeros((H, 2 * W), dtype)
        wide[:, ::2] = img
        nc = wide[:, ::2]
        fn = d._fn8 if dtype == np.uint8 else d._fn16
        args = d._args(img)[1:]
        before = [a.copy() for a in args]
        k, over, rej, n = fn(nc, *args)
        assert (k, over, rej, n) == (-1, 0, 0, 0)
        for a, b in zip(args, before):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(d.detect(nc), want)
