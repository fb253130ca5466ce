"""The cube test bed: game rules, headless scoring, and the process on an arm/ stream."""
import json
import time

import numpy as np
import pytest

from common.messages import encode
from common.transport import Publisher
from tracker_node.arm import forward_kinematics
from tracker_node.armsim import default_arm, trajectory
from tracker_node.cubes import CubeGame, reach_tasks


def test_game_rules():
    g = CubeGame([([0, 0, 0], [0.1, 0, 0])], tolerance_m=0.02)
    assert g.step([0.05, 0, 0], 0.0) is None
    assert g.step([0.01, 0, 0], 0.1, "lost") is None  # only tracked poses count
    assert g.step([0.01, 0, 0], 0.2) == "grab"
    assert g.step([0.05, 0, 0], 0.3) is None and g.carrying
    np.testing.assert_allclose(g.cube_m, [0.05, 0, 0])
    assert g.step([0.095, 0, 0], 0.4) == "place"
    assert g.done and g.summary()["placed"] == 1
    with pytest.raises(ValueError):
        CubeGame([])


@pytest.mark.timeout(60)
def test_cubes_process_on_arm_stream(tmp_path, endpoint, spawn_cli):
    arm = default_arm()
    t = np.arange(0, 13.0, 1 / 30)
    th = trajectory(arm, "reach", t)
    ep = endpoint()
    pub = Publisher(ep)
    proc = spawn_cli("--arm-endpoint", ep, "--id", "right", "--tolerance", "0.02",
                     "--seconds", "40", "--json", tmp_path / "s.json", module="tracker_node.cubes")
    try:
        time.sleep(1.0)  # slow joiner; the reach repeats, so a late start still scores
        for k in range(3):
            for i in range(len(t)):
                J = forward_kinematics(arm, th[i])[0]
                pub.send("arm/right", encode("arm", "test", k * len(t) + i,
                                             int((k * 13.0 + t[i]) * 1e9) + 1, theta_rad=th[i],
                                             theta_dot_rad_s=np.zeros(4), joints_m=J,
                                             cov_diag=np.ones(8), state="tracking"))
                time.sleep(0.001)
            if proc.poll() is not None:
                break
        assert proc.wait(30) == 0, proc.stderr.read()
    finally:
        pub.close()
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["placed"] == 2 and s["tasks"] == len(reach_tasks())
