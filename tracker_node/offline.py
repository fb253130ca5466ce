"""Offline arm tracking (``lumocap track-arm``): frame sources, the run, the CSV and the scores.

Sources (SPEC §2):

* ``replay:SESSION`` — the ``frame/<cam>`` stream of a recorded or simulated
  session.  As ``--background``, ``replay:SESSION`` reads the stream
  ``frame/<cam>-bg`` when the session has one (the simulator writes it), and
  otherwise every ``frame/<cam>`` frame of that session (a recording of the
  empty scene).
* ``video:PATH`` — any file OpenCV reads; ``images:GLOB`` — the matching
  image files in lexicographic order.  Colour frames are converted to YCrCb;
  grey frames get neutral chroma (only the Y test then separates the person).

Frame encodings read from sessions: ``ycrcb8``, ``bgr8``, ``gray8``, ``jpeg``.
"""
from __future__ import annotations

import csv
import sys
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from common.errors import InputError
from common.messages import MessageError

CSV_HEADER = ["frame", "t_s", "theta1", "theta2", "theta3", "theta4", "hand_x", "hand_y",
              "hand_z", "state"]


def decode_frame(msg: dict) -> np.ndarray:
    """YCrCb uint8 image (H, W, 3) of a decoded ``frame`` message."""
    import cv2

    w, h, enc, data = msg["width"], msg["height"], msg["encoding"], msg["data"]
    buf = np.frombuffer(data, np.uint8)
    if enc == "ycrcb8":
        if buf.size != w * h * 3:
            raise MessageError("size", f"{buf.size} bytes for a {w}x{h} ycrcb8 frame", "data")
        return buf.reshape(h, w, 3)
    if enc == "bgr8":
        if buf.size != w * h * 3:
            raise MessageError("size", f"{buf.size} bytes for a {w}x{h} bgr8 frame", "data")
        return cv2.cvtColor(buf.reshape(h, w, 3), cv2.COLOR_BGR2YCrCb)
    if enc == "gray8":
        if buf.size != w * h:
            raise MessageError("size", f"{buf.size} bytes for a {w}x{h} gray8 frame", "data")
        return gray_to_ycrcb(buf.reshape(h, w))
    if enc == "jpeg":
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        if img is None:
            raise MessageError("value", "undecodable JPEG", "data")
        return cv2.cvtColor(img, cv2.COLOR_BGR2YCrCb)
    raise MessageError("value", f"unknown encoding {enc!r}", "encoding")


def gray_to_ycrcb(g: np.ndarray) -> np.ndarray:
    out = np.full(g.shape + (3,), 128, np.uint8)
    out[..., 0] = g
    return out


def to_ycrcb(img: np.ndarray) -> np.ndarray:
    import cv2

    if img.ndim == 2:
        return gray_to_ycrcb(img)
    return cv2.cvtColor(img, cv2.COLOR_BGR2YCrCb)


def _session_frames(path: Path, cam: str | None, background: bool) -> Iterator[np.ndarray]:
    from common.sessions import SessionReader

    r = SessionReader(path)
    frames = [t for t in r.topics_of("frame")]
    if cam is None:
        main = [t for t in frames if not t.endswith("-bg")]
        if len(main) != 1:
            raise InputError(f"session {path}: {len(main)} frame streams {main}; choose one "
                             "with --camera")
        cam = main[0].split("/", 1)[1]
    t_main, t_bg = f"frame/{cam}", f"frame/{cam}-bg"
    if background and t_bg in frames:
        topic = t_bg
    elif t_main in frames:
        topic = t_main
    else:
        raise InputError(f"session {path} has no stream {t_main!r} (frame streams: {frames})")
    for m in r.messages(topic, "frame"):
        yield decode_frame(m)


def open_frames(src: str, *, cam: str | None = None, background: bool = False
                ) -> Iterator[np.ndarray]:
    """Iterator of YCrCb frames (H, W, 3) uint8 of a source string (see module docstring)."""
    kind, _, arg = src.partition(":")
    if not arg:
        raise InputError(f"source {src!r}: expected replay:SESSION, video:PATH or images:GLOB")
    if kind == "replay":
        p = Path(arg)
        if not p.is_dir():
            raise InputError(f"source {src!r}: session {p} is not a directory")
        return _session_frames(p, cam, background)
    if kind in ("video", "images"):
        # the capture node's readers: the same decoding, skipping and error messages
        from capture_node.sources import open_source

        source = open_source(src)

        def gen():
            with source:
                for f in source:
                    yield to_ycrcb(f.color if f.color is not None else f.image)
        return gen()
    raise InputError(f"source {src!r}: unknown kind {kind!r} (replay, video, images)")


def load_ground_truth(src: str) -> np.ndarray | None:
    """True hand tips (F, 3) of a simulated ``replay:`` session, or None."""
    kind, _, arg = src.partition(":")
    if kind != "replay":
        return None
    p = Path(arg) / "ground_truth" / "arm.csv"
    if not p.is_file():
        return None
    with open(p) as f:
        rows = list(csv.DictReader(f))
    return np.array([[float(r["hand_x"]), float(r["hand_y"]), float(r["hand_z"])] for r in rows])


def track(frames, tracker, *, max_frames: int | None = None, progress: bool = False):
    """Run a tracker over frames; returns the list of TrackResult and the seconds spent tracking."""
    results = []
    spent = 0.0
    for i, f in enumerate(frames):
        if max_frames is not None and i >= max_frames:
            break
        if f.shape[:2] != tracker.seg.shape:
            h, w = tracker.seg.shape
            raise InputError(f"frame {i} is {f.shape[1]}x{f.shape[0]}, camera "
                             f"{tracker.cam.id!r} and the background are {w}x{h}")
        t0 = time.perf_counter()
        results.append(tracker.step(f))
        spent += time.perf_counter() - t0
        if progress and i % 100 == 0:
            print(f"track-arm: frame {i} {results[-1].state}", file=sys.stderr, flush=True)
    return results, spent


def write_csv(path, results, rate_hz: float) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_HEADER)
        for r in results:
            w.writerow([r.frame, f"{r.frame / rate_hz:.6f}", *(f"{x:.6f}" for x in r.theta_rad),
                        *(f"{x:.6f}" for x in r.joints_m[3]), r.state])


def score(results, truth_m: np.ndarray, cam) -> dict:
    """Hand-tip and depth errors against ground truth (F, 3), over the frames in both."""
    n = min(len(results), len(truth_m))
    est = np.array([r.joints_m[3] for r in results[:n]])
    err = est - truth_m[:n]
    depth = err @ cam.R[2]  # along the optical axis
    norm = np.linalg.norm(err, axis=1)
    return {"hand_rms_m": float(np.sqrt((norm ** 2).mean())),
            "hand_max_m": float(norm.max()),
            "depth_rms_m": float(np.sqrt((depth ** 2).mean())),
            "hand_err_m": norm}


def plot(path, results, truth_m, rate_hz: float, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([r.frame for r in results]) / rate_hz
    est = np.array([r.joints_m[3] for r in results])
    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    for k, name in enumerate("xyz"):
        ax = axes[k]
        if truth_m is not None:
            n = min(len(truth_m), len(t))
            ax.plot(t[:n], truth_m[:n, k], "k--", lw=1, label="truth")
        ax.plot(t, est[:, k], "C0", lw=1, label="tracked")
        ax.set_ylabel(f"hand {name} (m)")
    axes[0].legend(loc="upper right", fontsize=8)
    st = np.array([{"init": 0, "tracking": 1, "lost": 2}[r.state] for r in results])
    axes[3].plot(t, st, "C3", drawstyle="steps-post")
    axes[3].set_yticks([0, 1, 2], ["init", "tracking", "lost"])
    if truth_m is not None:
        n = min(len(truth_m), len(t))
        ax2 = axes[3].twinx()
        ax2.plot(t[:n], np.linalg.norm(est[:n] - truth_m[:n], axis=1) * 100, "C2", lw=1)
        ax2.set_ylabel("hand error (cm)", color="C2")
    axes[3].set_xlabel("t (s)")
    fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
