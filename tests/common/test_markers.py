"""common.markers: C3D/TRC/CSV round trips, missing samples, units, up axis, the 18-marker set."""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from common.conventions import MARKERS
from common.errors import InputError
from common.markers import (MarkerData, read_markers, resample, strip_prefix, to_marker_set,
                            write_markers)

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "markers_c3d_trc"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real marker data absent ({DATA})")


def _standing(T=20, rng=None):
    """18 markers of a person standing at the origin, Z up, with a little motion."""
    rng = np.random.default_rng(rng)
    base = {"FHEAD": (0.1, 0, 1.68), "LHEAD": (0, 0.12, 1.65), "RHEAD": (0, -0.12, 1.65),
            "NECK": (-0.08, 0, 1.5), "LSHO": (0, 0.19, 1.45), "RSHO": (0, -0.19, 1.45),
            "LELB": (0, 0.24, 1.15), "RELB": (0, -0.24, 1.15), "LWRI": (0.05, 0.25, 0.9),
            "RWRI": (0.05, -0.25, 0.9), "LHIP": (0.03, 0.15, 0.95), "RHIP": (0.03, -0.15, 0.95),
            "LKNE": (0.08, 0.1, 0.5), "RKNE": (0.08, -0.1, 0.5), "LANK": (0, 0.12, 0.08),
            "RANK": (0, -0.12, 0.08), "LTOE": (0.16, 0.1, 0.03), "RTOE": (0.16, -0.1, 0.03)}
    P = np.array([base[m] for m in MARKERS], float)
    X = P[None] + 0.01 * rng.standard_normal((T, len(MARKERS), 3))
    X[:, :, 0] += np.linspace(0, 1, T)[:, None]
    return X


def _data(T=20):
    X = _standing(T, 1)
    res = np.full(X.shape[:2], 0.0012)
    X[3, 2] = np.nan
    res[3, 2] = np.nan
    unl = [X[:, 0] + 0.3, np.where(np.arange(T)[:, None] < 5, np.nan, X[:, 1] - 0.3)]
    return MarkerData(list(MARKERS), X, 60.0, 1234, res, unl)


@pytest.mark.parametrize("ext", ["c3d", "trc", "csv"])
def test_round_trip(tmp_path, ext):
    d = _data()
    p = tmp_path / f"m.{ext}"
    write_markers(p, d)
    e = read_markers(p, up="z")
    assert e.labels == list(MARKERS)
    assert e.first_frame == 1234
    assert e.rate_hz == pytest.approx(60.0, rel=1e-6)
    assert e.xyz_m.shape == d.xyz_m.shape
    assert np.array_equal(np.isnan(e.xyz_m), np.isnan(d.xyz_m))
    np.testing.assert_allclose(e.xyz_m, d.xyz_m, atol=2e-6, equal_nan=True)
    assert e.unlabeled_m is not None and len(e.unlabeled_m) == 2
    np.testing.assert_allclose(e.unlabeled_m[1], d.unlabeled_m[1], atol=2e-6, equal_nan=True)
    if ext != "trc":  # TRC has no residual field
        np.testing.assert_allclose(e.residual_m[:, :18], d.residual_m, atol=6e-5, equal_nan=True)


def test_c3d_fields_per_spec(tmp_path):
    """mm, rate, header first frame = studio frame + 1, residual -1 where missing."""
    import ezc3d

    d = _data()
    p = tmp_path / "m.c3d"
    write_markers(p, d)
    raw = p.read_bytes()[:12]
    first_field = struct.unpack("<H", raw[6:8])[0]
    assert first_field == d.first_frame + 1
    c = ezc3d.c3d(str(p))
    assert list(c["parameters"]["POINT"]["LABELS"]["value"])[:18] == list(MARKERS)
    assert list(c["parameters"]["POINT"]["LABELS"]["value"])[18:] == ["*0", "*1"]
    assert c["parameters"]["POINT"]["UNITS"]["value"][0] == "mm"
    assert c["parameters"]["POINT"]["RATE"]["value"][0] == pytest.approx(60.0)
    pts = c["data"]["points"]
    np.testing.assert_allclose(pts[:3, 0, 0], d.xyz_m[0, 0] * 1e3, atol=1e-3)
    res = c["data"]["meta_points"]["residuals"][0]
    assert res[2, 3] == -1.0
    assert res[0, 0] == pytest.approx(1.2, abs=0.051)


def test_prefix_zeros_negative_residual_are_missing(tmp_path):
    import ezc3d

    T = 6
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [100.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = ["liu:LFHD", "liu:RFHD"]
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    pts = np.ones((4, 2, T))
    pts[:3] = 1000.0 + np.arange(T)
    pts[:3, 0, 2] = 0.0  # exact zeros: missing
    c["data"]["points"] = pts
    res = np.ones((1, 2, T))
    res[0, 1, 4] = -1.0
    c["data"]["meta_points"] = {"residuals": res, "camera_masks": np.zeros((7, 2, T), bool)}
    p = tmp_path / "raw.c3d"
    c.write(str(p))
    d = read_markers(p)
    assert d.labels == ["LFHD", "RFHD"]
    assert np.isnan(d.xyz_m[2, 0]).all() and np.isnan(d.xyz_m[4, 1]).all()
    assert np.isfinite(d.xyz_m[3]).all()
    np.testing.assert_allclose(d.xyz_m[0, 0], [1.0, 1.0, 1.0])  # mm -> m
    assert strip_prefix(" Subject:LFHD ") == "LFHD"


def test_y_up_trc_is_rotated_to_z_up(tmp_path):
    X = _standing(30, 2)
    yup = X @ np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]]).T  # z-up data expressed Y up
    assert yup[..., 1].max() > 1.5
    p = tmp_path / "y.trc"
    write_markers(p, MarkerData(list(MARKERS), yup, 100.0))
    d = read_markers(p)
    assert d.meta["up"] == "y"
    np.testing.assert_allclose(d.xyz_m, X, atol=1e-6)
    assert read_markers(p, up="y").meta["up"] == "y"
    dz = read_markers(p, up="z")
    np.testing.assert_allclose(dz.xyz_m, yup, atol=1e-6)
    with pytest.raises(InputError, match="up"):
        read_markers(p, up="x")


def test_units_metres_csv_and_trc(tmp_path):
    p = tmp_path / "m.trc"
    X = _standing(5, 3)
    write_markers(p, MarkerData(list(MARKERS), X, 50.0))
    text = p.read_text().replace("\tmm\t", "\tm\t")
    lines = text.splitlines()
    out = lines[:6] + ["\t".join(c if i < 2 else (str(float(c) / 1000) if c else c)
                                 for i, c in enumerate(ln.split("\t"))) for ln in lines[6:]]
    p.write_text("\n".join(out) + "\n")
    np.testing.assert_allclose(read_markers(p).xyz_m, X, atol=1e-6)


def test_to_marker_set_vicon_names():
    rng = np.random.default_rng(0)
    names = ["LFHD", "RFHD", "LBHD", "RBHD", "C7", "LSHO", "RSHO", "LELB", "RELB", "LWRA", "LWRB",
             "RWRA", "RWRB", "LFWT", "LBWT", "RFWT", "RBWT", "LKNE", "RKNE", "LANK", "RANK",
             "LTOE", "RTOE", "T10"]
    X = rng.normal(size=(4, len(names), 3))
    X[1, names.index("LWRB")] = np.nan
    d = to_marker_set(MarkerData([f"s:{n}" for n in names], X, 120.0, 7))
    assert d.labels == list(MARKERS)
    ix = {n: i for i, n in enumerate(names)}
    np.testing.assert_allclose(d.marker("FHEAD"), 0.5 * (X[:, ix["LFHD"]] + X[:, ix["RFHD"]]))
    np.testing.assert_allclose(d.marker("RHEAD"), 0.5 * (X[:, ix["RFHD"]] + X[:, ix["RBHD"]]))
    np.testing.assert_allclose(d.marker("NECK"), X[:, ix["C7"]])
    np.testing.assert_allclose(d.marker("RHIP"), 0.5 * (X[:, ix["RFWT"]] + X[:, ix["RBWT"]]))
    assert np.isnan(d.marker("LWRI")[1]).all() and np.isfinite(d.marker("LWRI")[0]).all()
    assert d.first_frame == 7 and d.rate_hz == 120.0


def test_to_marker_set_plug_in_gait_hips_and_missing():
    names = ["LFHD", "RFHD", "LBHD", "RBHD", "C7", "LSHO", "RSHO", "LELB", "RELB", "LWRA", "LWRB",
             "RWRA", "RWRB", "LASI", "LPSI", "RASI", "RPSI", "LKNE", "RKNE", "LANK", "RANK"]
    X = np.random.default_rng(1).normal(size=(3, len(names), 3))
    d = MarkerData(names, X, 100.0)
    with pytest.raises(InputError, match="LTOE, RTOE"):
        to_marker_set(d)
    s = to_marker_set(d, allow_missing=True)
    np.testing.assert_allclose(s.marker("LHIP"), 0.5 * (X[:, names.index("LASI")]
                                                        + X[:, names.index("LPSI")]))
    assert np.isnan(s.marker("LTOE")).all()
    assert s.meta["missing"] == ["LTOE", "RTOE"]


def test_resample_linear():
    T = 121
    t = np.arange(T) / 120.0
    X = np.zeros((T, 1, 3))
    X[:, 0, 0] = t
    d = resample(MarkerData(["A"], X, 120.0, 240), 60.0)
    assert d.n_frames == 61 and d.first_frame == 120
    np.testing.assert_allclose(d.xyz_m[:, 0, 0], np.arange(61) / 60.0, atol=1e-12)


def test_bad_files(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        read_markers(tmp_path / "nope.c3d")
    p = tmp_path / "x.txt"
    p.write_text("hello")
    with pytest.raises(InputError, match="unknown marker file type"):
        read_markers(p)
    q = tmp_path / "bad.csv"
    q.write_text("frame,t_s,A_x_mm,A_y_mm\n0,0,1,2\n")
    with pytest.raises(InputError, match="lacks column"):
        read_markers(q)
    r = tmp_path / "bad.c3d"
    r.write_bytes(b"\x00" * 100)
    with pytest.raises(InputError):
        read_markers(r)


# ---------------------------------------------------------------------------- real data
@needs_data
def test_cmu_c3d_to_18():
    d = read_markers(DATA / "cmu" / "07_01.c3d")
    assert d.rate_hz == 120.0 and d.n_frames == 316 and len(d.labels) == 41
    assert "LFHD" in d.labels and d.meta["up"] == "z"
    assert d.first_frame == 234  # header first frame field 235
    s = to_marker_set(d)
    assert s.labels == list(MARKERS) and np.isfinite(s.xyz_m).all()
    z = np.nanmedian(s.xyz_m[..., 2], axis=0)
    assert 1.5 < z[MARKERS.index("FHEAD")] < 1.85
    assert z[MARKERS.index("LTOE")] < 0.15 and z[MARKERS.index("LKNE")] < 0.65
    # straight walk along +X of about 3.6 m
    pel = s.marker("LHIP")
    assert 3.0 < pel[-1, 0] - pel[0, 0] < 4.2


@needs_data
def test_hdm05_unlabeled_and_prefix():
    d = read_markers(DATA / "hdm05" / "HDM_mm_01-02_03_120.c3d")
    assert len(d.unlabeled_m) == 3 and all(u.shape == (d.n_frames, 3) for u in d.unlabeled_m)
    assert "LFHD" in d.labels and not any(":" in s for s in d.labels)
    assert np.isfinite(to_marker_set(d).xyz_m).mean() > 0.99


@needs_data
def test_mocap_toolbox_trc_to_18():
    d = read_markers(DATA / "mocaptoolbox_qualisys" / "walk1.trc")
    assert d.rate_hz == 60.0 and d.meta["up"] == "z"
    s = to_marker_set(d)
    assert s.meta["mapping"]["FHEAD"] == ["Head_FL", "Head_FR"]
    assert s.meta["mapping"]["LWRI"] == ["Radius_L", "Ulna_L"]
    assert 0.98 < np.isfinite(s.xyz_m[..., 0]).mean() <= 1.0
    assert np.nanmedian(s.marker("FHEAD")[:, 2]) > 1.4


@needs_data
@pytest.mark.parametrize("rel", ["addbiomechanics_tutorial/motion_capture_walk.trc",
                                 "opencap_lab/walking1.trc",
                                 "camargo2021/levelground_ccw_fast_01_01.trc"])
def test_y_up_real_trc(rel):
    d = read_markers(DATA / rel)
    assert d.meta["up"] == "y"
    z = d.xyz_m[..., 2]
    assert np.nanmin(z) > -0.05 and 0.9 < np.nanmax(z) < 1.9
    with pytest.raises(InputError, match="FHEAD"):  # no head markers in these sets
        to_marker_set(d)


@pytest.mark.parametrize("first", [0, 65534, 65535, 100000, 300000])
def test_c3d_first_frame_beyond_16_bits(tmp_path, first):
    d = MarkerData(["A"], np.ones((3, 1, 3)), 60.0, first)
    write_markers(tmp_path / "f.c3d", d)
    assert read_markers(tmp_path / "f.c3d").first_frame == first


def test_c3d_too_many_frames_is_a_clear_error(tmp_path):
    d = MarkerData(["A"], np.zeros((65536, 1, 3)), 60.0)
    with pytest.raises(InputError, match="do not fit a C3D"):
        write_markers(tmp_path / "long.c3d", d)
