"""Labelling gaps of issue 5: a marker never seen takes no label; the node's worker path labels a
take whose frames all miss a marker.

The takes are the 3 s synthetic walks of ``test_offline._hidden_walk`` (seed 3, 4-camera ring,
0.1 px) with one marker hidden for the whole take.  A labelled marker-frame is wrong when the
point is farther than 2 cm from the true position of its label (the hidden marker's true
position included: a point labelled as the hidden marker is always wrong).
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from common.conventions import MARKERS
from reconstruct_node.label import LabelRules
from reconstruct_node.live import LiveReconstructor
from reconstruct_node.offline import reconstruct_frames
from reconstruct_node.simdots import project_dots, ring_rig

HIDDEN = ("RTOE", "LTOE", "RANK", "RKNE", "LWRI", "RHIP", "LELB", "LKNE")


def _take(hide: str, frames=slice(None), seconds: float = 3.0, seed: int = 3):
    """(cameras, true markers with none hidden, dots) of a walk with ``hide`` hidden."""
    from common.sim.actors import make_actor

    cams = ring_rig(4)
    truth = make_actor("builtin:walk", seconds=seconds, rate_hz=60.0, rng=seed).xyz_m
    xyz = truth.copy()
    xyz[frames, MARKERS.index(hide)] = np.nan
    dots, _ = project_dots(cams, xyz, noise_px=0.1, seed=5)
    return cams, truth, dots


def _wrong(xyz_m: np.ndarray, truth: np.ndarray) -> tuple[int, int]:
    """(wrong, labelled) marker-frames of labelled markers (T, 18, 3) against the truth."""
    ok = np.isfinite(xyz_m[..., 0])
    err = np.linalg.norm(xyz_m - truth, axis=-1)
    return int((ok & ~(err < 0.02)).sum()), int(ok.sum())


def _live(cams, dots, async_init=False, rules=None):
    rec = LiveReconstructor(cams, label_rules=rules, async_init=async_init)
    out = []
    try:
        t_end = time.monotonic() + 180
        for k, fr in enumerate(dots):
            if rec._job is not None:  # deterministic: wait for the worker's answer
                while not rec._job[4].done() and time.monotonic() < t_end:
                    time.sleep(0.01)
            out.append(rec.step(k, {c.id: fr[i] for i, c in enumerate(cams)}).xyz_m)
    finally:
        rec.close()
    return np.array(out), rec.labeller.state.events


@pytest.mark.parametrize("hide", HIDDEN)
def test_a_marker_never_seen_takes_no_label(hide):
    """No thread takes the hidden marker's label, no other label goes wrong, offline and live
    (RTOE hidden: the RANK thread was labelled RTOE in 124 offline / 50 live marker-frames)."""
    cams, truth, dots = _take(hide)
    h = MARKERS.index(hide)
    rec = reconstruct_frames(cams, dots)
    wrong, n = _wrong(rec.xyz_m, truth)
    assert wrong == 0, (hide, "offline", wrong, n)
    assert not np.isfinite(rec.xyz_m[:, h, 0]).any()
    # the other markers stay labelled (refusing every label would pass the test above)
    cover = np.delete(np.isfinite(rec.xyz_m[..., 0]).mean(axis=0), h)
    assert cover.mean() > 0.85 and (cover > 0.3).all(), (hide, cover.round(2))
    live, _ = _live(cams, dots)
    wrong, n = _wrong(live, truth)
    assert wrong == 0, (hide, "live", wrong, n)
    assert n > 0.5 * 17 * len(dots)


def test_a_lone_foot_point_without_the_foot_geometry_takes_the_wrong_label():
    """The same RTOE-hidden take with the foot geometry off: the RANK thread labelled RTOE
    (the test above can fail)."""
    cams, truth, dots = _take("RTOE")
    rec = reconstruct_frames(cams, dots, label_rules=LabelRules(foot_geometry=False))
    wrong, _ = _wrong(rec.xyz_m, truth)
    assert wrong > 50


def test_worker_initial_labelling_of_a_take_missing_a_marker_from_the_start():
    """reconstruct-node's path (anatomy search in the worker process): the first 2 s never
    show LWRI, and the take is labelled from 17 points (a proposal confirmed by a second
    frame), as the inline path labels it."""
    hide = "LWRI"
    cams, truth, dots = _take(hide, slice(0, 120), seconds=4.0)
    inline, ev_i = _live(cams, dots)
    worker, ev_w = _live(cams, dots, async_init=True)
    init = [e for e in ev_w if e["event"] == "initial"]
    assert init and init[0]["partial"] and init[0]["labels"] >= 12
    assert init[0]["frame"] < 120  # no frame before 120 has all 18 markers
    assert any(e["event"] == "initial_proposal" and e["frame"] < init[0]["frame"] for e in ev_w)
    first = int(np.flatnonzero(np.isfinite(worker[..., 0]).any(axis=1))[0])
    assert first == init[0]["applied_frame"] < 120
    # the inline path labels the same frame; the worker's labels follow one frame later
    assert init[0]["frame"] == next(e["frame"] for e in ev_i if e["event"] == "initial")
    wrong, n = _wrong(worker, truth)
    assert wrong <= 0.001 * n and n > 0.8 * 18 * (len(dots) - first)
    ok = np.isfinite(worker[..., 0]) & np.isfinite(inline[..., 0])
    ok[: first + 1] = False
    assert ok.sum() > 0.9 * np.isfinite(inline[first + 1:, :, 0]).sum()
    np.testing.assert_allclose(worker[ok], inline[ok], atol=1e-9)
    # the wrist is labelled once it shows
    assert np.isfinite(worker[120:160, MARKERS.index(hide), 0]).any()
