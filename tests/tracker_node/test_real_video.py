"""Smoke test on real video (KTH hand waving, 160×120 grey): video: source, grey frames, no crash.

The camera and the arm of that clip are unknown, so this checks robustness, not accuracy.
"""
import csv

import numpy as np

from common.calibration import Calibration, save_calibration
from common.camera import Camera
from tracker_node.arm import ArmModel, save_arm


def test_kth_video_smoke(shared_data, tmp_path, run_cli):
    video = shared_data / "video" / "kth_handwaving" / "person01_handwaving_d1_uncomp.avi"
    eye = np.array([3.0, 0.0, 1.3])
    cam = Camera.look_at("kth", 160, 120, 160.0, eye, [0.0, 0.0, 1.2])
    save_calibration(Calibration([cam], "floor"), tmp_path / "cal.toml")
    save_arm(ArmModel(0.30, 0.27, 0.18, 0.055, 0.045, 0.042, 0.03, shoulder_m=[0, -0.2, 1.4],
                      theta0_rad=[0.0, 1.4, 1.57, 0.2]), tmp_path / "arm.toml")
    out = tmp_path / "kth.csv"
    cp = run_cli("track-arm", "--source", f"video:{video}", "--background", f"video:{video}",
                 "--background-frames", "30", "--calibration", tmp_path / "cal.toml",
                 "--arm", tmp_path / "arm.toml", "--rate", "25", "--max-frames", "50",
                 "--out", out, timeout=120)
    assert "50 frames" in cp.stdout
    rows = list(csv.DictReader(open(out)))
    assert len(rows) == 50
    assert {r["state"] for r in rows} <= {"init", "tracking", "lost"}
    assert all(np.isfinite(float(r["hand_x"])) for r in rows)
