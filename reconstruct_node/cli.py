"""``lumocap reconstruct``: offline 3-D reconstruction and labelling of a session (SPEC §2)."""
from __future__ import annotations

import sys
from pathlib import Path

from common.cli import add_json_option
from common.errors import InputError


def register(sub) -> None:
    p = sub.add_parser("reconstruct", help="offline 3-D reconstruction and labelling of a session",
                       description="Segments, correspondence, triangulation and labelling of "
                       "the 18 markers from a session's dots streams; writes C3D, TRC or CSV "
                       "by extension, report PNGs beside it, and accuracy against "
                       "ground_truth/ when the session has one.")
    p.add_argument("--session", required=True, help="session directory")
    p.add_argument("--calibration", required=True, help="calibration TOML (with extrinsics)")
    p.add_argument("--out", required=True, help="output FILE.c3d | FILE.trc | FILE.csv")
    p.add_argument("--start-pose", choices=("auto", "standing", "t-pose"), default=None,
                   help="known start pose for the initial labelling (default: the session's "
                   "[reconstruct] start_pose, else auto)")
    p.add_argument("--no-refine", action="store_true",
                   help="skip the nonlinear refinement after the SVD triangulation")
    p.add_argument("--interpolate", choices=("auto", "on", "off"), default="auto",
                   help="interpolate 2-D tracks to studio time for unsynchronized cameras "
                   "(auto: when frames were assembled by timestamp with non-zero offsets)")
    p.add_argument("--no-report", action="store_true", help="do not write the report PNGs")
    add_json_option(p)
    p.set_defaults(func=run)


def _section(reader):
    from common.config import ReconstructSection, config_from_dict

    st = reader.studio
    if isinstance(st, dict) and "reconstruct" in st:
        try:
            return config_from_dict(st, f"{reader.path}/session.toml [studio]").reconstruct
        except InputError:
            pass
    return ReconstructSection()


def run(args) -> dict:
    import dataclasses

    import numpy as np

    from common.calibration import load_calibration
    from common.markers import MarkerData, read_markers, to_marker_set, write_markers
    from common.sessions import SessionReader

    from .correspond import MatchRules
    from .offline import reconstruct_frames
    from .segments import SegmentRules
    from .session_io import load_dots

    out = Path(args.out)
    if out.suffix.lower() not in (".c3d", ".trc", ".csv"):
        raise InputError(f"--out {out}: expected a .c3d, .trc or .csv file name")
    reader = SessionReader(args.session)
    cal = load_calibration(args.calibration)
    sec = _section(reader)
    data = load_dots(reader, cal, progress=True)
    cams = data["cameras"]
    seg = SegmentRules.from_config(sec)
    match = MatchRules.from_config(sec)
    if args.no_refine:
        match = dataclasses.replace(match, refine=False)
    dt = data["dt_frames"]
    interp = args.interpolate == "on" or (args.interpolate == "auto" and data["sync"] ==
                                          "timestamp" and np.abs(dt).max() > 1e-3)
    start_pose = args.start_pose or sec.start_pose
    rec = reconstruct_frames(cams, data["frames_uv"], seg, match, start_pose=start_pose,
                             dt_frames=dt if interp else None, progress=True)
    T = rec.xyz_m.shape[0]
    # unlabelled points as continuous trajectories, one per thread
    tids = sorted({int(u) for ts in rec.unlabeled_tids for u in ts})
    col = {u: k for k, u in enumerate(tids)}
    unl = [np.full((T, 3), np.nan) for _ in tids]
    for t in range(T):
        for u, p in zip(rec.unlabeled_tids[t], rec.unlabeled[t]):
            unl[col[int(u)]][t] = p
    md = MarkerData(list(rec.labels), rec.xyz_m, data["rate_hz"], data["first_frame"],
                    rec.residual_m, unl or None, meta={"session": str(reader.path)})
    write_markers(out, md)
    # points of the grouping plus the marker-frames the offline gap filling added
    seen_any = sum(int(len(fr.tids)) for fr in rec.frames) + int(rec.counters.get("gaps_filled", 0))
    labelled = int(np.isfinite(rec.xyz_m[..., 0]).sum())
    frames_with = np.isfinite(rec.xyz_m[..., 0]).any(axis=1)
    summary = {
        "session": str(reader.path), "out": str(out), "frames": int(T),
        "cameras": [c.id for c in cams], "sync": data["sync"], "interpolated": bool(interp),
        "dt_frames": [float(x) for x in dt],
        "coverage": float(np.isfinite(rec.xyz_m[..., 0]).mean()) if T else 0.0,
        "coverage_per_marker": {n: float(v) for n, v in
                                zip(rec.labels, np.isfinite(rec.xyz_m[..., 0]).mean(axis=0))},
        "labelled_fraction": labelled / max(seen_any, 1),
        "points": seen_any, "unlabeled_trajectories": len(tids),
        "frames_with_markers": int(frames_with.sum()),
        "median_residual_m": float(np.nanmedian(rec.residual_m)) if labelled else float("nan"),
        "ms_per_frame": rec.timing["ms_per_frame"], "timing": rec.timing,
        "counters": rec.counters, "label_events": len(rec.events),
        "rejected_messages": data["rejected"], "collisions": data["collisions"],
    }
    gt = reader.path / "ground_truth"
    if (gt / "markers.c3d").is_file() and (gt / "calibration.toml").is_file():
        from .evaluate import evaluate

        truth = to_marker_set(read_markers(gt / "markers.c3d"), allow_missing=True)
        tcal = load_calibration(gt / "calibration.toml")
        tcams = [tcal.camera(c.id) for c in cams]
        a = data["first_frame"] - truth.first_frame
        xyz_t = np.full((T, len(rec.labels), 3), np.nan)
        lo, hi = max(a, 0), min(a + T, truth.n_frames)
        if hi > lo:
            xyz_t[lo - a:hi - a] = truth.xyz_m[lo:hi]
        summary["truth"] = evaluate(rec, xyz_t, tcams, data["frames_uv"])
    if not args.no_report:
        from .report import write_report

        summary["report"] = write_report(out, rec, data["rate_hz"], data["first_frame"])
    _print(summary)
    return summary


def _print(s: dict) -> None:
    print(f"reconstruct: {s['frames']} frames, {len(s['cameras'])} cameras ({s['sync']}), "
          f"coverage {s['coverage']:.4f}, labelled {s['labelled_fraction']:.4f}, "
          f"{s['ms_per_frame']:.2f} ms/frame -> {s['out']}")
    tr = s.get("truth")
    if tr:
        print(f"  vs truth: RMS {tr['rms_m'] * 1e3:.3f} mm (noise floor "
              f"{tr['floor_rms_m'] * 1e3:.3f} mm, ratio {tr['rms_over_floor']:.3f}), "
              f"reconstructed {100 * tr['reconstructed_fraction']:.2f} % of "
              f"{tr['seen2']} marker-frames seen by >= 2 cameras, right labels "
              f"{100 * tr['right_label_fraction']:.3f} %, ghosts {tr['ghosts']}")
    sys.stdout.flush()
