"""common.calibration: calibration TOML round trip and errors naming file and key."""
from __future__ import annotations

import numpy as np
import pytest

from common.calibration import Calibration, load_calibration, save_calibration
from common.camera import Camera
from common.errors import InputError


def sample() -> Calibration:
    a = Camera("cam1", 640, 480, 812.5, 810.25, 321.0, 238.5, [-0.21, 0.05, 1e-4, -2e-4, 0.0],
               rvec=[0.1, -0.2, 0.3], tvec=[0.5, 0.25, 3.0],
               quality={"rms_px": np.float64(0.21), "views": 14, "per_view": np.array([0.1, 0.3]),
                        "bad": float("nan")})
    b = Camera.from_thesis("cam2", 640, 480, f=420.0, cx=320.0, cy=240.0, k1=-0.3)
    return Calibration([a, b], world="camera:cam1")


def test_round_trip(tmp_path):
    p = tmp_path / "sub" / "cal.toml"
    save_calibration(sample(), p)
    cal = load_calibration(p)
    assert cal.world == "camera:cam1" and cal.ids == ["cam1", "cam2"]
    a, b = cal.camera("cam1"), cal.camera("cam2")
    ref = sample().camera("cam1")
    for k in ("width", "height", "fx", "fy", "cx", "cy"):
        assert getattr(a, k) == getattr(ref, k)
    np.testing.assert_array_equal(a.dist, ref.dist)
    np.testing.assert_array_equal(a.rvec, ref.rvec)
    np.testing.assert_array_equal(a.tvec, ref.tvec)
    assert a.quality["rms_px"] == 0.21 and a.quality["per_view"] == [0.1, 0.3]
    assert a.quality["bad"] == "nan"  # TOML-safe
    assert b.rvec is None and not b.has_extrinsics  # intrinsics only
    np.testing.assert_array_equal(b.dist, [-0.3, 0, 0, 0, 0])
    assert not list(tmp_path.glob("sub/*.tmp"))  # atomic write left nothing behind
    text = p.read_text()
    assert 'units = "m"' in text


def test_merge_replaces_by_id():
    base = sample()
    new = Calibration([Camera("cam2", 640, 480, 500, 500, 320, 240)], world="floor")
    m = base.merged(new)
    assert m.ids == ["cam1", "cam2"] and m.camera("cam2").fx == 500 and m.world == "floor"


def test_duplicate_ids_and_unknown_camera():
    c = Camera("x", 10, 10, 1, 1, 0, 0)
    with pytest.raises(InputError, match="more than once"):
        Calibration([c, c])
    with pytest.raises(KeyError, match="nope"):
        sample().camera("nope")


GOOD = """units = "m"
world = "floor"
[[camera]]
id = "cam1"
width = 640
height = 480
fx = 800.0
fy = 800.0
cx = 320.0
cy = 240.0
dist = [-0.2, 0.0, 0.0, 0.0, 0.0]
rvec = [0.0, 0.0, 0.0]
tvec = [0.0, 0.0, 3.0]
[camera.quality]
anything = "goes"
"""


@pytest.mark.parametrize("text,needles", [
    (GOOD.replace('world = "floor"', 'world = "floor"\nscale = 2'), ["scale", "unknown key"]),
    (GOOD.replace('units = "m"', 'units = "mm"'), ["units", "'mm'"]),
    (GOOD.replace("fx = 800.0", "fx = \"800\""), ["cam1", "fx", "number"]),
    (GOOD.replace("fx = 800.0", "fx = -800.0"), ["cam1", "fx", "positive"]),
    (GOOD.replace("width = 640", "width = 640.0"), ["cam1", "width", "integer"]),
    (GOOD.replace("fy = 800.0\n", ""), ["cam1", "missing", "fy"]),
    (GOOD.replace("tvec = [0.0, 0.0, 3.0]\n", ""), ["cam1", "rvec and tvec"]),
    (GOOD.replace("rvec = [0.0, 0.0, 0.0]", "rvec = [0.0, 0.0]"), ["cam1", "rvec", "3 numbers"]),
    (GOOD.replace("dist = [-0.2, 0.0, 0.0, 0.0, 0.0]", "dist = [-0.2, 0.0, 0.0]"),
     ["cam1", "dist", "5 numbers"]),
    (GOOD.replace("cx = 320.0", "cx = nan"), ["cam1", "cx", "finite"]),
    (GOOD.replace('id = "cam1"', 'id = "cam1"\nlens = "6mm"'), ["#1", "lens"]),
    (GOOD.replace('id = "cam1"', 'id = 1'), ["#1", "id", "string"]),
    ("camera = 1\n", ["camera", "array of tables"]),
    ("[[camera]\n", ["not valid TOML"]),
])
def test_errors_name_file_and_key(tmp_path, text, needles):
    p = tmp_path / "cal.toml"
    p.write_text(text)
    with pytest.raises(InputError) as ei:
        load_calibration(p)
    msg = str(ei.value)
    assert str(p) in msg, msg
    for n in needles:
        assert n in msg, (n, msg)


def test_good_text_loads_and_k1_only_dist(tmp_path):
    p = tmp_path / "cal.toml"
    p.write_text(GOOD.replace("dist = [-0.2, 0.0, 0.0, 0.0, 0.0]", "dist = [-0.2]"))
    cam = load_calibration(p).camera("cam1")
    np.testing.assert_array_equal(cam.dist, [-0.2, 0, 0, 0, 0])
    assert cam.quality == {"anything": "goes"}


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_calibration(tmp_path / "none.toml")
