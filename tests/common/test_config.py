"""common.config: studio TOML; every error names the file, the key and what was expected."""
from __future__ import annotations

from pathlib import Path

import pytest

from common.config import (CameraSection, StudioConfig, config_from_dict, load_config)
from common.errors import InputError

REPO = Path(__file__).resolve().parents[2]

GOOD = """
[studio]
name = "lab"
rate_hz = 60

[[camera]]
id = "cam1"
source = "sim:default"
publish = "tcp://127.0.0.1:5551"
threshold = 12

[[camera]]
id = "cam2"
source = "v4l2:/dev/video1"
publish = "tcp://127.0.0.1:5552"
bind = "tcp://*:5552"

[reconstruct]
publish = "tcp://127.0.0.1:5560"
sync = "timestamp"

[tracker]
publish = "tcp://127.0.0.1:5570"

[synth]
publish = "tcp://127.0.0.1:5580"
models = ["walk.npz"]
"""


def write(tmp_path, text, name="studio.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def error_of(tmp_path, text) -> str:
    p = write(tmp_path, text)
    with pytest.raises(InputError) as ei:
        load_config(p)
    msg = str(ei.value)
    assert str(p) in msg, msg  # names the file
    return msg


def test_good_config_loads(tmp_path):
    cfg = load_config(write(tmp_path, GOOD))
    assert isinstance(cfg, StudioConfig)
    assert cfg.studio.name == "lab" and cfg.studio.rate_hz == 60.0
    assert isinstance(cfg.studio.rate_hz, float)
    assert [c.id for c in cfg.cameras] == ["cam1", "cam2"]
    assert cfg.camera("cam1").threshold == 12.0 and cfg.camera("cam2").bind == "tcp://*:5552"
    assert cfg.camera("cam1").width == 640  # default
    assert cfg.reconstruct.sync == "timestamp" and cfg.synth.models == ["walk.npz"]
    eps = cfg.endpoints()
    assert eps == {"capture-cam1": "tcp://127.0.0.1:5551", "capture-cam2": "tcp://127.0.0.1:5552",
                   "reconstruct": "tcp://127.0.0.1:5560", "tracker": "tcp://127.0.0.1:5570",
                   "synth": "tcp://127.0.0.1:5580"}
    assert cfg.studio.recorder_publish.startswith("tcp://")
    with pytest.raises(InputError, match="cam9"):
        cfg.camera("cam9")


def test_to_dict_round_trips(tmp_path):
    cfg = load_config(write(tmp_path, GOOD))
    again = config_from_dict(cfg.to_dict(), "again")
    assert again.cameras == cfg.cameras and again.studio == cfg.studio
    assert again.reconstruct == cfg.reconstruct and again.synth == cfg.synth


def test_example_config_in_deploy_loads():
    p = REPO / "deploy" / "studio.example.toml"
    if not p.exists():
        pytest.skip("deploy/studio.example.toml not written yet")
    assert load_config(p).cameras


@pytest.mark.parametrize("text,needles", [
    (GOOD + "\n[bogus]\nx = 1\n", ["bogus", "unknown section"]),
    (GOOD.replace('name = "lab"', 'name = "lab"\ncolour = "red"'), ["[studio]", "colour"]),
    (GOOD.replace('threshold = 12', 'threshhold = 12'), ["camera", "#1", "threshhold"]),
    (GOOD.replace('rate_hz = 60', 'rate_hz = "fast"'), ["rate_hz", "float", "'fast'"]),
    (GOOD.replace('rate_hz = 60', 'rate_hz = -1'), ["rate_hz", "positive"]),
    (GOOD.replace('threshold = 12', 'width = 640.5'), ["width", "int", "640.5"]),
    (GOOD.replace('threshold = 12', 'width = true'), ["width", "int"]),
    (GOOD.replace('source = "sim:default"\n', ''), ["#1", "missing", "source"]),
    (GOOD.replace('id = "cam2"', 'id = "cam 2"'), ["#2", "id", "[A-Za-z0-9_-]+"]),
    (GOOD.replace('id = "cam2"', 'id = "cam1"'), ["cam1", "more than one"]),
    (GOOD.replace(':5552"\nbind', ':5551"\nbind'), ["5551", "more than one"]),
    (GOOD.replace('publish = "tcp://127.0.0.1:5551"', 'publish = "localhost:5551"'),
     ["#1", "publish", "localhost:5551", "ZeroMQ endpoint"]),
    (GOOD.replace('publish = "tcp://127.0.0.1:5560"', 'publish = "udp://x:1"'),
     ["[reconstruct]", "publish", "endpoint"]),
    (GOOD.replace('sync = "timestamp"', 'sync = "psychic"'), ["[reconstruct]", "sync",
                                                             "trigger|timestamp|auto"]),
    (GOOD.replace('threshold = 12', 'frames = "png"'), ["frames", "png", "gray8"]),
    (GOOD.replace('threshold = 12', 'fps = 0'), ["#1", "positive"]),
    (GOOD.replace('models = ["walk.npz"]', 'models = [1, 2]'), ["[synth]", "models"]),
    (GOOD.replace('[studio]', '[studio]\nrecorder_publish = "nowhere"'),
     ["[studio]", "recorder_publish", "endpoint"]),
    ('camera = 3\n', ["camera", "array of tables"]),
    ('[studio\nname = "x"', ["not valid TOML"]),
])
def test_errors_name_file_key_and_expectation(tmp_path, text, needles):
    msg = error_of(tmp_path, text)
    for n in needles:
        assert n in msg, (n, msg)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_config(tmp_path / "nope.toml")


def test_camera_section_defaults_are_usable():
    c = CameraSection("c", "sim:x", "tcp://127.0.0.1:1")
    assert (c.width, c.height, c.fps, c.frames) == (640, 480, 60.0, "off")


def test_minimal_config_has_default_sections(tmp_path):
    cfg = load_config(write(tmp_path, ""))
    assert cfg.cameras == () and cfg.studio.rate_hz == 60.0
    assert set(cfg.endpoints()) == {"reconstruct", "tracker", "synth"}
