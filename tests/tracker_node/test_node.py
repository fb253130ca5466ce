"""tracker-node as a process: frame/ in, arm/ and status/tracker out, the init control message."""
import time

import numpy as np
import pytest

from common.calibration import Calibration, save_calibration
from common.messages import decode, encode
from common.transport import Publisher, Subscriber, request
from tracker_node import armsim
from tracker_node.arm import save_arm
from tracker_node.__main__ import TrackerNode

W, H = 320, 240


def _frame(img, i, cam="arm"):
    h, w = img.shape[:2]
    return encode("frame", "test-cap", i, time.time_ns(), cam=cam, frame=i, width=w, height=h,
                  encoding="ycrcb8", data=img.tobytes())


@pytest.fixture(scope="module")
def world():
    arm = armsim.default_arm()
    cam = armsim.thesis_camera(W, H)
    sc = armsim.make_scene(arm, cam, rng=0)
    rng = np.random.default_rng(1)
    bg = [armsim.render_frame(sc, arm.theta0_rad, 0.0, person=False, rng=rng) for _ in range(4)]
    fg = [armsim.render_frame(sc, arm.theta0_rad, 0.0, rng=rng) for _ in range(4)]
    return arm, cam, bg, fg


def test_node_core_without_sockets(world):
    arm, cam, bg, fg = world
    node = TrackerNode(arm, cam, "right", None, 30.0, learn_frames=4)
    assert node.handle_control({"cmd": "init"})["ok"] is False  # still learning
    for i, f in enumerate(bg):
        assert node.handle_frame(_frame(f, i)) is None
    outs = [node.handle_frame(_frame(f, 4 + i)) for i, f in enumerate(fg)]
    msgs = [decode(o, "arm") for o in outs]
    assert [m["seq"] for m in msgs] == [0, 1, 2, 3]
    assert msgs[-1]["state"] in ("init", "tracking")
    assert msgs[-1]["joints_m"].shape == (4, 3)
    assert node.handle_frame(_frame(np.zeros((10, 10, 3), np.uint8), 99)) is None  # wrong size
    assert node.handle_frame(b"\x01garbage") is None
    assert node.hb.rejected == 2
    assert node.handle_control({"cmd": "init"}) == {"ok": True}
    assert node.handle_control({"cmd": "nope"})["ok"] is False


@pytest.mark.timeout(90)
@pytest.mark.parametrize("how", ["flags", "config"])
def test_node_process(world, tmp_path, endpoint, spawn_cli, how):
    arm, cam, bg, fg = world
    save_arm(arm, tmp_path / "arm.toml")
    save_calibration(Calibration([cam], "table"), tmp_path / "cal.toml")
    ep_frames, ep_pub, ep_ctl = endpoint(), endpoint(), endpoint()
    pub = Publisher(ep_frames)
    if how == "flags":
        args = ["--frames", ep_frames, "--camera", "arm", "--publish", ep_pub,
                "--control", ep_ctl, "--arm", tmp_path / "arm.toml",
                "--calibration", tmp_path / "cal.toml", "--id", "right"]
    else:  # everything from the studio config's [[camera]] and [tracker]
        (tmp_path / "studio.toml").write_text(f"""
[studio]
name = "armtest"

[[camera]]
id = "arm"
source = "sim:default"
publish = "{ep_frames}"
width = {W}
height = {H}
frames = "ycrcb8"

[tracker]
publish = "{ep_pub}"
control = "{ep_ctl}"
camera = "arm"
arm = "{tmp_path / 'arm.toml'}"
calibration = "{tmp_path / 'cal.toml'}"
id = "right"
""")
        args = ["--config", tmp_path / "studio.toml"]
    proc = spawn_cli(*args, "--learn-frames", "4", module="tracker_node")
    sub = Subscriber([ep_pub], ["arm/", "status/"])
    try:
        arms, status = [], []
        learned = False
        i = 0
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and (len(arms) < 5 or not status):
            assert proc.poll() is None, proc.stderr.read()
            imgs = fg if learned else bg
            pub.send("frame/arm", _frame(imgs[i % len(imgs)], i))
            i += 1
            got = sub.recv(30)
            while got is not None:
                topic, payload = got
                if topic == "arm/right":
                    arms.append(decode(payload, "arm"))
                elif topic == "status/tracker":
                    st = decode(payload, "status")
                    status.append(st)
                    learned = learned or st["state"] != "learning"
                got = sub.recv(0)
        assert len(arms) >= 5, f"no arm/ messages (status: {status})"
        assert status and status[-1]["role"] == "tracker"
        assert arms[-1]["state"] in ("init", "tracking")
        assert request(ep_ctl, {"cmd": "init"}, timeout_ms=5000) == {"ok": True}
        reply = request(ep_ctl, {"cmd": "status"}, timeout_ms=5000)
        assert reply["ok"] and reply["frames"] >= 5
    finally:
        sub.close()
        pub.close()
    proc.terminate()
    assert proc.wait(10) == 0
