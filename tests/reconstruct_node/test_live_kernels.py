"""The live node's glue kernels (reconstruct_node._live_kernels) against their numpy twins, and
the paths that use them against the generic paths: the same values, element for element."""
from __future__ import annotations

import numpy as np
import pytest

from common.conventions import MARKERS
from common.messages import MessageError, decode, encode
from reconstruct_node import _live_kernels as lk
from reconstruct_node.live import LiveFrame, LiveReconstructor, markers_payload

M = len(MARKERS)


def _same(a, b):
    assert type(a) is type(b)
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("cols", [2, 3])
def test_uv_pairs_matches_reference(dtype, cols):
    rng = np.random.default_rng(cols)
    for n in (0, 1, 7, 40):
        for bad in (None, np.nan, np.inf, -np.inf):
            d = (rng.random((n, cols)) * 640).astype(dtype)
            if bad is not None and n:
                d[rng.integers(n), rng.integers(cols)] = bad
            ro = np.frombuffer(d.tobytes(), dtype).reshape(n, cols)  # the message's view
            for a in (d, ro):
                got, want = lk.uv_pairs(a), lk.uv_pairs_ref(a)
                _same(got[0], want[0])
                assert got[0].flags.c_contiguous
                # a non-finite third column (brightness) is not a pixel pair's
                assert got[1] is want[1] is (bad is None or n == 0 or bool(
                    np.isfinite(d[:, :2]).all()))


def test_markers_arrays_matches_reference():
    rng = np.random.default_rng(2)
    for K in (0, 1, 6):
        for bad in (None, np.nan, np.inf, 1e300):
            X = rng.normal(size=(M, 3))
            X[rng.random(M) < 0.3] = np.nan
            R = np.where(np.isnan(X[:, 0]), np.nan, rng.random(M))
            S = rng.integers(-5, 70000, M).astype(np.int64)
            U = rng.normal(size=(K, 3))
            if bad is not None and K:
                U[rng.integers(K), rng.integers(3)] = bad
            with np.errstate(over="ignore"):
                got, want = lk.markers_arrays(X, R, S, U), lk.markers_arrays_ref(X, R, S, U)
            for g, w in zip(got, want):
                _same(g, w)


def _frame(rng, K, nan=0.3, **kw):
    X = rng.normal(size=(M, 3))
    miss = rng.random(M) < nan
    X[miss] = np.nan
    R = np.where(miss, np.nan, rng.random(M) * 1e-3)
    S = np.where(miss, 0, rng.integers(1, 16, M)).astype(np.int64)
    f = dict(frame=int(rng.integers(-10, 10**9)), xyz_m=X, residual_m=R, support=S,
             unlabeled_m=rng.normal(size=(K, 3)), t_ns=int(rng.integers(0, 2**62)), n_cameras=4)
    f.update(kw)
    return LiveFrame(**f)


def _encoded(fr, src, seq, now):
    """markers_payload as the generic, validated encode writes it."""
    return encode("markers", src, seq, int(fr.t_ns), frame=int(fr.frame), labels=list(MARKERS),
                  xyz_m=fr.xyz_m.astype("<f4"), residual_m=fr.residual_m.astype("<f4"),
                  support=np.clip(fr.support, 0, 65535).astype("<u2"),
                  unlabeled_m=fr.unlabeled_m.astype("<f4"), latency_ns=int(now - fr.t_ns))


def test_markers_payload_is_the_encoded_message():
    """The packed parts of markers_payload are byte for byte encode's map, for every size of
    the unlabelled points and of the integers (msgpack's int widths), and round-trip."""
    rng = np.random.default_rng(3)
    n = 0
    for K in (0, 1, 2, 15, 16, 17, 300):
        for seq in (0, 127, 128, 2**16, 2**32, 2**64 - 1):
            fr = _frame(rng, K)
            now = int(fr.t_ns) + int(rng.integers(-10**6, 10**9))
            src = "reconstruct" if seq % 2 else "r" * 40
            got = markers_payload(fr, src, seq, now)
            assert got == _encoded(fr, src, seq, now)
            msg = decode(got, "markers")
            assert msg["seq"] == seq and msg["unlabeled_m"].shape == (K, 3)
            n += 1
    fr = _frame(rng, 3, nan=1.0)  # nothing labelled
    assert markers_payload(fr, "x", 1, 5) == _encoded(fr, "x", 1, 5)
    assert n == 42


def test_markers_payload_other_inputs_take_the_generic_path():
    """float32 / int32 / non-contiguous arrays, a numpy seq: the same bytes as encode; a
    non-finite unlabelled point or too many of them: the validated encode's error."""
    rng = np.random.default_rng(4)
    fr = _frame(rng, 4)
    for kw in (dict(xyz_m=fr.xyz_m.astype(np.float32)), dict(support=fr.support.astype(np.int32)),
               dict(unlabeled_m=np.asfortranarray(rng.normal(size=(4, 3)))[:, :3]),
               dict(residual_m=fr.residual_m[::-1])):
        f2 = LiveFrame(**{**fr.__dict__, **kw})
        assert markers_payload(f2, "x", 9, 10**9) == _encoded(f2, "x", 9, 10**9)
    assert markers_payload(fr, "x", np.uint64(9), 10**9) == _encoded(fr, "x", 9, 10**9)
    bad = LiveFrame(**{**fr.__dict__, "unlabeled_m": np.array([[0.0, np.nan, 1.0]])})
    with pytest.raises(MessageError) as e:
        markers_payload(bad, "x", 1, 10**9)
    assert e.value.reason == "finite" and e.value.field == "unlabeled_m"
    many = LiveFrame(**{**fr.__dict__, "unlabeled_m": np.zeros((1025, 3))})
    with pytest.raises(MessageError) as e:
        markers_payload(many, "x", 1, 10**9)
    assert e.value.reason == "size"


def test_live_step_message_views_and_generic_input_agree():
    """LiveReconstructor fed the messages' read-only float32 (N, 3) views (the kernels' path)
    and the same dots as nested lists (the generic path), with a non-finite dot now and then
    and a camera missing: the same 2-D segments, rays and frames."""
    from common.sim.actors import make_actor
    from common.sim.rig import default_rig
    from reconstruct_node.simdots import project_dots

    cams = default_rig(4, layout="ring").cameras
    xyz = make_actor("builtin:walk", seconds=1.5, rate_hz=60.0, rng=0).xyz_m
    frames = project_dots(cams, xyz, noise_px=0.1, seed=2)[0]
    a, b = LiveReconstructor(cams), LiveReconstructor(cams)
    for k, fr in enumerate(frames):
        views, lists = {}, {}
        for c, cam in enumerate(cams):
            if k % 17 == 3 and c == 1:
                continue
            d = np.concatenate([fr[c], np.full((len(fr[c]), 1), 200.0)], axis=1).astype("<f4")
            if k % 23 == 7 and len(d):
                d[0, 1] = np.nan
            views[cam.id] = np.frombuffer(d.tobytes(), "<f4").reshape(-1, 3)
            lists[cam.id] = d.tolist()
        fa, fb = a.step(k, views), b.step(k, lists)
        for x, y in ((fa.xyz_m, fb.xyz_m), (fa.residual_m, fb.residual_m),
                     (fa.support, fb.support), (fa.unlabeled_m, fb.unlabeled_m)):
            _same(x, y)
        for ta, tb in zip(a.trackers, b.trackers):
            _same(ta.sid, tb.sid)
            _same(ta.hist, tb.hist)
            assert ta.ended == tb.ended
    assert a.labeller.state.events == b.labeller.state.events
    assert a.labeller.state.initialized
    for s in a.table.dirs:
        np.testing.assert_array_equal(np.asarray(a.table.dirs[s]), np.asarray(b.table.dirs[s]))
        np.testing.assert_array_equal(np.asarray(a.table.xy[s]), np.asarray(b.table.xy[s]))
