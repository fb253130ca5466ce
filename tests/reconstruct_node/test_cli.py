"""``lumocap reconstruct`` on a simulated session, its outputs and its bad-input errors."""
from __future__ import annotations

import json

import numpy as np
import pytest


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    from common.sim.session import simulate

    out = tmp_path_factory.mktemp("recon") / "walk"
    simulate("builtin:walk", out, cameras=4, seconds=1.5, noise_px=0.1, seed=5,
             progress=False)
    return out


def test_reconstruct_session_to_c3d_with_truth(session, tmp_path, run_cli):
    from common.markers import read_markers

    out = tmp_path / "walk.c3d"
    js = tmp_path / "walk.json"
    cp = run_cli("reconstruct", "--session", session, "--calibration",
                 session / "ground_truth" / "calibration.toml", "--out", out, "--json", js,
                 timeout=120)
    assert "vs truth" in cp.stdout
    s = json.loads(js.read_text())
    for k in ("frames", "coverage", "labelled_fraction", "ms_per_frame"):
        assert k in s
    assert s["frames"] == 90 and s["sync"] == "trigger"
    tr = s["truth"]
    assert tr["ghosts"] == 0
    assert tr["reconstructed_fraction"] > 0.98
    for png in s["report"].values():
        assert (tmp_path / png).exists() or __import__("os").path.exists(png)
    md = read_markers(out)
    assert md.labels[:18][0] == "FHEAD" and md.xyz_m.shape[0] == 90
    if tr["labelled_of_seen2"] > 0:
        assert tr["right_label_fraction"] >= 0.999
    # TRC and CSV by extension
    for ext in (".trc", ".csv"):
        run_cli("reconstruct", "--session", session, "--calibration",
                session / "ground_truth" / "calibration.toml", "--out", tmp_path / f"w{ext}",
                "--no-report", timeout=120)
        assert (tmp_path / f"w{ext}").stat().st_size > 1000


def test_reconstruct_bad_input(session, tmp_path, run_cli):
    cal = session / "ground_truth" / "calibration.toml"
    cp = run_cli("reconstruct", "--session", session, "--calibration", cal, "--out",
                 tmp_path / "x.bvh", check=False)
    assert cp.returncode == 2 and "--out" in cp.stderr
    cp = run_cli("reconstruct", "--session", tmp_path / "nope", "--calibration", cal, "--out",
                 tmp_path / "x.c3d", check=False)
    assert cp.returncode == 2 and "nope" in cp.stderr
    bad = tmp_path / "cal.toml"
    bad.write_text('units = "m"\nworld = "floor"\n')
    cp = run_cli("reconstruct", "--session", session, "--calibration", bad, "--out",
                 tmp_path / "x.c3d", check=False)
    assert cp.returncode == 2


def test_unsynchronized_session_is_interpolated(tmp_path):
    """Timestamp assembly of a session with per-camera offsets, interpolation on vs off."""
    from common.calibration import load_calibration
    from common.markers import read_markers, to_marker_set
    from common.sim.session import simulate
    from reconstruct_node.offline import reconstruct_frames
    from reconstruct_node.session_io import load_dots

    out = tmp_path / "unsync"
    simulate("builtin:walk", out, cameras=4, seconds=1.0, noise_px=0.1, seed=6,
             offsets_s=[0.0, 0.008, -0.006, 0.004], progress=False)
    cal = load_calibration(out / "ground_truth" / "calibration.toml")
    d = load_dots(out, cal)
    assert d["sync"] == "timestamp"
    assert np.allclose(d["dt_frames"], -np.array([0.0, 0.008, -0.006, 0.004]) * 60, atol=0.02)
    truth = to_marker_set(read_markers(out / "ground_truth" / "markers.c3d")).xyz_m

    def rms(rec):
        e = []
        for t, fr in enumerate(rec.frames):
            if len(fr.tids):
                dd = np.linalg.norm(fr.xyz_m[:, None] - truth[d["first_frame"] + t][None], axis=2)
                m = np.nanmin(dd, axis=1)
                e += list(m[m < 0.02])
        return float(np.sqrt(np.mean(np.square(e))))

    off = reconstruct_frames(d["cameras"], d["frames_uv"], label=False)
    on = reconstruct_frames(d["cameras"], d["frames_uv"], label=False, dt_frames=d["dt_frames"])
    assert rms(on) < 0.75 * rms(off)
