"""The simulated studio: rig, actors, occlusion, rendering vs truth, sessions, sim: sources."""
from __future__ import annotations

import csv
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from common.calibration import load_calibration, save_calibration
from common.camera import Camera
from common.conventions import MARKER_INDEX, MARKERS
from common.errors import InputError
from common.markers import read_markers
from common.sim.actors import make_actor
from common.sim.occlusion import segment_distance, visible_from
from common.sim.render import OCCLUDED, VISIBLE, Renderer
from common.sim.rig import default_rig

REPO = Path(__file__).resolve().parents[2]
CHECKER = REPO / ".." / "shared" / "tools" / "check_dots_stream.py"
DATA = REPO / ".." / "shared" / "data" / "markers_c3d_trc"


def _match(truth_uv, dots_uv):
    """Distance from every true spot to the nearest detection (px)."""
    if len(dots_uv) == 0:
        return np.full(len(truth_uv), np.inf)
    d = np.linalg.norm(truth_uv[:, None] - dots_uv[None, :, :2], axis=-1)
    return d.min(axis=1)


# ------------------------------------------------------------------------------ geometry
def test_segment_distance_against_brute_force():
    rng = np.random.default_rng(0)
    p0, p1, q0, q1 = (rng.normal(size=(200, 3)) for _ in range(4))
    q1[:50] = q0[:50]  # degenerate second segments (points)
    p1[50:60] = p0[50:60] + 1e-3 * (q1[50:60] - q0[50:60])  # nearly parallel
    d = segment_distance(p0, p1, q0, q1)
    s = np.linspace(0, 1, 201)
    P = p0[:, None] + s[None, :, None] * (p1 - p0)[:, None]
    Q = q0[:, None] + s[None, :, None] * (q1 - q0)[:, None]
    bf = np.linalg.norm(P[:, :, None] - Q[:, None, :], axis=-1).min(axis=(1, 2))
    assert np.all(d <= bf + 1e-12)
    assert np.all(bf - d < 0.03)


def test_visible_from_capsule_between():
    cam = np.array([0.0, 0.0, 0.0])
    pts = np.array([[0.0, 0.0, 5.0], [2.0, 0.0, 5.0], [0.0, 0.0, 2.05]])
    A = np.array([[-0.5, 0.0, 2.0]])
    B = np.array([[0.5, 0.0, 2.0]])
    vis = visible_from(cam, pts, A, B, np.array([0.1]))
    # behind the bar: hidden; beside it: seen; inside it: the bar itself is ignored
    assert vis.tolist() == [False, True, True]


# ------------------------------------------------------------------------------ rig
def test_default_rig():
    cal = default_rig(4)
    assert cal.ids == ["cam1", "cam2", "cam3", "cam4"] and cal.world == "floor"
    fs = [c.fx for c in cal.cameras]
    assert fs.count(800.0) == 3 and min(fs) == pytest.approx(560.0)
    centre = np.array([[0.0, 0.0, 0.9], [0.0, 0.0, 0.05], [0.0, 0.0, 1.7]])
    dists = []
    for c in cal.cameras:
        assert (c.width, c.height) == (640, 480) and c.dist[0] < 0
        assert c.in_image(c.project(centre)).all(), c.id
        dists.append(np.linalg.norm(c.center_m[:2]))
        assert c.center_m[0] > 0  # all on the +X half: a 180 degree arc
    assert min(dists) == pytest.approx(3.9) and max(dists) == pytest.approx(5.5)
    az = np.degrees([np.arctan2(c.center_m[1], c.center_m[0]) for c in cal.cameras])
    assert az.max() - az.min() == pytest.approx(160.0)
    ring = default_rig(8)
    assert len(ring.cameras) == 8
    azr = np.degrees([np.arctan2(c.center_m[1], c.center_m[0]) for c in ring.cameras])
    assert len(set(np.round(azr).tolist())) == 8
    with pytest.raises(ValueError, match="n_cameras"):
        default_rig(0)


# ------------------------------------------------------------------------------ actors
@pytest.fixture(scope="module")
def walk():
    return make_actor("builtin:walk", seconds=20, rate_hz=60, rng=11)


def test_walk_deterministic_and_seed_dependent(walk):
    again = make_actor("builtin:walk", seconds=20, rate_hz=60, rng=11)
    other = make_actor("builtin:walk", seconds=20, rate_hz=60, rng=12)
    assert np.array_equal(walk.xyz_m, again.xyz_m)
    assert not np.allclose(walk.xyz_m, other.xyz_m)


def test_walk_is_plausible(walk):
    X = walk.xyz_m
    I = MARKER_INDEX
    assert X.shape == (1200, 18, 3) and np.isfinite(X).all()
    assert walk.labels == list(MARKERS)
    z = X[..., 2]
    assert z.min() > 0.0 and z[:, I["FHEAD"]].min() > 1.45
    # on the floor (3 m x 5 m, with the rod of a marker to spare)
    assert np.abs(X[..., 0]).max() < 1.7 and np.abs(X[..., 1]).max() < 2.7
    # it walks: several metres, many steps, speeds of a walk
    pel = 0.5 * (X[:, I["LHIP"]] + X[:, I["RHIP"]])
    v = np.linalg.norm(np.diff(pel[:, :2], axis=0), axis=1) * 60
    assert walk.meta["distance_m"] > 5 and walk.meta["steps"] > 12
    assert 0.7 < v.max() < 1.8
    # it stops: half a second or more nearly still, after having walked
    still = v < 0.05
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], still, [0]]))))[::2]
    assert runs.max() > 30
    # planted feet: each toe is at rest (below 3.5 cm, slower than 5 cm/s) a good part of the time
    for m in ("LTOE", "RTOE"):
        vz = np.linalg.norm(np.diff(X[:, I[m]], axis=0), axis=1) * 60
        planted = (vz < 0.05) & (X[1:, I[m], 2] < 0.035)
        assert 0.3 < planted.mean() < 0.95
        assert X[:, I[m], 2].max() > 0.08  # and lifted in swing
    # limb lengths of a rigid skeleton stay nearly constant
    for a, b in (("LKNE", "LANK"), ("RSHO", "RELB"), ("LELB", "LWRI"), ("LHEAD", "RHEAD")):
        L = np.linalg.norm(X[:, I[a]] - X[:, I[b]], axis=1)
        assert L.std() < 0.02, (a, b, L.std())
    # the legs alternate: left and right ankle heights anti-correlated while walking
    moving = np.concatenate([[False], v > 0.6])
    la, ra = X[moving, I["LANK"], 2], X[moving, I["RANK"], 2]
    assert np.corrcoef(la, ra)[0, 1] < 0
    # arms swing against the legs: left wrist forward when the right ankle is forward
    fwd = np.diff(pel[:, :2], axis=0, prepend=pel[:1, :2])
    fwd /= np.maximum(np.linalg.norm(fwd, axis=1, keepdims=True), 1e-9)
    lw = np.sum((X[:, I["LWRI"], :2] - pel[:, :2]) * fwd, axis=1)
    ra_f = np.sum((X[:, I["RANK"], :2] - pel[:, :2]) * fwd, axis=1)
    assert np.corrcoef(lw[moving], ra_f[moving])[0, 1] > 0.3


@pytest.mark.parametrize("motion", ["builtin:look", "builtin:reach"])
def test_standing_actors(motion):
    a = make_actor(motion, seconds=6, rate_hz=60, rng=3)
    X = a.xyz_m
    I = MARKER_INDEX
    assert np.isfinite(X).all()
    ank = X[:, I["LANK"]]
    assert np.ptp(ank, axis=0).max() < 0.01  # feet stay put
    if motion == "builtin:look":
        h = X[:, I["FHEAD"]] - 0.5 * (X[:, I["LHEAD"]] + X[:, I["RHEAD"]])
        yaw = np.degrees(np.arctan2(h[:, 1], h[:, 0]))
        assert np.ptp(yaw) > 40
    else:
        reach = np.linalg.norm(X[:, I["LWRI"]] - X[:, I["LSHO"]], axis=1)
        reach_r = np.linalg.norm(X[:, I["RWRI"]] - X[:, I["RSHO"]], axis=1)
        assert max(reach.max(), reach_r.max()) > 0.45


def test_wand_and_triangle():
    w = make_actor("builtin:wand", seconds=10, rate_hz=60, rng=1, rod_m=1.2)
    L = np.linalg.norm(w.xyz_m[:, 0] - w.xyz_m[:, 1], axis=1)
    np.testing.assert_allclose(L, 1.2, atol=1e-9)
    assert w.labels == ["WAND_A", "WAND_B"] and w.xyz_m[:, 1, 2].min() >= 0.08
    assert np.ptp(w.xyz_m[:, 0, 1]) > 2.0  # swept through the volume
    t = make_actor("builtin:triangle", seconds=1, rate_hz=60)
    np.testing.assert_allclose(t.xyz_m[0], [[0, 0, 0], [1.5, 0, 0], [0, 1.0, 0]])
    with pytest.raises(InputError, match="0.1 m"):
        make_actor("builtin:triangle", seconds=1, triangle_m=(1.0, 1.05))
    with pytest.raises(InputError, match="unknown builtin"):
        make_actor("builtin:dance")
    with pytest.raises(InputError, match="builtin:NAME"):
        make_actor("walk")


@pytest.mark.skipif(not (DATA / "cmu" / "07_01.c3d").is_file(), reason="real C3D data absent")
def test_c3d_actor_on_the_floor():
    a = make_actor(f"c3d:{DATA / 'cmu' / '07_01.c3d'}", seconds=60, rate_hz=60)
    assert a.n_frames == 158  # 316 frames at 120 Hz -> 60 Hz
    X = a.xyz_m
    assert np.abs(X[..., 0]).max() < 1.5 and np.abs(X[..., 1]).max() < 2.5
    assert np.ptp(X[:, MARKER_INDEX["LHIP"], 1]) > 3.0  # the walk now runs along Y
    assert len(a.cap_r_m) == 12


# ------------------------------------------------------------------------------ rendering
@pytest.fixture(scope="module")
def detector_cls():
    from capture_node.detect import Detector
    return Detector


def test_render_spots_match_projected_truth(walk, detector_cls):
    cal = default_rig(4)
    errs, missed, n_vis, n_occ, peaks = [], 0, 0, 0, []
    for cam in cal.cameras[:2]:
        r = Renderer(cam, rng=5)
        det = detector_cls(cam.width, cam.height)
        for k in range(0, walk.n_frames, 40):
            img, info = r.render(walk.xyz_m[k], walk.cap_a_m[k], walk.cap_b_m[k], walk.cap_r_m)
            assert img.dtype == np.uint8 and img.shape == (480, 640)
            dots = det.detect(img)
            vis = info.state == VISIBLE
            n_vis += vis.sum()
            n_occ += (info.state == OCCLUDED).sum()
            d = _match(info.uv_px[vis], dots)
            # two bulbs closer than a spot width merge into one dot: only isolated ones count
            uv = info.uv_px[vis]
            sep = np.linalg.norm(uv[:, None] - uv[None], axis=-1) + 1e9 * np.eye(len(uv))
            iso = sep.min(axis=1) > 6 if len(uv) > 1 else np.ones(len(uv), bool)
            errs += list(d[iso])
            missed += int((d[iso] > 1.0).sum())
            peaks += list(img.max() for _ in [0])
    errs = np.asarray(errs)
    assert n_vis > 200 and n_occ > 10
    assert missed / len(errs) < 0.02
    assert np.median(errs[errs < 1]) < 0.12
    assert 120 <= np.median(peaks) <= 255


def test_peak_and_size_fall_with_distance():
    cam = default_rig(4).cameras[0]
    r = Renderer(cam, rng=0)
    a_near, s_near = r.spot_model(3.0)
    a_far, s_far = r.spot_model(7.0)
    assert a_near > a_far and s_near > s_far
    a_ref, s_ref = r.spot_model(r.d_ref)
    assert a_ref == pytest.approx(190.0) and 2.4 < 2.3548 * s_ref < 3.4  # ~3 px wide


def test_occlusion_hides_markers(detector_cls):
    cam = Camera.look_at("c", 640, 480, 800.0, (0, -5, 1), (0, 0, 1))
    r = Renderer(cam, rng=1)
    det = detector_cls(640, 480)
    pts = np.array([[0.0, 0.5, 1.0], [0.6, 0.5, 1.0]])
    A = np.array([[-0.2, 0.0, 0.6]])
    B = np.array([[-0.2, 0.0, 1.4]])
    img0, info0 = r.render(pts, A, B, np.array([0.1]))
    assert info0.state.tolist() == [VISIBLE, VISIBLE]
    A[0, 0] = B[0, 0] = 0.0  # the bar moves in front of the first bulb
    img1, info1 = r.render(pts, A, B, np.array([0.1]))
    assert info1.state.tolist() == [OCCLUDED, VISIBLE]
    uv_true = cam.project(pts)
    d0 = _match(uv_true, det.detect(img0))
    d1 = _match(uv_true, det.detect(img1))
    assert (d0 < 0.5).all()
    assert d1[0] > 5 and d1[1] < 0.5


def test_noise_px_is_position_noise(detector_cls):
    cam = Camera.look_at("c", 640, 480, 800.0, (0, -5, 1), (0, 0, 1))
    g = np.stack(np.meshgrid(np.linspace(-1.2, 1.2, 6), np.linspace(0.3, 1.7, 5)), -1).reshape(-1, 2)
    pts = np.column_stack([g[:, 0], np.zeros(len(g)), g[:, 1]])
    det = detector_cls(640, 480)
    out = {}
    for noise in (0.0, 1.0):
        r = Renderer(cam, rng=2, noise_px=noise)
        e = []
        for _ in range(10):
            img, info = r.render(pts)
            dots = det.detect(img)
            d = np.linalg.norm(info.uv_px[:, None] - dots[None, :, :2], axis=-1)
            j = d.argmin(axis=1)
            e.append(dots[j, :2] - info.uv_px)
        out[noise] = np.concatenate(e)
    assert out[0.0].std() < 0.1
    assert 0.85 < out[1.0].std() < 1.15


def test_stray_spots_and_motion_blur(detector_cls):
    cam = Camera.look_at("c", 640, 480, 800.0, (0, -5, 1), (0, 0, 1))
    det = detector_cls(640, 480)
    img, _ = Renderer(cam, rng=3, stray=6).render(np.zeros((0, 3)))
    assert img.max() > 100 and len(det.detect(img)) >= 1  # lamps show up as bright blobs
    lit = {}
    for exp in (0.0, 0.01):
        r = Renderer(cam, rng=3, exposure_s=exp)
        img, info = r.render(np.array([[0.0, 0.0, 1.0]]),
                             xyz_motion_m=np.array([[0.1, 0.0, 0.0]]))
        row = img[int(round(info.uv_px[0, 1]))].astype(float) - 8
        lit[exp] = (row > 25).sum()
    # 0.1 m at 5 m and f = 800 px: a 16 px streak instead of a 3 px spot
    assert lit[0.0] <= 5 and lit[0.01] >= 10


def test_visible_kernel_matches_visible_from():
    from common.sim.render import visible_kernel

    rng = np.random.default_rng(7)
    center = np.array([0.3, -4.0, 1.2])
    xyz = rng.uniform(-1, 1, (400, 3)) + [0, 0, 1]
    xyz[:5] = np.nan  # absent bulbs
    A = rng.uniform(-1, 1, (14, 3)) + [0, 0, 1]
    B = A + rng.normal(0, 0.3, (14, 3))
    B[0] = A[0]          # a degenerate capsule (a sphere)
    B[1] = A[1] + 1e-12  # nearly degenerate
    B[2] = A[2] + 1e-3 * (center - A[2])  # nearly along the sight lines
    A[3, 1] = np.nan     # a capsule without a position hides nothing
    r = rng.uniform(0.02, 0.15, 14)
    for margin in (0.0, 0.02, -0.01):
        with np.errstate(invalid="ignore"):
            want = visible_from(center, xyz, A, B, r, margin)
        got = np.empty(len(xyz), bool)
        visible_kernel(center, xyz, A, B, r, margin, got)
        assert np.array_equal(got, want)
        assert 0.2 < got[5:].mean() < 0.95  # both outcomes well represented


@pytest.mark.parametrize("kw", [{}, {"stray": 6, "noise_px": 0.4}, {"exposure_s": 0.004}])
def test_render_kernels_match_numpy_twin(walk, kw):
    cal = default_rig(4)
    for ci in (0, 2):
        cam = cal.cameras[ci]
        fast, ref = (Renderer(cam, rng=ci, impl=impl, **kw) for impl in ("numba", "numpy"))
        assert fast.impl == "numba" and ref.impl == "numpy"
        for k in range(0, walk.n_frames, 97):
            xyz = walk.xyz_m[k].copy()
            xyz[0] = np.nan                                  # absent
            xyz[1] = cam.center_m + 2 * (cam.center_m - xyz[2])  # behind the camera
            mot = walk.xyz_m[k + 1] - walk.xyz_m[k] if "exposure_s" in kw else None
            a, ia = fast.render(xyz, walk.cap_a_m[k], walk.cap_b_m[k], walk.cap_r_m, mot)
            b, ib = ref.render(xyz, walk.cap_a_m[k], walk.cap_b_m[k], walk.cap_r_m, mot)
            assert a.dtype == np.uint8 and a.shape == b.shape
            assert np.array_equal(ia.state, ib.state)
            assert ia.state[0] == 3 and ia.state[1] == 1
            np.testing.assert_allclose(ia.uv_px, ib.uv_px, rtol=0, atol=1e-9)
            np.testing.assert_allclose(ia.distance_m, ib.distance_m, rtol=1e-14)
            np.testing.assert_array_equal(ia.peak_dn, ib.peak_dn)
            d = np.abs(a.astype(int) - b)
            # the same draws: equal up to math.erf vs scipy's erf on a rounding boundary
            assert d.max() <= 1 and (d > 0).sum() <= 2
        # the random streams stayed in step
        assert fast.rng.integers(1 << 30) == ref.rng.integers(1 << 30)
    with pytest.raises(ValueError, match="impl"):
        Renderer(cal.cameras[0], impl="fortran")


def test_render_noise_statistics():
    """The image model's distributions: background level and variance, spot shot noise, the
    stray lamps' flicker (every frame of the fast renderer)."""
    cam = Camera.look_at("c", 640, 480, 800.0, (0, -5, 1), (0, 0, 1))
    r = Renderer(cam, rng=4)
    bg = np.stack([r.render(np.zeros((0, 3)))[0] for _ in range(20)]).astype(float)
    # N(8, 8 + 2^2) rounded to whole DN and clipped at 0
    from scipy.stats import norm

    k = np.arange(256.0)
    pk = np.diff(norm.cdf(np.r_[-np.inf, k[1:] - 8.5, np.inf], scale=np.sqrt(12.0)))
    mean = (k * pk).sum()
    var = (k * k * pk).sum() - mean ** 2
    assert abs(bg.mean() - mean) < 0.02 and abs(bg.var() - var) < 0.1
    hist = np.bincount(bg.astype(int).ravel(), minlength=256) / bg.size
    assert np.abs(hist - pk).max() < 0.003
    # one bulb rendered 400 times at the same place: the peak pixel's variance is shot noise
    # (= its mean above the background, 1 e-/DN) plus the background's
    pts = np.array([[0.0, 0.0, 1.0]])
    uv = cam.project(pts)[0]
    y, x = (int(round(c)) for c in uv[::-1])
    vals = np.array([r.render(pts)[0][y, x] for _ in range(400)], float)
    a, _ = r.spot_model(np.linalg.norm(pts[0] - cam.center_m))
    assert 40 < vals.mean() - 8 < a + 1
    shot = vals.mean() - 8.0
    assert 0.75 < (vals.var() - var) / shot < 1.3
    # stray lamps flicker by 3 % (the integrated brightness of a small lamp)
    rs = Renderer(cam, rng=5, stray=1)
    u, v = (int(round(c)) for c in rs._stray[0][:2])
    tot = np.array([rs.render(np.zeros((0, 3)))[0][v - 5:v + 6, u - 5:u + 6].astype(float).sum()
                    - 8.0 * 121 for _ in range(300)])
    # variance beyond the shot noise (= the flux) and the 121 background pixels' is the flicker
    flicker = np.sqrt(max(tot.var() - tot.mean() - 121 * var, 0.0)) / tot.mean()
    assert 0.018 < flicker < 0.036


def test_render_rate_bench():
    from common.sim.bench import run

    rows = run(True)
    assert rows[0]["bench"] == "spine" and rows[0]["case"] == "render 640x480"
    assert rows[0]["per_s"] > 50 and rows[0]["ms"] > 0


# ------------------------------------------------------------------------------ sessions
@pytest.fixture(scope="module")
def walk_session(tmp_path_factory):
    from common.sim.session import simulate

    out = tmp_path_factory.mktemp("sim") / "walk"
    summary = simulate("builtin:walk", out, cameras=3, seconds=2.0, noise_px=0.05,
                       drop_rate=0.15, frames=True, seed=4, t0_ns=1_700_000_000_000_000_000,
                       progress=False)
    return out, summary


def test_session_layout_and_ground_truth(walk_session):
    from common.sessions import SessionReader

    out, s = walk_session
    assert s["frames"] == 120 and s["cameras"] == ["cam1", "cam2", "cam3"]
    rd = SessionReader(out)
    assert set(rd.topics) == {f"{k}/cam{i}" for k in ("dots", "frame") for i in (1, 2, 3)}
    md = read_markers(out / "ground_truth" / "markers.c3d")
    assert md.labels == list(MARKERS) and md.n_frames == 120 and md.first_frame == 0
    truth = make_actor("builtin:walk", 2.0, 60.0, np.random.default_rng(4).spawn(2)[0])
    np.testing.assert_allclose(md.xyz_m, truth.xyz_m, atol=1e-6)
    cal = load_calibration(out / "ground_truth" / "calibration.toml")
    assert cal.ids == ["cam1", "cam2", "cam3"]
    with open(out / "ground_truth" / "frames.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 360
    it = np.load(out / "ground_truth" / "image_truth.npz")
    assert it["uv_px"].shape == (3, 120, 18, 2)
    # drop rate honoured, dropped frames accounted for in the messages
    n_drop = sum(int(r["dropped"]) for r in rows)
    assert 0.08 < n_drop / 357 < 0.24  # frame 0 is never dropped
    assert n_drop == sum(s["dropped"].values())
    for cam in ("cam1", "cam2", "cam3"):
        msgs = list(rd.messages(f"dots/{cam}", "dots"))
        assert [m["seq"] for m in msgs] == list(range(len(msgs)))
        frames = [m["frame"] for m in msgs]
        gaps = np.diff(frames) - 1
        assert sum(m["dropped"] for m in msgs) == gaps.sum() == 120 - len(msgs)
        assert all(m["dropped"] == g for m, g in zip(msgs[1:], gaps))
        assert all(m["trigger"] == 0 for m in msgs)
        t = np.array([m["t_ns"] for m in msgs])
        np.testing.assert_array_equal(t - 1_700_000_000_000_000_000,
                                      np.round(np.array(frames) / 60 * 1e9).astype(np.int64))
        # the stored frames are the ones the dots came from
        fr = list(rd.messages(f"frame/{cam}", "frame"))
        assert [m["frame"] for m in fr] == frames and fr[0]["encoding"] == "gray8"
        # dots near the truth
        ci = int(cam[-1]) - 1
        m0 = msgs[10]
        uv = it["uv_px"][ci, m0["frame"]]
        ok = np.isfinite(uv[:, 0])
        d = _match(uv[ok], np.asarray(m0["dots"]))
        assert np.median(d) < 0.3
    meta = rd.meta["simulation"]
    assert meta["motion"] == "builtin:walk" and meta["drop_rate"] == 0.15


@pytest.mark.skipif(not CHECKER.is_file(), reason="shared check_dots_stream.py absent")
def test_session_passes_dots_checker(walk_session):
    spec = importlib.util.spec_from_file_location("check_dots_stream", CHECKER)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out, _ = walk_session
    for cam in ("cam1", "cam2", "cam3"):
        st = mod.read_session(str(out), cam, 640, 480)
        assert st.ok, st.violations[:5]
        assert len(st.frames) > 90


def test_sim_frame_source_matches_simulate(walk_session):
    from common.sessions import SessionReader
    from common.sim.frames import SimFrameSource

    out, _ = walk_session
    src = SimFrameSource("sim:builtin:walk?seconds=2&seed=4&cameras=3&drop=0.15&noise=0.05", "cam2")
    got = list(src)
    stored = list(SessionReader(out).messages("frame/cam2", "frame"))
    assert [k for k, _, _ in got] == [m["frame"] for m in stored]
    for (k, t_ns, img), m in zip(got[:5], stored[:5]):
        assert t_ns == round(k / 60 * 1e9)
        assert np.array_equal(img, np.frombuffer(m["data"], np.uint8).reshape(480, 640))
    # the session's studio table names a source that renders the same frames
    spec = SessionReader(out).studio["camera"][1]["source"]
    assert spec.startswith("sim:builtin:walk?") and "seed=4" in spec
    again = SimFrameSource(spec, "cam2")
    k, t_ns, img = next(iter(again))
    assert k == got[0][0] and np.array_equal(img, got[0][2])
    # a session directory plays its stored frames back
    back = list(SimFrameSource(str(out), "cam2"))
    assert len(back) == len(stored) and np.array_equal(back[3][2], got[3][2])
    k, t_ns, _ = next(iter(SimFrameSource("builtin:walk?seconds=1&offset_ms=3", "cam1",
                                          t0_ns=10, offset_s=0.005)))
    assert (k, t_ns) == (0, 10 + 5_000_000)
    with pytest.raises(InputError, match="no camera"):
        SimFrameSource("builtin:walk?seconds=1", "cam9")
    with pytest.raises(InputError, match="unknown parameter"):
        SimFrameSource("builtin:walk?secs=1", "cam1")


def test_offsets_and_calibration_file(tmp_path):
    from common.sessions import SessionReader
    from common.sim.session import simulate

    cal = default_rig(2)
    save_calibration(cal, tmp_path / "rig.toml")
    s = simulate("builtin:triangle", tmp_path / "tri", calibration=tmp_path / "rig.toml",
                 seconds=0.5, offsets_s=[0.0, 0.004], seed=1, t0_ns=0, progress=False)
    assert s["cameras"] == ["cam1", "cam2"]
    rd = SessionReader(tmp_path / "tri")
    m = next(iter(rd.messages("dots/cam2", "dots")))
    assert m["t_ns"] == 4_000_000 and m["trigger"] == -1
    assert len(m["dots"]) == 3  # the three floor bulbs
    md = read_markers(tmp_path / "tri" / "ground_truth" / "markers.c3d")
    assert md.labels == ["TRI_O", "TRI_X", "TRI_Y"]
    with pytest.raises(InputError, match="session exists"):
        simulate("builtin:triangle", tmp_path / "tri", seconds=0.5, progress=False)
    cam_world = default_rig(2)
    cam_world.world = "camera:cam1"
    save_calibration(cam_world, tmp_path / "camworld.toml")
    with pytest.raises(InputError, match="floor frame"):
        simulate("builtin:walk", tmp_path / "y", calibration=tmp_path / "camworld.toml",
                 seconds=0.5, progress=False)
    with pytest.raises(InputError, match="offsets"):
        simulate("builtin:triangle", tmp_path / "x", cameras=2, offsets_s=[0, 1, 2],
                 seconds=0.5, progress=False)


def test_cli_simulate(tmp_path, capsys):
    from common.cli import main

    out = tmp_path / "wand"
    rc = main(["simulate", "--motion", "builtin:wand", "--out", str(out), "--cameras", "2",
               "--seconds", "0.5", "--seed", "2", "--json", str(tmp_path / "s.json")])
    assert rc == 0
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["labels"] == ["WAND_A", "WAND_B"] and s["frames"] == 30
    assert "lumocap simulate" in capsys.readouterr().out
    assert main(["simulate", "--motion", "builtin:nope", "--out", str(tmp_path / "n")]) == 2
    assert main(["simulate", "--motion", "builtin:walk", "--out", str(tmp_path / "n"),
                 "--drop-rate", "1.5"]) == 2


def test_cli_builtin_arm_dispatch(tmp_path):
    pytest.importorskip("tracker_node.armsim")
    from common.cli import main

    rc = main(["simulate", "--motion", "builtin:arm", "--out", str(tmp_path / "arm"),
               "--seconds", "0.2", "--seed", "1", "--json", str(tmp_path / "a.json")])
    assert rc == 0
    s = json.loads((tmp_path / "a.json").read_text())
    assert s["motion"] == "builtin:arm" and "frame/arm" in s["streams"]
    assert (tmp_path / "arm" / "ground_truth").is_dir()


@pytest.mark.skipif(not (DATA / "mocaptoolbox_qualisys" / "walk1.trc").is_file(),
                    reason="real TRC data absent")
def test_simulate_real_marker_data(tmp_path):
    from common.sim.session import simulate

    s = simulate(f"c3d:{DATA / 'mocaptoolbox_qualisys' / 'walk1.trc'}", tmp_path / "real",
                 cameras=2, seconds=1.0, seed=0, progress=False)
    assert s["frames"] == 60 and s["labels"] == list(MARKERS)
    md = read_markers(tmp_path / "real" / "ground_truth" / "markers.c3d")
    assert np.isfinite(md.xyz_m).mean() > 0.95
    assert min(s["visible_fraction"].values()) > 0.3


def test_sim_frame_source_epoch_starts_at_scene_time():
    import time

    from common.sim.frames import SimFrameSource

    epoch = time.time_ns() - 1_000_000_000  # the studio's scene started a second ago
    src = SimFrameSource(f"builtin:walk?seconds=3&seed=2&epoch_ns={epoch}", "cam1")
    k, t_ns, img = next(iter(src))
    assert 55 <= k <= 120 and t_ns == epoch + round(k / 60 * 1e9)
    ref = SimFrameSource("builtin:walk?seconds=3&seed=2", "cam1")
    assert np.array_equal(ref.actor.xyz_m, src.actor.xyz_m)  # the same scene
