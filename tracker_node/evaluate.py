"""Accuracy of the arm tracker on the ``builtin:arm`` sequences (issue 6 targets).

``python -m tracker_node.evaluate [--seconds S] [--width W] [--out DIR] [--img DIR]``
renders each trajectory as a session, tracks it exactly as ``lumocap
track-arm`` does (:func:`tracker_node.offline.track`) and prints, per
sequence: tracking fraction, hand-tip RMS, depth RMS (along the optical
axis), maximum error, ms per frame, and

* ``repeatability_m`` (reach): the largest per-axis standard deviation of the
  tracked hand tip over the revisits of the same target (mean of the hold
  frames of each visit);
* ``recovery_s`` (occlusion): time from the end of the occlusion to the first
  of 5 consecutive ``tracking`` frames within 5 cm of the truth;
* ``lost_frames`` (wave, cross): frames reported ``lost``.

It also runs the velocity-adaptive multi-scale option on the wave and
writes one PNG plot per sequence to ``--img`` (docs/img by default).
"""
from __future__ import annotations

import argparse
import csv
import itertools
import json
import sys
from pathlib import Path

import numpy as np

from .arm import load_arm
from .armsim import HOLD_S, write_arm_session
from .offline import open_frames, plot, score, track
from .segment import BackgroundModel
from .tracker import ArmTracker, TrackerConfig


def _truth(session: Path):
    rows = list(csv.DictReader(open(session / "ground_truth" / "arm.csv")))
    hand = np.array([[float(r[k]) for k in ("hand_x", "hand_y", "hand_z")] for r in rows])
    occ = np.array([int(r["occluded"]) for r in rows])
    return hand, occ


def run_sequence(session: Path, cfg: TrackerConfig | None = None, length_error_m: float = 0.0):
    from common.calibration import load_calibration
    from common.sessions import SessionReader

    cam = load_calibration(session / "ground_truth" / "calibration.toml").cameras[0]
    arm = load_arm(session / "arm.toml")
    if length_error_m:  # the supplied model's upper-arm and forearm lengths are off
        arm = arm.with_shape(arm.shape + [length_error_m, length_error_m, 0, 0, 0, 0, 0])
    bg = BackgroundModel.from_frames(list(itertools.islice(
        open_frames(f"replay:{session}", background=True), 60)))
    rate = SessionReader(session).rate_hz
    tr = ArmTracker(arm, cam, bg, rate, cfg)
    results, spent = track(open_frames(f"replay:{session}"), tr)
    return results, spent, cam, rate


def evaluate(traj: str, seconds: float, width: int, height: int, out: Path, img: Path | None,
             cfg: TrackerConfig | None = None, tag: str = "", rate_hz: float = 30.0,
             loose: float = 0.0, length_error_m: float = 0.0) -> dict:
    session = out / f"{traj}-{width}-{rate_hz:g}{f'-loose{float(loose):g}' if loose else ''}"
    if not (session / "ground_truth" / "arm.csv").exists():
        write_arm_session(session, seconds=seconds, trajectory=traj, width=width, height=height,
                          rate_hz=rate_hz, loose=loose, rng=7)
    results, spent, cam, rate = run_sequence(session, cfg, length_error_m)
    hand, occ = _truth(session)
    s = score(results, hand, cam)
    states = [r.state for r in results]
    row = {"sequence": traj + tag, "size": f"{width}x{height}", "frames": len(results),
           "tracking_fraction": states.count("tracking") / len(states),
           "lost_frames": states.count("lost"),
           "hand_rms_m": s["hand_rms_m"], "depth_rms_m": s["depth_rms_m"],
           "hand_max_m": s["hand_max_m"], "ms_per_frame": spent / len(results) * 1e3}
    if results[-1].shape is not None and (cfg is not None and cfg.refine_shape):
        row["L_upper_m"], row["L_fore_m"] = float(results[-1].shape[0]), float(results[-1].shape[1])
    est = np.array([r.joints_m[3] for r in results])
    t = np.arange(len(results)) / rate
    if traj == "reach":
        # revisits of the same target: hand-tip targets repeat; group the hold frames
        # (truth speed ~0) by the target they hold at
        v = np.linalg.norm(np.gradient(hand, axis=0), axis=1) * 30
        hold = (v < 0.005) & (t > HOLD_S + 0.5)
        groups: dict[tuple, list[list[int]]] = {}
        prev = -2
        for i in np.flatnonzero(hold):
            key = tuple(np.round(hand[i], 2))
            runs = groups.setdefault(key, [])
            if i != prev + 1 or not runs:
                runs.append([])
            runs[-1].append(i)
            prev = i
        sds = []
        for key, runs in groups.items():
            if len(runs) >= 2:
                means = np.array([est[r].mean(axis=0) for r in runs])
                sds.append(means.std(axis=0, ddof=1).max())
        row["repeatability_m"] = float(max(sds)) if sds else float("nan")
        row["revisited_targets"] = len(sds)
    if traj == "occlusion" and occ.any():
        t_end = t[np.flatnonzero(occ)[-1]] + 1 / rate
        row["occlusion_s"] = float(occ.sum() / rate)
        err = s["hand_err_m"]
        ok = [(st == "tracking" and e < 0.05) for st, e in zip(states, err)]
        rec = float("nan")
        for i in range(np.flatnonzero(occ)[-1] + 1, len(ok) - 4):
            if all(ok[i:i + 5]):
                rec = float(t[i] - t_end)
                break
        row["recovery_s"] = rec
    if img is not None:
        plot(img / f"tracker_{traj}{tag}.png", results, hand, rate,
             title=f"{traj}{tag} {width}x{height}: hand RMS {row['hand_rms_m'] * 100:.1f} cm, "
                   f"depth RMS {row['depth_rms_m'] * 100:.1f} cm")
    return row


def figure_frames(session: Path, path: Path, frames=(0, 60, 120, 170)) -> None:
    """Frames of a session with the tracked contour (red) and the silhouette (thesis Fig. 3.3)."""
    import cv2

    from .arm import arm_contour

    results, _, cam, rate = run_sequence(session)
    arm = load_arm(session / "arm.toml")
    tiles = []
    for i, img in enumerate(open_frames(f"replay:{session}")):
        if i not in frames or i >= len(results):
            continue
        bgr = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_YCrCb2BGR)
        c = arm_contour(arm, cam, results[i].theta_rad)
        for b in range(5):
            p0, p1 = c.ends_px[b]
            cv2.line(bgr, (int(p0[0]), int(p0[1])), (int(p1[0]), int(p1[1])), (0, 0, 255), 2)
        for q in c.joints_px:
            cv2.drawMarker(bgr, (int(q[0]), int(q[1])), (0, 255, 255), cv2.MARKER_CROSS, 10, 2)
        cv2.putText(bgr, f"frame {i} {results[i].state}", (10, 25), cv2.FONT_HERSHEY_SIMPLEX,
                    0.7, (255, 255, 255), 2)
        tiles.append(bgr[: int(cam.height * 0.9), int(cam.width * 0.15): int(cam.width * 0.75)])
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.hstack(tiles))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tracker_node.evaluate")
    p.add_argument("--seconds", type=float, default=12.0)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--out", default="/tmp/lumocap-arm-eval")
    p.add_argument("--img", default=str(Path(__file__).resolve().parents[1] / "docs" / "img"))
    p.add_argument("--sequences", default="rectangle,reach,wave,cross,occlusion")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    out = Path(args.out)
    img = Path(args.img) if args.img else None
    w, h = args.width, args.width * 3 // 4
    rows = []
    for traj in args.sequences.split(","):
        secs = args.seconds if traj in ("rectangle", "reach", "wave") else min(args.seconds, 6.0)
        print(f"evaluate: {traj} ({secs} s, {w}x{h})", file=sys.stderr, flush=True)
        rows.append(evaluate(traj, secs, w, h, out, img))
        if traj == "rectangle":
            rows.append(evaluate(traj, secs, w, h, out, img, tag="-loose", loose=1.0))
            rows.append(evaluate(traj, secs, w, h, out, img, tag="-loose0.5", loose=0.5))
        if traj == "rectangle":
            # the thesis's every-10th-frame run (3 Hz): Q must be set for the rate (the
            # default q_accel is tuned for 30 Hz and a 1.5 Hz wave)
            rows.append(evaluate(traj, 2 * secs, w, h, out, img, TrackerConfig(q_accel=1.0),
                                 tag="-3Hz", rate_hz=3.0))
        if traj in ("rectangle", "reach"):
            # beyond the thesis: the supplied lengths 2 cm too long, without and with the
            # online refinement of the upper-arm and forearm lengths
            rows.append(evaluate(traj, secs, w, h, out, img, tag="-L+2cm", length_error_m=0.02))
            rows.append(evaluate(traj, secs, w, h, out, img, TrackerConfig(refine_shape=True),
                                 tag="-L+2cm-refined", length_error_m=0.02))
        if traj == "wave":
            # fast motion relative to the frame rate: the same wave seen at 15 Hz, with
            # and without the velocity-adaptive multi-scale measurements (thesis §4.1)
            rows.append(evaluate(traj, secs, w, h, out, img, tag="-15Hz", rate_hz=15.0))
            rows.append(evaluate(traj, secs, w, h, out, img, TrackerConfig(adaptive=True),
                                 tag="-15Hz-adaptive", rate_hz=15.0))
            rows.append(evaluate(traj, secs, w, h, out, img, TrackerConfig(robust_c=0.0),
                                 tag="-thesis-weights"))
        print(json.dumps(rows[-1]), flush=True)
    if img is not None and "cross" in args.sequences:
        figure_frames(out / f"cross-{w}-30", img / "tracker_frames.png", (0, 45, 60, 75))
    keys = ["sequence", "size", "frames", "tracking_fraction", "lost_frames", "hand_rms_m",
            "depth_rms_m", "hand_max_m", "ms_per_frame", "repeatability_m", "recovery_s"]
    print("  ".join(keys))
    for r in rows:
        print("  ".join(f"{r[k]:.4g}" if isinstance(r.get(k), float) else str(r.get(k, "-"))
                        for k in keys))
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
