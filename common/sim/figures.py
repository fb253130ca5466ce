"""Pictures of the simulated studio for docs/simulator.md.

    python -m common.sim.figures walk3d docs/img/sim_walk_3d.png [--seconds 12 --seed 0]
    python -m common.sim.figures frame SESSION CAM INDEX docs/img/sim_frame.png

``walk3d``: the 3-D ground truth of ``builtin:walk`` — stick figures at a few
instants, the foot (toe and ankle) trajectories and the pelvis path, with the
cameras of the default rig.  ``frame``: one stored camera frame of a session
simulated with ``--frames``, contrast-stretched (gamma) so that the dots and
the background noise show, with the true bulb positions circled.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

#: stick-figure edges between the 18 markers
BONES = (("FHEAD", "LHEAD"), ("FHEAD", "RHEAD"), ("LHEAD", "NECK"), ("RHEAD", "NECK"),
         ("NECK", "LSHO"), ("NECK", "RSHO"), ("LSHO", "LELB"), ("LELB", "LWRI"),
         ("RSHO", "RELB"), ("RELB", "RWRI"), ("LSHO", "LHIP"), ("RSHO", "RHIP"),
         ("LHIP", "RHIP"), ("LHIP", "LKNE"), ("LKNE", "LANK"), ("LANK", "LTOE"),
         ("RHIP", "RKNE"), ("RKNE", "RANK"), ("RANK", "RTOE"))


def walk_3d_png(path, seconds: float = 12.0, seed: int = 0, n_figures: int = 7) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..conventions import MARKER_INDEX as I
    from .actors import make_actor
    from .rig import default_rig

    rng = np.random.default_rng(seed)
    actor_rng, _ = rng.spawn(2)  # the same stream simulate() gives the actor
    a = make_actor("builtin:walk", seconds, 60.0, actor_rng)
    X = a.xyz_m
    fig = plt.figure(figsize=(14, 7.5))
    ax = fig.add_subplot(1, 3, (1, 2), projection="3d")
    ts = np.linspace(0, a.n_frames - 1, n_figures).astype(int)
    cmap = plt.get_cmap("viridis")
    for j, k in enumerate(ts):
        col = cmap(j / max(n_figures - 1, 1))
        for m0, m1 in BONES:
            p, q = X[k, I[m0]], X[k, I[m1]]
            ax.plot([p[0], q[0]], [p[1], q[1]], [p[2], q[2]], color=col, lw=1.5)
        ax.scatter(X[k, :, 0], X[k, :, 1], X[k, :, 2], color=col, s=6)
        ax.text(X[k, I["FHEAD"], 0], X[k, I["FHEAD"], 1], X[k, I["FHEAD"], 2] + 0.12,
                f"{k / 60:.1f} s", fontsize=7, color=col)
    for m, c in (("LTOE", "tab:blue"), ("RTOE", "tab:red"), ("LANK", "tab:cyan"),
                 ("RANK", "tab:orange")):
        ax.plot(X[:, I[m], 0], X[:, I[m], 1], X[:, I[m], 2], color=c, lw=0.6, label=m)
    pel = 0.5 * (X[:, I["LHIP"]] + X[:, I["RHIP"]])
    ax.plot(pel[:, 0], pel[:, 1], 0 * pel[:, 2], "k--", lw=0.6, label="pelvis path (floor)")
    ax.plot([-1.5, 1.5, 1.5, -1.5, -1.5], [-2.5, -2.5, 2.5, 2.5, -2.5], [0] * 5, color="gray",
            lw=0.8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_xlim(-1.6, 1.6)
    ax.set_ylim(-2.6, 2.6)
    ax.set_zlim(0, 1.9)
    ax.set_box_aspect((3.2, 5.2, 1.9))
    ax.view_init(elev=18, azim=-150)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"builtin:walk ground truth (seed {seed}, {seconds:g} s, {a.meta['steps']} "
                 f"steps, {a.meta['distance_m']:.1f} m)", fontsize=10)
    # top view: footprints (where the toes rest), pelvis path and the rig
    ax2 = fig.add_subplot(1, 3, 3)
    for m, c in (("LTOE", "tab:blue"), ("RTOE", "tab:red")):
        z = X[:, I[m], 2]
        rest = z < z.min() + 0.005
        ax2.plot(X[:, I[m], 0], X[:, I[m], 1], color=c, lw=0.5)
        ax2.plot(X[rest, I[m], 0], X[rest, I[m], 1], ".", color=c, ms=3, label=f"{m} planted")
    ax2.plot(pel[:, 0], pel[:, 1], "k--", lw=0.7, label="pelvis")
    for cam in default_rig(4).cameras:
        c = cam.center_m
        d = cam.R[2]
        ax2.plot([c[0]], [c[1]], "ks", ms=5)
        ax2.annotate("", xy=(c[0] + 0.8 * d[0], c[1] + 0.8 * d[1]), xytext=(c[0], c[1]),
                     arrowprops={"arrowstyle": "->", "lw": 0.8})
        ax2.text(c[0] + 0.1, c[1] + 0.2, cam.id, fontsize=8)
    ax2.plot([-1.5, 1.5, 1.5, -1.5, -1.5], [-2.5, -2.5, 2.5, 2.5, -2.5], color="gray", lw=0.8)
    ax2.set_aspect("equal")
    ax2.set_xlabel("x (m)")
    ax2.set_ylabel("y (m)")
    ax2.set_title("top view: footfalls, pelvis path, default 4-camera rig", fontsize=10)
    ax2.legend(loc="lower left", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return {"path": str(path), "steps": a.meta["steps"], "distance_m": a.meta["distance_m"]}


def frame_png(session, cam: str, index: int, path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..sessions import SessionReader

    rd = SessionReader(session)
    img = None
    for m in rd.messages(f"frame/{cam}", "frame"):
        if m["frame"] >= index:
            img = np.frombuffer(m["data"], np.uint8).reshape(m["height"], m["width"])
            index = m["frame"]
            break
    if img is None:
        raise SystemExit(f"no frame {index} of {cam} in {session}")
    dots = None
    for m in rd.messages(f"dots/{cam}", "dots"):
        if m["frame"] == index:
            dots = np.asarray(m["dots"])
            break
    truth = np.load(f"{session}/ground_truth/image_truth.npz")
    ci = list(truth["cams"]).index(cam)
    uv = truth["uv_px"][ci, index]
    state = truth["state"][ci, index]
    stretched = 255.0 * (img.astype(float) / 255.0) ** 0.35
    h, w = img.shape
    fig, (ax, axz) = plt.subplots(1, 2, figsize=(2 * w / 80, h / 80 + 0.6), dpi=80)
    ax.imshow(stretched, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
    ok = np.isfinite(uv[:, 0])
    # zoom on the actor, raw values (no stretch): the spots as the detector sees them
    if ok.any():
        x0, y0 = np.floor(np.nanmin(uv[ok], axis=0) - 25).astype(int)
        x1, y1 = np.ceil(np.nanmax(uv[ok], axis=0) + 25).astype(int)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        axz.imshow(img[y0:y1, x0:x1], cmap="magma", vmin=0, vmax=255, interpolation="nearest",
                   extent=(x0 - 0.5, x1 - 0.5, y1 - 0.5, y0 - 0.5))
        axz.scatter(uv[ok, 0], uv[ok, 1], s=160, facecolors="none", edgecolors="cyan", lw=0.6)
        axz.set_title(f"zoom, raw DN (peak {int(img[y0:y1, x0:x1].max())} DN, background "
                      f"{np.median(img):.0f} DN)", fontsize=9)
        ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, color="cyan", lw=0.6))
    axz.set_axis_off()
    ax.scatter(uv[ok, 0], uv[ok, 1], s=90, facecolors="none", edgecolors="tab:green", lw=0.8,
               label="true bulb (visible)")
    if dots is not None and len(dots):
        ax.scatter(dots[:, 0], dots[:, 1], marker="+", s=30, color="tab:red", lw=0.8,
                   label=f"detected ({len(dots)})")
    ax.set_title(f"{cam} frame {index}: {int(ok.sum())} bulbs visible, {int((state == 2).sum())} "
                 "occluded (gamma 0.35 stretch)", fontsize=9)
    ax.legend(loc="lower right", fontsize=7)
    ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return {"path": str(path), "frame": int(index), "visible": int(ok.sum())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m common.sim.figures")
    sub = p.add_subparsers(dest="what", required=True)
    w = sub.add_parser("walk3d")
    w.add_argument("out")
    w.add_argument("--seconds", type=float, default=12.0)
    w.add_argument("--seed", type=int, default=0)
    f = sub.add_parser("frame")
    f.add_argument("session")
    f.add_argument("cam")
    f.add_argument("index", type=int)
    f.add_argument("out")
    a = p.parse_args(argv)
    if a.what == "walk3d":
        print(walk_3d_png(a.out, a.seconds, a.seed))
    else:
        print(frame_png(a.session, a.cam, a.index, a.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
