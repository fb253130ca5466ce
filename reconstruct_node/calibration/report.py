"""Reading calibration recordings from sessions, and the PNG plots of every calibration.

Plots are written next to the output calibration file: ``<stem>.wand_rod.png``
(rod-length error over the volume), ``<stem>.wand_coverage.png`` (where each
camera saw the bulbs), ``<stem>.floor.png`` and ``<stem>.intrinsics_<id>.png``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from common.errors import InputError


# ---------------------------------------------------------------------------
# sessions
# ---------------------------------------------------------------------------
def read_dots_session(path, progress=None):
    """Every camera's dots per aligned studio frame from a session's ``dots/<cam>`` streams.

    Frames are aligned by ``frame - trigger`` when the camera carries a
    trigger (``trigger >= 0``), else by ``t_ns`` rounded to the session rate.

    Returns
    -------
    ids : list of str
        Camera ids (the messages' ``cam`` fields), in stream order.
    frames : list over C of list over F of (K, 2) ndarray or None
        None where the camera has no message for that frame.
    sizes : dict
        id -> (width, height) from the messages.
    """
    from common.sessions import SessionReader

    reader = SessionReader(path)
    topics = reader.topics_of("dots")
    if not topics:
        raise InputError(f"session {path} has no dots/<cam> streams (has {reader.topics})")
    rate = reader.rate_hz
    per_cam: dict[str, dict[int, np.ndarray]] = {}
    sizes: dict[str, tuple[int, int]] = {}
    t_min = None
    raw = []
    for tp in topics:
        for m in reader.messages(tp, expect_kind="dots"):
            raw.append(m)
            if m.get("trigger", -1) < 0:
                t_min = m["t_ns"] if t_min is None else min(t_min, m["t_ns"])
        if progress:
            progress(f"read {tp}: {reader.rejected.get(tp, 0)} rejected messages")
    for m in raw:
        cam = str(m["cam"])
        trig = int(m.get("trigger", -1))
        key = int(m["frame"]) - trig if trig >= 0 else int(round((m["t_ns"] - t_min) * rate / 1e9))
        per_cam.setdefault(cam, {})[key] = np.asarray(m["dots"], float)[:, :2]
        sizes[cam] = (int(m["width"]), int(m["height"]))
    if not per_cam:
        raise InputError(f"session {path}: its dots streams hold no valid messages")
    keys = sorted(set().union(*[set(d) for d in per_cam.values()]))
    index = {k: i for i, k in enumerate(keys)}
    ids = list(per_cam)
    frames = []
    for cid in ids:
        lst = [None] * len(keys)
        for k, d in per_cam[cid].items():
            lst[index[k]] = d
        frames.append(lst)
    return ids, frames, sizes


def cameras_for(ids, sizes, calibration, path_for_msg, need_extrinsics=False):
    """The calibration's cameras in the order of ``ids``; InputError naming what is missing."""
    missing = [i for i in ids if i not in calibration.ids]
    if missing:
        raise InputError(f"{path_for_msg}: no camera {missing} (it has {calibration.ids}); run "
                         f"`lumocap calibrate intrinsics --camera ID` for each camera first")
    cams = []
    for i in ids:
        c = calibration.camera(i)
        if (c.width, c.height) != tuple(sizes[i]):
            raise InputError(f"{path_for_msg}: camera {i!r} is {c.width}x{c.height} but its dots "
                             f"messages are {sizes[i][0]}x{sizes[i][1]}")
        if need_extrinsics and not c.has_extrinsics:
            raise InputError(f"{path_for_msg}: camera {i!r} has no rvec/tvec: run "
                             f"`lumocap calibrate wand` first")
        cams.append(c)
    return cams


# ---------------------------------------------------------------------------
# plots
# ---------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_path(out: Path, suffix: str) -> Path:
    out = Path(out)
    return out.with_name(f"{out.stem}.{suffix}.png")


def plot_wand_rod(path: Path, rod_m: np.ndarray, mid_m: np.ndarray, rod_length_m: float,
                  title: str = "", frame: np.ndarray | None = None) -> Path:
    """Rod-length error (mm) over the volume: two views of the wand midpoints, and a histogram.

    ``frame`` (3, 3), rows = plot axes, e.g. from :func:`wand_view_frame` when
    the calibration is still in a camera's frame.
    """
    plt = _plt()
    ok = np.isfinite(rod_m) & np.isfinite(mid_m).all(1)
    err = (rod_m[ok] - rod_length_m) * 1e3
    mid = mid_m[ok]
    labels = "xyz"
    if frame is not None:  # (3, 3) rows = axes to plot along (e.g. horizontal, horizontal, up)
        mid = (mid - mid.mean(0)) @ np.asarray(frame).T
        labels = ("a", "b", "up")
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
    lim = max(np.percentile(np.abs(err), 99), 1e-3) if err.size else 1.0
    for a, (i, j) in zip(ax[:2], [(0, 1), (0, 2)]):
        name = f"{labels[i]}-{labels[j]}"
        sc = a.scatter(mid[:, i], mid[:, j], c=err, s=3, cmap="coolwarm", vmin=-lim, vmax=lim)
        a.set_xlabel(labels[i] + " (m)")
        a.set_ylabel(labels[j] + " (m)")
        a.set_aspect("equal", adjustable="datalim")
        a.set_title(f"rod-length error over the volume ({name})")
    fig.colorbar(sc, ax=ax[:2], label="rod length − given (mm)")
    ax[2].hist(err, bins=60, color="0.4")
    ax[2].set_xlabel("rod length − given (mm)")
    ax[2].set_title(f"mean {err.mean():+.3f} mm, std {err.std():.3f} mm" if err.size else "no data")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def wand_view_frame(X_m: np.ndarray, cameras) -> np.ndarray:
    """Axes (3, 3) for plotting wand data in a camera frame: up = the mean rod direction
    (signed towards the cameras), a/b = the principal horizontal spread."""
    X = np.asarray(X_m, float)
    ok = np.isfinite(X).all(axis=(1, 2))
    d = X[ok, 1] - X[ok, 0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    w, V = np.linalg.eigh(d.T @ d)
    up = V[:, -1]
    mid = X[ok].mean(1)
    if (np.mean([c.center_m for c in cameras], axis=0) - mid.mean(0)) @ up < 0:
        up = -up
    h = mid - mid.mean(0)
    h = h - np.outer(h @ up, up)
    w, V = np.linalg.eigh(h.T @ h)
    a = V[:, -1]
    b = np.cross(up, a)
    return np.stack([a, b, up])


def plot_coverage(path: Path, cameras, uv_per_cam: list[np.ndarray], title: str) -> Path:
    """Where in each camera's image points were seen (one panel per camera)."""
    plt = _plt()
    n = len(cameras)
    cols = min(n, 4)
    rows = (n + cols - 1) // cols
    fig, axs = plt.subplots(rows, cols, figsize=(4 * cols, 3.3 * rows), squeeze=False)
    for a in axs.ravel():
        a.set_visible(False)
    for a, cam, uv in zip(axs.ravel(), cameras, uv_per_cam):
        a.set_visible(True)
        uv = np.asarray(uv, float).reshape(-1, 2)
        uv = uv[np.isfinite(uv).all(1)]
        a.plot(uv[:, 0], uv[:, 1], ",", color="tab:blue", alpha=0.5)
        a.set_xlim(-0.5, cam.width - 0.5)
        a.set_ylim(cam.height - 0.5, -0.5)
        a.set_aspect("equal")
        a.set_title(f"{cam.id}: {len(uv)} points")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_floor(path: Path, cameras, points_m: np.ndarray) -> Path:
    """Top view of the floor frame: camera centres and viewing directions, the triangle."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 6))
    P = np.asarray(points_m)
    ax.plot(P[[0, 1, 2, 0], 0], P[[0, 1, 2, 0], 1], "-o", color="tab:orange", label="triangle")
    for c in cameras:
        o = c.center_m
        d = c.R[2]
        ax.plot(o[0], o[1], "s", color="tab:blue")
        ax.arrow(o[0], o[1], d[0], d[1], head_width=0.1, color="tab:blue")
        ax.annotate(f"{c.id} (z {o[2]:.2f} m)", (o[0], o[1]), textcoords="offset points",
                    xytext=(5, 5))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("X (m)")
    ax.set_ylabel("Y (m)")
    ax.set_title("floor frame: cameras and triangle (top view)")
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
