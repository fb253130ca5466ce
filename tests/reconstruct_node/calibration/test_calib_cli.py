"""``lumocap calibrate wand|floor`` on sessions: synthetic (always) and simulated (builtin:wand)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from common.calibration import Calibration, load_calibration, save_calibration
from reconstruct_node.calibration import synthetic as S


def _sessions(tmp_path, frames=600):
    rig = S.default_rig()
    rng = np.random.default_rng(21)
    ends = S.wand_motion(frames, rng=rng)
    uv = S.shuffle_ends(S.observe(rig, ends, 0.1, rng))
    dots = S.dots_lists(uv)
    for c in range(len(rig)):  # a few dropped frames
        for f in rng.choice(frames, 10, replace=False):
            dots[c][f] = None
    S.write_dots_session(tmp_path / "wand", rig, dots)
    tri = np.broadcast_to(np.array([[0, 0, 0], [1.5, 0, 0], [0, 1.0, 0.0]]), (120, 3, 3)).copy()
    S.write_dots_session(tmp_path / "tri", rig, S.dots_lists(S.observe(rig, tri, 0.1, rng)))
    save_calibration(Calibration(S.intrinsics_only(rig), "floor"), tmp_path / "intr.toml")
    return rig


def test_wand_then_floor_cli(run_cli, tmp_path):
    rig = _sessions(tmp_path)
    cp = run_cli("calibrate", "wand", "--session", tmp_path / "wand", "--rod-length", "1.5",
                 "--calibration", tmp_path / "intr.toml", "--out", tmp_path / "wand.toml",
                 "--json", tmp_path / "wand.json", timeout=120)
    assert "rod 1500.0" in cp.stdout and "ray residual" in cp.stdout
    assert "bundle adjustment" in cp.stderr  # progress
    s = json.loads((tmp_path / "wand.json").read_text())
    assert s["world"] == "camera:cam1" and s["quality"]["rod_std_m"] < 2e-3
    # every usable wand position is in the bundle adjustment (no subsampling below the cap)
    assert s["quality"]["frames_adjusted"] == s["quality"]["frames_usable"] >= 500
    assert all(Path(p).is_file() for p in s["plots"])
    cal = load_calibration(tmp_path / "wand.toml")
    assert cal.world == "camera:cam1"
    assert cal.camera("cam2").quality["wand_reprojection_rms_px"] < 0.3
    cp = run_cli("calibrate", "floor", "--session", tmp_path / "tri", "--triangle", "1.5x1.0",
                 "--calibration", tmp_path / "wand.toml", "--out", tmp_path / "floor.toml",
                 "--json", tmp_path / "floor.json", timeout=60)
    fl = load_calibration(tmp_path / "floor.toml")
    assert fl.world == "floor"
    dc, da = S.pose_errors(fl.cameras, rig)
    assert dc.max() < 1e-3 and da.max() < 0.02, (dc, da)
    assert Path(json.loads((tmp_path / "floor.json").read_text())["plots"][0]).is_file()


def test_wand_cli_errors_exit_2_and_name_the_problem(run_cli, tmp_path):
    rig = _sessions(tmp_path, frames=200)
    save_calibration(Calibration(S.intrinsics_only(rig)[:3], "floor"), tmp_path / "three.toml")
    cp = run_cli("calibrate", "wand", "--session", tmp_path / "wand", "--rod-length", "1.5",
                 "--calibration", tmp_path / "three.toml", "--out", tmp_path / "o.toml", check=False)
    assert cp.returncode == 2 and "no camera ['cam4']" in cp.stderr
    cp = run_cli("calibrate", "wand", "--session", tmp_path / "nope", "--rod-length", "1.5",
                 "--calibration", tmp_path / "intr.toml", "--out", tmp_path / "o.toml", check=False)
    assert cp.returncode == 2 and "not a directory" in cp.stderr
    cp = run_cli("calibrate", "floor", "--session", tmp_path / "tri", "--triangle", "1.5x1.0",
                 "--calibration", tmp_path / "intr.toml", "--out", tmp_path / "o.toml", check=False)
    assert cp.returncode == 2 and "calibrate wand` first" in cp.stderr
    assert not (tmp_path / "o.toml").exists()


@pytest.mark.slow
def test_simulated_studio_end_to_end(run_cli, tmp_path):
    """The simulator's builtin:wand and builtin:triangle sessions through both steps."""
    run_cli("simulate", "--motion", "builtin:wand", "--seconds", "12", "--noise", "0.1",
            "--out", tmp_path / "w", timeout=120)
    run_cli("simulate", "--motion", "builtin:triangle", "--seconds", "1", "--noise", "0.1",
            "--out", tmp_path / "t", timeout=120)
    truth = load_calibration(tmp_path / "w" / "ground_truth" / "calibration.toml")
    save_calibration(Calibration(S.intrinsics_only(truth.cameras), "floor"), tmp_path / "i.toml")
    run_cli("calibrate", "wand", "--session", tmp_path / "w", "--rod-length", "1.5",
            "--calibration", tmp_path / "i.toml", "--out", tmp_path / "wand.toml", timeout=120)
    run_cli("calibrate", "floor", "--session", tmp_path / "t", "--triangle", "1.5x1.0",
            "--calibration", tmp_path / "wand.toml", "--out", tmp_path / "floor.toml", timeout=60)
    est = load_calibration(tmp_path / "floor.toml")
    dc, da = S.pose_errors([est.camera(c.id) for c in truth.cameras], truth.cameras)
    assert dc.max() < 2e-3 and da.max() < 0.03, (dc, da)


def test_wand_cli_adjusts_a_60_s_recording_whole():
    """A 60 s wand take at 60 Hz (3600 frames) is under the CLI's default --max-frames cap, so
    all of it goes into the bundle adjustment.  (The time that takes, the issue's 60 s budget,
    is measured by ``lumocap bench calibrate``: 4 cameras x 3600 frames; docs/calibration.md.)"""
    from common.cli import build_parser

    a = build_parser().parse_args(["calibrate", "wand", "--session", "s", "--rod-length", "1.5",
                                   "--calibration", "c.toml", "--out", "o.toml"])
    assert a.max_frames >= 3600


def test_read_dots_session_aligns_by_trigger_and_by_time(tmp_path):
    from common.messages import encode, topic
    from common.sessions import SessionWriter
    from reconstruct_node.calibration.report import read_dots_session

    w = SessionWriter(tmp_path / "s", rate_hz=60.0)
    t0 = 1_700_000_000_000_000_000
    d = np.array([[10.0, 20.0, 100.0], [30.0, 40.0, 100.0]], np.float32)
    for k in range(5):  # cam a: counter starts at 100, trigger fired at its frame 100
        w.write(topic("dots", "a"), encode("dots", "ca", k, t0 + k * 16_666_667, cam="a",
                                           frame=100 + k, width=640, height=480, dots=d,
                                           dropped=0, trigger=100))
    for k in (0, 1, 3, 4):  # cam b: counter from 7, trigger at 7, frame 2 lost
        w.write(topic("dots", "b"), encode("dots", "cb", k, t0 + k * 16_666_667, cam="b",
                                           frame=7 + k, width=640, height=480, dots=d[:1],
                                           dropped=int(k == 3), trigger=7))
    w.close()
    ids, frames, sizes = read_dots_session(tmp_path / "s")
    assert ids == ["a", "b"] and sizes["a"] == (640, 480)
    assert [len(f) if f is not None else None for f in frames[1]] == [1, 1, None, 1, 1]
    assert all(len(f) == 2 for f in frames[0])
