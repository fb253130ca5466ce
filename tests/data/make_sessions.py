"""Regenerate the small recorded sessions under tests/data/ (run from the repo root).

    python tests/data/make_sessions.py

``sim_walk4``: ``lumocap simulate --motion builtin:walk --seconds 2 --seed 0`` (the
simulated studio: 4 cameras, 60 Hz, dots from the capture node's detector,
plus ``ground_truth/``).

``walk4_dots``: 4 cameras on a 180° arc around the capture floor, 60 Hz,
2 s, dots only.  It is recorded the way the studio records: a real
``lumocap record`` process subscribed to four synthetic publishers that send,
per camera frame, the distorted projections of 18 markers of a crude walker
(straight line along +X, swinging limbs).  Until the simulated studio
(``lumocap simulate``) exists this stands in for it; the dots are exact
projections plus 0.05 px noise, with markers outside the image dropped.
"""
from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from common.camera import Camera  # noqa: E402
from common.commands import wait_for_subscribers  # noqa: E402
from common.messages import encode  # noqa: E402
from common.transport import Publisher, Subscriber, free_port  # noqa: E402

CAMS = ("cam1", "cam2", "cam3", "cam4")


def rig() -> list[Camera]:
    out = []
    for i, cam in enumerate(CAMS):
        a = np.deg2rad(-90 + 60 * i)  # -90..90: a 180° arc
        eye = [1.5 + 4.5 * np.cos(a), 4.5 * np.sin(a), 2.2]
        f = 420.0 if i == 1 else 560.0  # one wider lens, as in the thesis
        out.append(Camera.look_at(cam, 640, 480, f, eye, [1.5, 0.0, 1.0],
                                  dist=[-0.18 if i == 1 else -0.08, 0, 0, 0, 0]))
    return out


def walker(t: float) -> np.ndarray:
    """18 markers (SPEC §6 order), metres, a walk along +X at 1.1 m/s."""
    x = 0.2 + 1.1 * t
    ph = 2 * np.pi * 0.9 * t
    s, c = np.sin(ph), np.cos(ph)
    m = np.zeros((18, 3))
    m[0] = [x + 0.10, 0.0, 1.70]           # FHEAD
    m[1] = [x, 0.08, 1.68]                 # LHEAD
    m[2] = [x, -0.08, 1.68]                # RHEAD
    m[3] = [x - 0.05, 0.0, 1.50]           # NECK
    m[4] = [x, 0.20, 1.42]                 # LSHO
    m[5] = [x, -0.20, 1.42]                # RSHO
    m[6] = [x - 0.15 * s, 0.24, 1.15]      # LELB
    m[7] = [x + 0.15 * s, -0.24, 1.15]     # RELB
    m[8] = [x - 0.28 * s, 0.25, 0.90]      # LWRI
    m[9] = [x + 0.28 * s, -0.25, 0.90]     # RWRI
    m[10] = [x, 0.12, 0.95]                # LHIP
    m[11] = [x, -0.12, 0.95]               # RHIP
    m[12] = [x + 0.20 * s, 0.12, 0.52]     # LKNE
    m[13] = [x - 0.20 * s, -0.12, 0.52]    # RKNE
    m[14] = [x + 0.35 * s, 0.12, 0.10 + 0.05 * max(c, 0)]   # LANK
    m[15] = [x - 0.35 * s, -0.12, 0.10 + 0.05 * max(-c, 0)]  # RANK
    m[16] = [x + 0.35 * s + 0.15, 0.12, 0.03]  # LTOE
    m[17] = [x - 0.35 * s + 0.15, -0.12, 0.03]  # RTOE
    return m


def make_walk4(out: Path, seconds: float = 2.0, rate_hz: float = 60.0) -> int:
    cams = rig()
    ports = [free_port() for _ in range(8)]
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "studio.toml"
        lines = ["[studio]", 'name = "tests"', f"rate_hz = {rate_hz}",
                 f'recorder_publish = "tcp://127.0.0.1:{ports[0]}"']
        for i, c in enumerate(CAMS):
            lines += ["[[camera]]", f'id = "{c}"', 'source = "sim:tests"',
                      f'publish = "tcp://127.0.0.1:{ports[1 + i]}"']
        lines += ["[reconstruct]", f'publish = "tcp://127.0.0.1:{ports[5]}"',
                  "[tracker]", f'publish = "tcp://127.0.0.1:{ports[6]}"',
                  "[synth]", f'publish = "tcp://127.0.0.1:{ports[7]}"']
        cfg.write_text("\n".join(lines) + "\n")
        pubs = [Publisher(f"tcp://127.0.0.1:{ports[1 + i]}", hwm=0) for i in range(4)]
        status = Subscriber(f"tcp://127.0.0.1:{ports[0]}", ("status/",))
        if out.exists():
            shutil.rmtree(out)
        rec = subprocess.Popen([sys.executable, "-m", "common.cli", "record", "--config", cfg,
                                "--out", out], cwd=REPO)
        try:
            if not wait_for_subscribers(pubs, 30):
                raise RuntimeError("recorder did not connect")
            rng = np.random.default_rng(2000)
            n_frames = int(seconds * rate_hz)
            t_start = time.time_ns()
            t0 = time.monotonic()
            n = 0
            for k in range(n_frames):
                t_ns = t_start + int(k * 1e9 / rate_hz)
                X = walker(k / rate_hz)
                for cam, pub in zip(cams, pubs):
                    uv = cam.project(X)
                    ok = cam.in_image(uv, margin=2.0)
                    uv = uv[ok] + rng.normal(0, 0.05, (ok.sum(), 2))
                    depth = np.linalg.norm(X[ok] - cam.center_m, axis=1)
                    peak = np.clip(900.0 / depth ** 2 + rng.normal(0, 2, len(depth)), 10, 255)
                    dots = np.column_stack([uv, peak])
                    pub.send(f"dots/{cam.id}", encode(
                        "dots", f"capture-{cam.id}", k, t_ns, cam=cam.id, frame=1000 + k,
                        width=640, height=480, dots=dots, dropped=0, trigger=-1))
                    n += 1
                delay = t0 + (k + 1) / rate_hz - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            time.sleep(1.5)
        finally:
            rec.send_signal(signal.SIGINT)
            rec.wait(20)
            for p in pubs:
                p.close()
            status.close()
    return n


def make_sim_walk4(out: Path) -> None:
    if out.exists():
        shutil.rmtree(out)
    subprocess.run([sys.executable, "-m", "common.cli", "simulate", "--motion", "builtin:walk",
                    "--seconds", "2", "--seed", "0", "--out", out], cwd=REPO, check=True)


if __name__ == "__main__":
    here = Path(__file__).resolve().parent
    make_sim_walk4(here / "sim_walk4")
    n = make_walk4(here / "walk4_dots")
    print(f"walk4_dots: sent {n} dots messages", file=sys.stderr)
