"""Same-run comparison of wand calibrations: ours, the thesis's alternation, OpenCV, aniposelib.

Usage::

    python -m reconstruct_node.calibration.compare [--session S] [--frames N] [--cameras N]
                                                   [--noise PX] [--json FILE]

Without ``--session`` a synthetic recording of the default rig is made
(:mod:`.synthetic`); with one (e.g. ``lumocap simulate --motion builtin:wand``)
its ``ground_truth/calibration.toml`` gives the truth and the intrinsics.
Prints one row per method: rod-length mean/std and ray residual (the thesis's
global and local figures, on the same dots), camera centre and orientation
errors after a rigid alignment on camera 1, and the time taken; the first row
is the noise floor (the same dots triangulated with the TRUE calibration).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def _rows(truth, uv, rod, skip_aniposelib=False, max_frames=None):
    from . import peers as P
    from . import synthetic as S
    from . import wand as W

    intr = S.intrinsics_only(truth)
    rows = []

    def add(name, cams, secs, note=""):
        f = W.wand_figures(cams, uv_ord, rod)
        if name == "truth (noise floor)":
            dc = da = np.zeros(len(cams))
        else:
            dc, da = S.pose_errors(S.align_similarity(cams, truth), truth)
        rows.append({"method": name, "rod_mean_mm": f["rod_mean_m"] * 1e3,
                     "rod_std_mm": f["rod_std_m"] * 1e3,
                     "ray_rms_mm": f["ray_residual_rms_m"] * 1e3,
                     "centre_err_max_mm": float(dc.max() * 1e3),
                     "angle_err_max_deg": float(da.max()), "seconds": secs, "note": note})
        return f

    t = time.perf_counter()
    res = W.calibrate_wand(intr, uv, rod, max_frames=max_frames)
    t_ours = time.perf_counter() - t
    uv_ord = res.uv_px  # consistent end order for every method
    add("truth (noise floor)", truth, 0.0)
    add("lumocap (BA, rod)", res.cameras, t_ours)
    t = time.perf_counter()
    alt = P.thesis_alternation(intr, uv_ord, rod, iterations=10)
    add("thesis alternation x10", alt, time.perf_counter() - t)
    cv_start = None
    for m in ("RANSAC", "USAC_MAGSAC"):
        t = time.perf_counter()
        try:
            cams = P.opencv_route(intr, uv_ord, rod, m)
        except Exception as e:  # a peer failing is a result, not a crash
            rows.append({"method": f"opencv {m}", "note": f"failed: {e}"})
            continue
        add(f"opencv {m}", cams, time.perf_counter() - t)
        if m == "USAC_MAGSAC":
            cv_start = cams
    if not skip_aniposelib and cv_start is not None:
        try:
            import aniposelib  # noqa: F401
        except ImportError:
            rows.append({"method": "aniposelib", "note": "not installed (pip install aniposelib)"})
        else:
            t = time.perf_counter()
            cams = P.aniposelib_route(intr, uv_ord, rod, cv_start)
            add("aniposelib BA (from USAC)", cams, time.perf_counter() - t)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", help="a builtin:wand session with ground_truth/ (default: synthetic)")
    ap.add_argument("--rod-length", type=float, default=1.5)
    ap.add_argument("--frames", type=int, default=3600, help="synthetic frames (3600 = 60 s)")
    ap.add_argument("--cameras", type=int, default=4, help="synthetic cameras (4)")
    ap.add_argument("--ring", action="store_true", help="synthetic cameras on a full ring")
    ap.add_argument("--noise", type=float, default=0.1, help="synthetic dot noise px (0.1)")
    ap.add_argument("--no-aniposelib", action="store_true")
    ap.add_argument("--max-frames", type=int, default=None, help="our BA's frame cap (all)")
    ap.add_argument("--json", help="also write the rows to FILE")
    args = ap.parse_args(argv)

    from common.calibration import load_calibration

    from . import report as R
    from . import synthetic as S
    from . import wand as W

    if args.session:
        from pathlib import Path

        truth_cal = load_calibration(Path(args.session) / "ground_truth" / "calibration.toml")
        ids, frames, sizes = R.read_dots_session(args.session)
        truth = [truth_cal.camera(i) for i in ids]
        uv = W.wand_observations(frames)
        what = f"session {args.session}: {len(ids)} cameras, {uv.shape[1]} frames"
    else:
        truth = S.default_rig(args.cameras, ring=args.ring)
        ends = S.wand_motion(args.frames)
        uv = S.shuffle_ends(S.observe(truth, ends, args.noise))
        what = (f"synthetic: {args.cameras} cameras{' (ring)' if args.ring else ''}, "
                f"{args.frames} frames, {args.noise} px noise")
    rows = _rows(truth, uv, args.rod_length, args.no_aniposelib, args.max_frames)
    print(what)
    print(f"{'method':28s} {'rod mean mm':>12s} {'rod std mm':>11s} {'ray rms mm':>11s} "
          f"{'centre max mm':>14s} {'angle max deg':>14s} {'s':>6s}")
    for r in rows:
        if "rod_mean_mm" not in r:
            print(f"{r['method']:28s} {r['note']}")
            continue
        print(f"{r['method']:28s} {r['rod_mean_mm']:12.4f} {r['rod_std_mm']:11.5f} "
              f"{r['ray_rms_mm']:11.5f} {r['centre_err_max_mm']:14.4f} "
              f"{r['angle_err_max_deg']:14.5f} {r['seconds']:6.1f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"data": what, "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
