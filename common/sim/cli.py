"""``lumocap simulate`` (SPEC §2)."""
from __future__ import annotations

import argparse

from ..errors import InputError


def _offsets_arg(text: str):
    if text == "random":
        return "random"
    try:
        return [float(x) for x in text.replace(" ", ",").split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--offsets-ms {text!r}: expected comma-separated milliseconds or 'random'") from None


def register(sub) -> None:
    from ..cli import add_json_option

    p = sub.add_parser("simulate", help="write a simulated studio session with ground truth",
                       description="Render the simulated studio, run the capture node's detector "
                                   "on every frame and record the dots streams as a session, "
                                   "plus ground_truth/ (markers.c3d, calibration.toml, "
                                   "frames.csv, image_truth.npz). See docs/simulator.md.")
    p.add_argument("--motion", required=True,
                   help="builtin:walk|look|reach|wand|triangle|arm or c3d:PATH")
    p.add_argument("--out", required=True, help="session directory to create")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--cameras", type=int, default=4, help="cameras of the default rig (4)")
    g.add_argument("--calibration", help="calibration file replacing the default rig")
    p.add_argument("--seconds", type=float, default=10.0, help="length (10)")
    p.add_argument("--noise", type=float, default=0.0, metavar="PX",
                   help="std. dev. of an extra spot position noise in pixels, per axis, on top "
                        "of the photometric noise (0)")
    p.add_argument("--drop-rate", type=float, default=0.0, help="probability a frame is lost (0)")
    p.add_argument("--frames", action="store_true", help="also store frame/<cam> gray8 streams")
    p.add_argument("--seed", type=int, default=0, help="random seed (0)")
    p.add_argument("--rate", type=float, default=60.0, help="camera rate in Hz (60)")
    p.add_argument("--offsets-ms", type=_offsets_arg, default=None,
                   help="per-camera time offsets in ms (comma separated, one per camera, or "
                        "'random': uniform within one frame period) — unsynchronized webcams")
    p.add_argument("--stray", type=int, default=0, help="stray bright spots per camera (0)")
    p.add_argument("--blur-ms", type=float, default=0.0,
                   help="exposure time for motion blur in ms (0: none)")
    p.add_argument("--threshold", type=float, default=None,
                   help="detector threshold in DN (default: automatic)")
    p.add_argument("--rod-length", type=float, default=1.5, help="wand rod length in m (1.5)")
    p.add_argument("--triangle", default="1.5x1.0", help="floor triangle legs AxB in m (1.5x1.0)")
    add_json_option(p)
    p.set_defaults(func=run)


def run(args) -> dict:
    import numpy as np

    from .session import simulate

    try:
        tri = tuple(float(x) for x in args.triangle.lower().split("x"))
        if len(tri) != 2 or min(tri) <= 0:
            raise ValueError
    except ValueError:
        raise InputError(f"--triangle {args.triangle!r}: expected AxB in metres, e.g. 1.5x1.0")
    if args.rod_length <= 0:
        raise InputError(f"--rod-length must be positive, got {args.rod_length}")
    offsets = args.offsets_ms
    n_cams = args.cameras
    if args.calibration:
        from ..calibration import load_calibration

        n_cams = len(load_calibration(args.calibration).cameras)
    if offsets == "random":
        rng = np.random.default_rng([args.seed, 7])
        offsets = list(rng.uniform(0.0, 1e3 / args.rate, n_cams))
    summary = simulate(args.motion, args.out, cameras=args.cameras,
                       calibration=args.calibration, seconds=args.seconds, noise_px=args.noise,
                       drop_rate=args.drop_rate, frames=args.frames, rate_hz=args.rate,
                       seed=args.seed, offsets_s=None if offsets is None
                       else [o * 1e-3 for o in offsets], stray=args.stray,
                       exposure_s=args.blur_ms * 1e-3, threshold=args.threshold,
                       rod_m=args.rod_length, triangle_m=tri)
    dots = summary.get("dots", {})
    if "dots" not in summary:  # builtin:arm: frames only
        print(f"lumocap simulate: {summary.get('session', args.out)}: {args.motion}, "
              f"{summary.get('frames', '?')} frames at {summary.get('rate_hz', '?')} Hz, streams "
              f"{', '.join(summary.get('streams', []))}, {summary.get('bytes', 0) / 1e6:.1f} MB, "
              f"{summary.get('wall_s', '?')} s")
        return summary
    print(f"lumocap simulate: {summary.get('session', args.out)}: {args.motion}, "
          f"{summary.get('frames', '?')} frames x {len(summary.get('cameras', [])) or 1} "
          f"camera(s), {sum(dots.values()) if isinstance(dots, dict) else dots} dots, "
          f"{summary.get('bytes', 0) / 1e6:.1f} MB, {summary.get('wall_s', '?')} s")
    return summary
