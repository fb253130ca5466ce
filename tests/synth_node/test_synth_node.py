"""The synth node's command socket: schema validation and a real process."""
import subprocess
import sys
import time

import pytest

from common.transport import Subscriber, free_port, request
from common.messages import decode
from synth_node.__main__ import SynthState, validate_command


def test_validate_command_accepts_spec_examples():
    assert validate_command({"cmd": "walk", "step_m": 0.6, "turn_deg_s": 15, "happiness": 0.5}) == {
        "cmd": "walk", "step_m": 0.6, "turn_deg_s": 15.0, "happiness": 0.5}
    assert validate_command({"cmd": "stand"}) == {"cmd": "stand"}
    got = validate_command({"cmd": "obstacle", "xy_m": [2.0, 0.0], "size_m": [0.3, 0.3],
                            "height_m": 0.3})
    assert got["xy_m"] == [2.0, 0.0]


@pytest.mark.parametrize("req, word", [
    ({"cmd": "fly"}, "unknown cmd"),
    ({"cmd": "walk", "step_m": "far"}, "step_m"),
    ({"cmd": "walk", "step_m": 9.0}, "outside"),
    ({"cmd": "walk", "speed": 1.0}, "unknown key 'speed'"),
    ({"cmd": "obstacle", "xy_m": [1.0]}, "missing key"),
    ({"cmd": "obstacle", "xy_m": [1.0], "size_m": [1, 1], "height_m": 0.2}, "xy_m"),
])
def test_validate_command_names_the_fault(req, word):
    with pytest.raises(ValueError, match=word):
        validate_command(req)


def test_motion_commands_refused_without_models():
    st = SynthState([])
    assert st.handle({"cmd": "status"})["ok"] is True
    r = st.handle({"cmd": "walk", "step_m": 0.6})
    assert r["ok"] is False and "no motion model" in r["error"]


def test_synth_node_process_serves_and_survives_bad_requests(tmp_path):
    pub, cmd = free_port(), free_port()
    cfg = tmp_path / "studio.toml"
    cfg.write_text(f'[studio]\nname = "t"\n[synth]\npublish = "tcp://127.0.0.1:{pub}"\n'
                   f'command = "tcp://127.0.0.1:{cmd}"\n')
    proc = subprocess.Popen([sys.executable, "-m", "synth_node", "--config", str(cfg)])
    try:
        ep = f"tcp://127.0.0.1:{cmd}"
        deadline = time.monotonic() + 20
        while True:
            try:
                reply = request(ep, {"cmd": "status"}, timeout_ms=500)
                break
            except TimeoutError:
                assert time.monotonic() < deadline, "synth node never answered"
        assert reply["ok"] is True
        bad = request(ep, {"cmd": "walk", "step_m": "x"}, timeout_ms=2000)
        assert bad["ok"] is False and "step_m" in bad["error"]
        again = request(ep, {"cmd": "stand"}, timeout_ms=2000)
        assert again["ok"] is False and "no motion model" in again["error"]
        with Subscriber(f"tcp://127.0.0.1:{pub}", ["status/"]) as sub:
            deadline = time.monotonic() + 5
            msg = None
            while msg is None and time.monotonic() < deadline:
                got = sub.recv(200)
                if got:
                    msg = decode(got[1], "status")
            assert msg is not None, "no status heartbeat within 5 s"
            assert msg["role"] == "synth" and msg["rejected"] >= 1
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert proc.returncode == 0
