"""lumocap track-arm end to end on a small simulated session, and its bad-input errors."""
import csv
import json

import pytest

from common.calibration import load_calibration, save_calibration
from tracker_node.arm import load_arm, save_arm
from tracker_node.armsim import write_arm_session


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp("arm") / "s"
    summary = write_arm_session(out, seconds=1.5, trajectory="reach", width=320, height=240,
                                rng=3)
    assert summary["frames"] == 45 and summary["streams"] == ["frame/arm", "frame/arm-bg"]
    return out


def _args(s, out, **kw):
    a = {"--source": f"replay:{s}", "--background": f"replay:{s}",
         "--calibration": s / "ground_truth" / "calibration.toml", "--arm": s / "arm.toml",
         "--out": out}
    a.update(kw)
    return [x for k, v in a.items() for x in (k, v)]


def test_session_layout(session):
    gt = list(csv.DictReader(open(session / "ground_truth" / "arm.csv")))
    assert len(gt) == 45 and gt[0]["state"] == "tracking"
    assert load_arm(session / "arm.toml").L_upper_m == pytest.approx(0.30)
    assert (session / "frame.arm.msgpack").stat().st_size > 0
    assert (session / "frame.arm-bg.msgpack").stat().st_size > 0


def test_track_arm(session, tmp_path, run_cli):
    out = tmp_path / "arm.csv"
    cp = run_cli("track-arm", *_args(session, out), "--json", tmp_path / "s.json", timeout=120)
    assert "hand-tip RMS" in cp.stdout
    rows = list(csv.reader(open(out)))
    assert rows[0] == ["frame", "t_s", "theta1", "theta2", "theta3", "theta4", "hand_x",
                       "hand_y", "hand_z", "state"]
    assert len(rows) == 46
    s = json.loads((tmp_path / "s.json").read_text())
    for k in ("frames", "tracking_fraction", "ms_per_frame", "hand_rms_m", "depth_rms_m"):
        assert k in s
    assert s["frames"] == 45 and s["tracking_fraction"] > 0.8 and s["hand_rms_m"] < 0.08
    assert (tmp_path / "arm.png").stat().st_size > 1000


def test_bad_input(session, tmp_path, run_cli):
    cal = load_calibration(session / "ground_truth" / "calibration.toml")
    cal.cameras[0].width = 640
    cal.cameras[0].height = 480
    save_calibration(cal, tmp_path / "big.toml")
    cp = run_cli("track-arm", *_args(session, tmp_path / "o.csv",
                                     **{"--calibration": tmp_path / "big.toml"}), check=False)
    assert cp.returncode == 2 and "320x240" in cp.stderr
    arm = load_arm(session / "arm.toml")
    from tracker_node.arm import ArmModel
    save_arm(ArmModel(**{**arm.to_dict(), "shoulder_m": [0.0, 3.0, 1.1]}), tmp_path / "away.toml")
    cp = run_cli("track-arm", *_args(session, tmp_path / "o.csv",
                                     **{"--arm": tmp_path / "away.toml"}), check=False)
    assert cp.returncode == 2 and "outside" in cp.stderr
    cp = run_cli("track-arm", *_args(session, tmp_path / "o.csv",
                                     **{"--background": f"images:{tmp_path}/none*.png"}),
                 check=False)
    assert cp.returncode == 2 and "no file matches" in cp.stderr
