"""``lumocap calibrate intrinsics|wand|floor`` (SPEC §2).

Handlers import numpy/OpenCV-heavy modules lazily so that ``register`` stays cheap.
Each writes the calibration file (merged with ``--calibration``), PNG plots next
to it, prints a short summary and returns the JSON summary.
"""
from __future__ import annotations

import math
import sys

from common.errors import InputError


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def register(sub) -> None:
    from common.cli import add_json_option

    p = sub.add_parser("calibrate", help="camera calibration: intrinsics, wand extrinsics, floor",
                       description="Studio calibration (see docs/calibration.md).")
    cs = p.add_subparsers(dest="calib_command", required=True, metavar="STEP")

    q = cs.add_parser("intrinsics", help="intrinsics of one camera from a chessboard or ChArUco board")
    q.add_argument("--source", required=True,
                   help="images:GLOB, video:PATH or v4l2:/dev/videoN")
    q.add_argument("--board", required=True,
                   help="chessboard:COLSxROWS:SQUARE_M (inner corners) or "
                        "charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT (squares)")
    q.add_argument("--camera", required=True, help="camera id ([A-Za-z0-9_-]+)")
    q.add_argument("--out", required=True, help="calibration file to write (merged if it exists)")
    q.add_argument("--model", choices=("full", "thesis"), default="full",
                   help="full = OpenCV k1 k2 p1 p2 k3, fx fy; thesis = one f, c, k1 (default full)")
    q.add_argument("--max-views", type=int, default=60,
                   help="views used at most, spread over the source (60)")
    q.add_argument("--max-frames", type=int, default=600,
                   help="frames read at most from a video or live source (600)")
    add_json_option(q)
    q.set_defaults(func=_intrinsics)

    w = cs.add_parser("wand", help="extrinsics of all cameras from a two-bulb wand recording")
    w.add_argument("--session", required=True, help="session with the dots/<cam> streams")
    w.add_argument("--rod-length", required=True, type=float, metavar="M",
                   help="distance between the bulb centres in metres")
    w.add_argument("--calibration", required=True, help="calibration file with every camera's intrinsics")
    w.add_argument("--out", required=True, help="calibration file to write")
    w.add_argument("--refine-intrinsics", action="store_true",
                   help="also refine f, c and k1 of every camera in the bundle adjustment")
    w.add_argument("--reference", help="camera whose frame is the world (default: the first)")
    w.add_argument("--max-frames", type=int, default=4000,
                   help="wand positions in the bundle adjustment at most (4000; all are used "
                        "for the figures)")
    add_json_option(w)
    w.set_defaults(func=_wand)

    f = cs.add_parser("floor", help="world frame from a three-bulb right-angle triangle on the floor")
    f.add_argument("--session", required=True, help="session with the dots/<cam> streams")
    f.add_argument("--triangle", required=True, metavar="AxB",
                   help="legs in metres: A along +X, B along +Y (differ by >= 0.1 m)")
    f.add_argument("--calibration", required=True, help="calibration file with extrinsics (from wand)")
    f.add_argument("--out", required=True, help="calibration file to write")
    add_json_option(f)
    f.set_defaults(func=_floor)


# ---------------------------------------------------------------------------
def _wand(args) -> dict:
    from common.calibration import Calibration, load_calibration, save_calibration

    from . import report as R
    from . import wand as W

    if not (args.rod_length > 0 and math.isfinite(args.rod_length)):
        raise InputError(f"--rod-length {args.rod_length}: must be a positive length in metres")
    cal = load_calibration(args.calibration)
    ids, frames, sizes = R.read_dots_session(args.session, _say)
    cams = R.cameras_for(ids, sizes, cal, args.calibration)
    ref = 0
    if args.reference is not None:
        if args.reference not in ids:
            raise InputError(f"--reference {args.reference!r}: the session's cameras are {ids}")
        ref = ids.index(args.reference)
    uv = W.wand_observations(frames)
    _say(f"calibrate wand: {len(ids)} cameras {ids}, {uv.shape[1]} frames")
    res = W.calibrate_wand(cams, uv, args.rod_length, refine_intrinsics=args.refine_intrinsics,
                           reference=ref, progress=_say, max_frames=args.max_frames)
    q = res.quality
    for c in res.cameras:
        c.quality = {"method": "wand", **{f"wand_{k}": v for k, v in res.per_camera[c.id].items()},
                     "wand_rod_mean_m": q["rod_mean_m"], "wand_rod_std_m": q["rod_std_m"],
                     "wand_ray_residual_rms_m": q["ray_residual_rms_m"],
                     **{k: v for k, v in cal.camera(c.id).quality.items()
                        if not k.startswith("wand_") and k != "method"}}
    out = cal.merged(Calibration(res.cameras, res.world))
    out.world = res.world
    for c in out.cameras:
        if c.id not in ids:
            res.warnings.append(f"camera {c.id} of {args.calibration} has no dots stream in the "
                                f"session: written without extrinsics")
            c.rvec = c.tvec = None
    save_calibration(out, args.out)
    fig = W.wand_figures(res.cameras, res.uv_px, args.rod_length)
    plots = [str(R.plot_wand_rod(R.plot_path(args.out, "wand_rod"), fig["rod_m"], fig["mid_m"],
                                 args.rod_length, f"wand calibration ({res.world}; axes: "
                                 f"up = mean rod direction)",
                                 R.wand_view_frame(fig["X_m"], res.cameras))),
             str(R.plot_coverage(R.plot_path(args.out, "wand_coverage"), res.cameras,
                                 [res.uv_px[c].reshape(-1, 2) for c in range(len(ids))],
                                 "wand bulbs seen per camera"))]
    print(f"calibrate wand: {len(ids)} cameras, {q['frames_usable']} frames, "
          f"reprojection {q['reprojection_rms_px']:.3f} px rms; rod {q['rod_mean_m'] * 1e3:.2f} ± "
          f"{q['rod_std_m'] * 1e3:.2f} mm (global), ray residual "
          f"{q['ray_residual_rms_m'] * 1e3:.3f} mm rms (local); {q['seconds']:.1f} s -> {args.out}")
    for cid, pc in res.per_camera.items():
        print(f"  {cid}: {pc['wand_frames']} frames, {pc['reprojection_rms_px']:.3f} px, "
              f"coverage {pc['coverage']:.0%}")
    for wmsg in res.warnings:
        print(f"warning: {wmsg}")
    return {"command": "calibrate wand", "out": str(args.out), "world": res.world,
            "cameras": ids, "quality": q, "per_camera": res.per_camera,
            "pairs": res.pairs, "warnings": res.warnings, "plots": plots}


def _floor(args) -> dict:
    from common.calibration import Calibration, load_calibration, save_calibration

    from . import floor as FL
    from . import report as R

    legs = FL.parse_triangle(args.triangle)
    cal = load_calibration(args.calibration)
    ids, frames, sizes = R.read_dots_session(args.session, _say)
    cams = R.cameras_for(ids, sizes, cal, args.calibration, need_extrinsics=True)
    others = [c for c in cal.cameras if c.id not in ids and c.has_extrinsics]
    _say(f"calibrate floor: {len(ids)} cameras {ids}, {len(frames[0])} frames")
    res = FL.calibrate_floor(cams, frames, legs)
    moved = res.cameras + (FL.transform_cameras(others, res.R_f, res.origin_m) if others else [])
    for c in moved:
        c.quality = {**c.quality, **{f"floor_{k}": v for k, v in res.quality.items()
                                     if k != "frames_per_camera"}}
    out = cal.merged(Calibration(moved, "floor"))
    out.world = "floor"
    save_calibration(out, args.out)
    tri = (res.points_m - res.origin_m) @ res.R_f.T
    plots = [str(R.plot_floor(R.plot_path(args.out, "floor"), out.cameras, tri))]
    q = res.quality
    print(f"calibrate floor: legs {q['leg_a_m']:.4f} x {q['leg_b_m']:.4f} m (given "
          f"{legs[0]} x {legs[1]}), corner {q['corner_deg']:.2f}°, ray residual "
          f"{q['ray_residual_rms_m'] * 1e3:.3f} mm -> {args.out}")
    for wmsg in res.warnings:
        print(f"warning: {wmsg}")
    return {"command": "calibrate floor", "out": str(args.out), "world": "floor",
            "cameras": [c.id for c in moved], "quality": q, "warnings": res.warnings,
            "triangle_m": tri, "plots": plots,
            "centres_m": {c.id: c.center_m for c in moved}}


def _intrinsics(args) -> dict:
    from . import intrinsics as I

    return I.run_cli(args, _say)
