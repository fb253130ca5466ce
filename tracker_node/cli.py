"""``lumocap track-arm`` (SPEC §2, §7): offline monocular arm tracking.

``register(sub)`` stays cheap; the handler imports numba/OpenCV modules lazily.
"""
from __future__ import annotations

from pathlib import Path

from common.cli import add_json_option
from common.errors import InputError


def register(sub) -> None:
    p = sub.add_parser("track-arm", help="offline monocular 3-D arm tracking (thesis Part I)")
    p.add_argument("--source", required=True,
                   help="frames with the person: replay:SESSION, video:PATH or images:GLOB")
    p.add_argument("--background", required=True,
                   help="frames of the empty scene (same kinds; replay:SESSION reads "
                        "frame/<cam>-bg when present)")
    p.add_argument("--calibration", required=True, help="calibration TOML with the camera's pose")
    p.add_argument("--camera", default=None, help="camera id (default: the only one)")
    p.add_argument("--arm", required=True, help="ARM.toml (SPEC §4)")
    p.add_argument("--rate", type=float, default=30.0, help="frame rate, Hz (default 30)")
    p.add_argument("--out", required=True, help="output CSV (SPEC §7); a PNG plot is written "
                                                "beside it")
    p.add_argument("--max-frames", type=int, default=None, help="stop after N frames")
    p.add_argument("--background-frames", type=int, default=60,
                   help="most background frames to learn from (default 60)")
    p.add_argument("--q-accel", type=float, default=None,
                   help="process noise, (rad/s^2)^2/Hz per joint")
    p.add_argument("--r-sample", type=float, default=None,
                   help="variance of one silhouette sample")
    p.add_argument("--adaptive", action="store_true",
                   help="velocity-adaptive multi-scale measurements (thesis §4.1)")
    p.add_argument("--refine-shape", action="store_true",
                   help="estimate the upper-arm and forearm lengths online (beyond the thesis)")
    p.add_argument("--init-frame", type=int, action="append", default=[],
                   help="restart from the known pose at this frame (the thesis's keypress); "
                        "repeatable")
    add_json_option(p)
    p.set_defaults(func=cmd_track_arm)


def cmd_track_arm(args) -> dict:
    import itertools

    from common.calibration import load_calibration

    from .arm import load_arm
    from .offline import load_ground_truth, open_frames, plot, score, track, write_csv
    from .segment import BackgroundModel
    from .tracker import ArmTracker, TrackerConfig

    if not args.rate > 0:
        raise InputError(f"--rate must be positive, got {args.rate}")
    arm = load_arm(args.arm)
    cal = load_calibration(args.calibration)
    if args.camera is None:
        if len(cal.cameras) != 1:
            raise InputError(f"{args.calibration}: {len(cal.cameras)} cameras {cal.ids}; choose "
                             "one with --camera")
        cam = cal.cameras[0]
    else:
        try:
            cam = cal.camera(args.camera)
        except KeyError as e:
            raise InputError(f"{args.calibration}: {e.args[0]}") from None
    if not cam.has_extrinsics:
        raise InputError(f"{args.calibration}: camera {cam.id!r} has no rvec/tvec; the tracker "
                         "needs the camera's pose in the arm's world frame")
    src_cam = args.camera
    bg_frames = list(itertools.islice(open_frames(args.background, cam=src_cam, background=True),
                                      args.background_frames))
    if len(bg_frames) < 2:
        raise InputError(f"--background {args.background}: {len(bg_frames)} frame(s); the "
                         "background model needs at least 2 frames of the empty scene")
    for i, f in enumerate(bg_frames):
        if f.shape[:2] != (cam.height, cam.width):
            raise InputError(f"--background frame {i} is {f.shape[1]}x{f.shape[0]}, camera "
                             f"{cam.id!r} is {cam.width}x{cam.height}")
    bg = BackgroundModel.from_frames(bg_frames)
    cfg = TrackerConfig(adaptive=args.adaptive, refine_shape=args.refine_shape)
    if args.q_accel is not None:
        cfg.q_accel = args.q_accel
    if args.r_sample is not None:
        cfg.r_sample = args.r_sample
    try:
        tracker = ArmTracker(arm, cam, bg, args.rate, cfg)
    except ValueError as e:
        raise InputError(str(e)) from None
    frames = open_frames(args.source, cam=src_cam)
    inits = set(args.init_frame)
    if inits:
        frames = _with_inits(frames, tracker, inits)
    results, spent = track(frames, tracker, max_frames=args.max_frames, progress=True)
    if not results:
        raise InputError(f"--source {args.source}: no frames")
    write_csv(args.out, results, args.rate)
    n = len(results)
    states = [r.state for r in results]
    summary = {"frames": n, "tracking_fraction": states.count("tracking") / n,
               "lost_frames": states.count("lost"), "init_frames": states.count("init"),
               "ms_per_frame": spent / n * 1e3, "out": str(args.out), "camera": cam.id,
               "rate_hz": args.rate}
    if args.refine_shape:
        summary["L_upper_m"] = float(results[-1].shape[0])
        summary["L_fore_m"] = float(results[-1].shape[1])
    truth = load_ground_truth(args.source)
    if truth is not None:
        s = score(results, truth, cam)
        summary.update({k: v for k, v in s.items() if k != "hand_err_m"})
    png = Path(args.out).with_suffix(".png")
    plot(png, results, truth, args.rate, title=f"track-arm {args.source}")
    summary["plot"] = str(png)
    msg = (f"track-arm: {n} frames, tracking {summary['tracking_fraction']:.1%}, "
           f"{summary['ms_per_frame']:.2f} ms/frame")
    if truth is not None:
        msg += (f", hand-tip RMS {summary['hand_rms_m'] * 100:.2f} cm, depth RMS "
                f"{summary['depth_rms_m'] * 100:.2f} cm")
    print(msg)
    return summary


def _with_inits(frames, tracker, inits):
    for i, f in enumerate(frames):
        if i in inits:
            tracker.init()
        yield f
