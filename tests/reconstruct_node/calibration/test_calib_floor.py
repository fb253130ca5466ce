"""Floor step: the triangle's frame applied to all cameras (SPEC §4)."""
from __future__ import annotations

import numpy as np
import pytest

from common.errors import InputError
from reconstruct_node.calibration import floor as FL
from reconstruct_node.calibration import synthetic as S
from reconstruct_node.calibration import wand as W
from reconstruct_node.calibration.peers import _rebase

TRI = np.array([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [0.0, 1.0, 0.0]])


def _triangle_dots(rig, n=600, noise=0.1, seed=3, points=TRI, shuffle=True):
    rng = np.random.default_rng(seed)
    uv = S.observe(rig, np.broadcast_to(points, (n, 3, 3)).copy(), noise, rng)
    out = []
    for c in range(len(rig)):
        frames = []
        for f in range(n):
            d = uv[c, f]
            if not np.isfinite(d).all():
                frames.append(np.zeros((0, 2)))
            else:
                frames.append(d[rng.permutation(3)] if shuffle else d)
        out.append(frames)
    return out


def test_parse_triangle():
    assert FL.parse_triangle("1.5x1.0") == (1.5, 1.0)
    with pytest.raises(InputError, match="differ by at least 0.1"):
        FL.parse_triangle("1x1.05")
    with pytest.raises(InputError, match="expected AxB"):
        FL.parse_triangle("1.5")


def test_floor_from_true_relative_poses_recovers_the_world():
    rig = S.default_rig()
    rel = _rebase(rig, 0)  # as the wand step leaves them: camera 1's frame
    res = FL.calibrate_floor(rel, _triangle_dots(rig), (1.5, 1.0))
    dc, da = S.pose_errors(res.cameras, rig)
    assert dc.max() < 0.5e-3 and da.max() < 0.01, (dc, da)
    assert abs(res.quality["leg_a_m"] - 1.5) < 1e-3 and abs(res.quality["corner_deg"] - 90) < 0.1
    assert not res.warnings


def test_wand_then_floor_meets_the_issue_targets():
    """60 s-like wand (1800 frames here) + triangle: centres within 0.5 mm, orientations 0.01°."""
    rig = S.default_rig()
    rng = np.random.default_rng(11)
    ends = S.wand_motion(1800, rng=rng)
    uv = S.observe(rig, ends, 0.1, rng)
    wres = W.calibrate_wand(S.intrinsics_only(rig), S.shuffle_ends(uv), 1.5)
    res = FL.calibrate_floor(wres.cameras, _triangle_dots(rig), (1.5, 1.0))
    dc, da = S.pose_errors(res.cameras, rig)
    assert dc.max() < 0.5e-3 and da.max() < 0.01, (dc, da)


def test_legs_told_apart_by_length_whatever_the_bulb_order():
    rig = S.default_rig()
    rel = _rebase(rig, 0)
    # legs 1.0 (X) x 1.5 (Y): the triangle is the same bulbs, the frame must follow the legs given
    tri = np.array([[0.0, 0.0, 0.0], [0.0, 1.5, 0.0], [-1.0, 0.0, 0.0]])
    res = FL.calibrate_floor(rel, _triangle_dots(rig, points=tri), (1.0, 1.5))
    c_true = np.stack([c.center_m for c in rig])
    c_new = np.stack([c.center_m for c in res.cameras])
    # X runs to (-1, 0, 0) (leg A = 1.0); a right-handed Z-up frame has Y = Z x X = (0, -1, 0),
    # so leg B (towards +y) points along -Y: the triangle lies mirrored and we say so
    assert any("mirrored" in w for w in res.warnings)
    assert np.allclose(c_new[:, 0], -c_true[:, 0], atol=1e-3)
    assert np.allclose(c_new[:, 1], -c_true[:, 1], atol=1e-3)
    assert np.allclose(c_new[:, 2], c_true[:, 2], atol=1e-3)


def test_wrong_triangle_says_what_was_found():
    rig = S.default_rig()
    rel = _rebase(rig, 0)
    with pytest.raises(W.CalibrationError, match=r"does not match --triangle 2.0x1.0: found .* 1.500 m and 1.000 m"):
        FL.calibrate_floor(rel, _triangle_dots(rig), (2.0, 1.0))
    skew = np.array([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [0.5, 1.0, 0.0]])
    with pytest.raises(W.CalibrationError, match="right angle"):
        FL.calibrate_floor(rel, _triangle_dots(rig, points=skew), (1.5, 1.0))


def test_triangle_not_seen_names_what_cameras_saw():
    rig = S.default_rig()
    rel = _rebase(rig, 0)
    frames = [[np.zeros((2, 2))] * 20 for _ in rig]
    with pytest.raises(W.CalibrationError, match=r"cam1: 20x 2 dots"):
        FL.calibrate_floor(rel, frames, (1.5, 1.0))
