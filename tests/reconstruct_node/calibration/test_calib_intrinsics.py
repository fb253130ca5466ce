"""Intrinsics: board parsing, ChArUco on synthetic views, the real chessboard images."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from common.errors import InputError
from reconstruct_node.calibration import intrinsics as I

REAL = (Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "calibration_images"
        / "opencv_stereo_chessboard_9x6")


def test_parse_board():
    b = I.parse_board("chessboard:9x6:0.025")
    assert (b.kind, b.inner, b.square_m) == ("chessboard", (9, 6), 0.025)
    assert b.object_points().shape == (54, 3)
    c = I.parse_board("charuco:7x5:0.04:0.03:DICT_4X4_50")
    assert c.inner == (6, 4) and c.dictionary == "DICT_4X4_50"
    for bad, msg in [("chess:9x6:0.1", "expected chessboard"), ("chessboard:9by6:0.1", "9x6"),
                     ("chessboard:9x6:-1", "positive"),
                     ("charuco:7x5:0.04:0.05:DICT_4X4_50", "MARKER_M"),
                     ("charuco:7x5:0.04:0.03:DICT_NOPE", "unknown dictionary")]:
        with pytest.raises(InputError, match=msg):
            I.parse_board(bad)


def _charuco_views(board, n=8, dictionary="DICT_4X4_50"):
    """Board image warped by n known cameras (f=700, k1=0): (views, K)."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    b = cv2.aruco.CharucoBoard((board.cols, board.rows), board.square_m, board.marker_m, d)
    px_per_m = 2000
    W, H = int(board.cols * board.square_m * px_per_m), int(board.rows * board.square_m * px_per_m)
    tex = b.generateImage((W, H), marginSize=0)
    K = np.array([[700.0, 0, 319.5], [0, 700, 239.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    views = []
    for k in range(n):
        rv = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)])
        R, _ = cv2.Rodrigues(rv)
        centre = np.array([board.cols, board.rows, 0]) * board.square_m / 2
        t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.55]) - R @ centre
        # texture pixel (u, v) -> board point (u, v) / px_per_m -> image
        A = K @ np.c_[R[:, :2], t]
        S = np.diag([1 / px_per_m, 1 / px_per_m, 1.0])
        S[:2, 2] = 0.5 / px_per_m
        img = cv2.warpPerspective(tex, A @ S, (640, 480), flags=cv2.INTER_AREA, borderValue=255)
        views.append(img)
    return views, K


def test_charuco_synthetic_views_recover_focal_length():
    board = I.parse_board("charuco:7x5:0.04:0.03:DICT_4X4_50")
    imgs, K = _charuco_views(board)
    det, _ = I._charuco_detector(board)
    views = []
    for k, img in enumerate(imgs):
        d = I.detect_charuco(img, board, det)
        if d is not None:
            views.append((f"v{k}", d[0], d[1]))
    assert len(views) >= 6
    res = I.calibrate_intrinsics(views, (640, 480), "camA", model="thesis")
    assert res.rms_px < 0.5
    assert abs(res.camera.fx / 700 - 1) < 0.01
    assert abs(res.rms_px - res.opencv_rms_px) <= 0.1 * res.opencv_rms_px


def test_charuco_wrong_dictionary_says_what_was_found():
    board = I.parse_board("charuco:7x5:0.04:0.03:DICT_4X4_50")
    imgs, _ = _charuco_views(board, n=2)
    wrong = I.parse_board("charuco:7x5:0.04:0.03:DICT_5X5_50")
    assert I.detect_charuco(imgs[0], wrong) is None
    msg = I.diagnose_board(imgs, wrong)
    assert "markers of DICT_4X4" in msg and "not DICT_5X5_50" in msg


def _real_views(board):
    imgs = sorted(REAL.glob("left*.jpg"))
    views = []
    for p in imgs:
        g = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        d = I.detect_chessboard(g, board)
        if d is not None:
            views.append((p.name, d[0], d[1]))
    return views


@pytest.mark.shared_data
@pytest.mark.skipif(not REAL.is_dir(), reason=f"real chessboard images absent ({REAL})")
@pytest.mark.parametrize("model", ["full"])
def test_real_chessboard_rms_matches_opencv(model, monkeypatch):
    board = I.parse_board("chessboard:9x6:1.0")
    views = _real_views(board)
    assert len(views) == 13
    # calibrate_intrinsics' first fit is the plain LM on every view: kept from its own call
    # rather than run twice (one LM on these 13 views is ~5 s of CPU)
    fits = []
    fit = I.fit_intrinsics

    def recorded_fit(uv, obj, size, model="full"):
        out = fit(uv, obj, size, model)
        fits.append((len(uv), out))
        return out

    monkeypatch.setattr(I, "fit_intrinsics", recorded_fit)
    r = I.calibrate_intrinsics(views, (640, 480), "left", model)
    # every view, no rejection: our LM vs cv2.calibrateCamera on the same detections
    n_views, (intr, _, res) = fits[0]
    assert n_views == 13
    ours = I._rms(res)
    ref = I.opencv_rms([v[1] for v in views], [v[2] for v in views], (640, 480), model)
    assert abs(ours - ref) <= 0.1 * ref, (ours, ref)
    assert ours < 0.6
    # with rejection: the bad view goes and the fit is no worse than OpenCV's on what is kept
    assert r.rms_px <= ours and r.rms_px <= 1.1 * r.opencv_rms_px
    assert abs(r.camera.fx - 536) < 8 and abs(r.camera.cx - 342) < 8


@pytest.mark.shared_data
@pytest.mark.skipif(not REAL.is_dir(), reason=f"real chessboard images absent ({REAL})")
def test_real_board_mismatch_names_what_was_found(run_cli, tmp_path):
    cp = run_cli("calibrate", "intrinsics", "--source", f"images:{REAL}/left0*.jpg",
                 "--board", "chessboard:10x7:0.025", "--camera", "left",
                 "--out", tmp_path / "c.toml", check=False, timeout=120)
    assert cp.returncode == 2
    assert "found a chessboard with 9x6 inner corners" in cp.stderr
    assert "INNER corners" in cp.stderr


@pytest.mark.shared_data
@pytest.mark.skipif(not REAL.is_dir(), reason=f"real chessboard images absent ({REAL})")
def test_real_cli_writes_intrinsics_and_plot(run_cli, tmp_path):
    out = tmp_path / "cal.toml"
    cp = run_cli("calibrate", "intrinsics", "--source", f"images:{REAL}/left*.jpg",
                 "--board", "chessboard:9x6:0.025", "--camera", "left", "--model", "thesis",
                 "--out", out, "--json", tmp_path / "s.json", timeout=180)
    import json

    from common.calibration import load_calibration

    s = json.loads((tmp_path / "s.json").read_text())
    cam = load_calibration(out).camera("left")
    assert not cam.has_extrinsics and cam.fx == cam.fy and cam.dist[1:].tolist() == [0, 0, 0, 0]
    assert s["rms_px"] < 0.5 and Path(s["plots"][0]).is_file()
    assert "RMS" in cp.stdout


@pytest.mark.shared_data
@pytest.mark.skipif(not REAL.is_dir(), reason=f"real chessboard images absent ({REAL})")
def test_video_source_reads_frames(tmp_path):
    path = tmp_path / "board.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (640, 480))
    if not vw.isOpened():
        pytest.skip("no MJPG writer in this OpenCV build")
    for p in sorted(REAL.glob("left0*.jpg")):
        vw.write(cv2.imread(str(p)))
    vw.release()
    frames = list(I.iter_source(f"video:{path}", max_frames=100))
    assert len(frames) == 9 and frames[0][1].shape == (480, 640)
    board = I.parse_board("chessboard:9x6:0.025")
    assert sum(I.detect_chessboard(g, board) is not None for _, g in frames) >= 7


def test_bad_sources_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="no files match"):
        list(I.iter_source(f"images:{tmp_path}/*.png"))
    with pytest.raises(InputError, match="no such file"):
        list(I.iter_source(f"video:{tmp_path}/x.avi"))
    with pytest.raises(InputError, match="expected images:GLOB"):
        list(I.iter_source("rtsp://x"))
