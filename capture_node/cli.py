"""``lumocap detect``: the capture pipeline offline, as fast as it can (SPEC §2).

    lumocap detect --source SRC --camera ID --out SESSION [--config studio.toml]
                   [--threshold DN] [--mask PNG] [--estimator NAME] [--json FILE]

Writes ``SESSION/dots.<ID>.msgpack`` (session created with its ``session.toml`` if missing; an
existing stream is continued, its ``seq`` going on).
"""
from __future__ import annotations

import re
import sys
import time
from pathlib import Path

from common.cli import add_json_option
from common.errors import InputError

CAMERA_ID_RE = re.compile(r"^[A-Za-z0-9_-]+$")


def register(sub) -> None:
    p = sub.add_parser("detect", help="run the capture node's dot detection offline",
                       description=__doc__.splitlines()[0])
    p.add_argument("--source", required=True, help="v4l2:/dev/videoN (ioctl backend), "
                   "v4l2cv:/dev/videoN (OpenCV backend), video:PATH, images:GLOB, "
                   "sim:SPEC or replay:SESSION")
    p.add_argument("--camera", required=True, help="camera id ([A-Za-z0-9_-]+)")
    p.add_argument("--out", required=True, help="session directory")
    p.add_argument("--config", help="studio TOML (threshold, estimator, mask, size, rate)")
    p.add_argument("--threshold", type=float, help="DN above background (0 = automatic)")
    p.add_argument("--mask", help="region-of-interest PNG (0 = ignore)")
    p.add_argument("--estimator", help="paraboloid, logparabola, gauss2d, gauss, precise")
    p.add_argument("--max-dots", type=int, help="cap on dots per frame")
    p.add_argument("--frames", choices=("off", "gray8", "ycrcb8", "jpeg"),
                   help="also store frame/<cam> (default off)")
    add_json_option(p)
    p.set_defaults(func=run_detect)


def load_mask(path: str, width: int | None, height: int | None):
    import cv2

    m = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise InputError(f"mask {path}: cannot read it as an image")
    if width is not None and m.shape != (height, width):
        raise InputError(f"mask {path}: {m.shape[1]}x{m.shape[0]}, frames are {width}x{height}")
    return m


def run_detect(args) -> dict:
    from common.config import load_config
    from common.sessions import SessionReader, SessionWriter, stream_filename

    from .pipeline import after_publish, make_state, step
    from .sources import open_source

    if not CAMERA_ID_RE.match(args.camera):
        raise InputError(f"--camera {args.camera!r} must match [A-Za-z0-9_-]+")
    cfg = cam = None
    if args.config:
        cfg = load_config(args.config)
        cam = next((c for c in cfg.cameras if c.id == args.camera), None)
    rate = cam.fps if cam is not None else (cfg.studio.rate_hz if cfg is not None else 60.0)
    src = open_source(args.source, width=cam.width if cam else 640,
                      height=cam.height if cam else 480, fps=rate, rate_hz=rate,
                      camera=args.camera)
    threshold = args.threshold if args.threshold is not None else (cam.threshold if cam else 0.0)
    estimator = args.estimator or (cam.estimator if cam else "gauss")
    max_dots = args.max_dots or (cam.max_dots if cam else 256)
    mask_path = args.mask or (cam.mask if cam and cam.mask else None)
    if mask_path and not args.mask and not Path(mask_path).is_absolute():
        mask_path = str(Path(args.config).resolve().parent / mask_path)
    frames_mode = args.frames or "off"
    topic = f"dots/{args.camera}"
    # continue an existing stream
    seq0 = 0
    frame0 = t0_ns = 0
    try:
        reader = SessionReader(args.out)
        if topic in reader.topics:
            last = reader.last_message(topic)
            if last is not None:
                seq0 = int(last["seq"]) + 1
                if not src.live:  # offline frames continue the stream's counter and clock
                    frame0 = int(last["frame"]) + 1
                    t0_ns = int(last["t_ns"]) + int(round(1e9 / rate))
    except (InputError, FileNotFoundError, OSError):
        pass
    writer = SessionWriter(args.out, rate_hz=rate,
                           studio=cfg.to_dict() if cfg is not None else None)
    writer.add_stream(topic)
    state = None
    t0 = time.perf_counter()
    t_det = 0.0
    try:
        for frame in src:
            if state is None:
                h, w = frame.image.shape[:2] if frame.image.ndim >= 2 else (0, 0)
                if src.width and src.height:
                    w, h = src.width, src.height
                if cam is not None and (w, h) != (cam.width, cam.height) and w:
                    print(f"lumocap detect: note: source frames are {w}x{h}, config says "
                          f"{cam.width}x{cam.height}; using the source's size", file=sys.stderr)
                if not w or not h or w < 3 or h < 3:
                    raise InputError(f"{args.source}: first frame has no usable size")
                mask = load_mask(mask_path, w, h) if mask_path else None
                state = make_state(args.camera, w, h, threshold=threshold, estimator=estimator,
                                   mask=mask, max_dots=max_dots, frames=frames_mode, seq=seq0,
                                   src=f"detect-{args.camera}")
            frame.index += frame0
            frame.t_ns += t0_ns
            t1 = time.perf_counter()
            state, msgs = step(state, frame)
            if msgs:
                after_publish(state, frame)  # as the node does (after its send): the same dots
            if state.n_frames > 1:  # the first call loads the compiled kernels
                t_det += time.perf_counter() - t1
            for tp, payload in msgs:
                writer.write(tp, payload)
            if state.n_frames % 500 == 0 and state.n_frames:
                print(f"detect {args.camera}: {state.n_frames} frames", file=sys.stderr,
                      flush=True)
    finally:
        writer.close()
        src.close()
    if state is None:
        raise InputError(f"{args.source}: no readable frame")
    if state.pending_dropped:
        print(f"lumocap detect: {state.pending_dropped} unreadable frame(s) at the end of the "
              "source (no message follows them)", file=sys.stderr)
    wall = time.perf_counter() - t0
    summary = {
        "camera": args.camera, "source": args.source, "session": str(args.out),
        "stream": stream_filename(topic), "frames": state.n_frames,
        "dots": state.n_dots, "dots_per_frame": state.n_dots / max(state.n_frames, 1),
        "seq_first": seq0, "seq_last": state.seq - 1,
        "dropped": state.dropped_total + state.bad_frames, "bad_frames": state.bad_frames,
        "overflow": state.overflow_total, "blobs_rejected": state.blobs_rejected_total,
        "threshold": state.detector.threshold_level, "estimator": estimator,
        "ms_per_frame": t_det / max(state.n_frames - 1, 1) * 1e3,
        "wall_s": wall, "last_error": state.last_error or src.last_error,
    }
    print(f"detect {args.camera}: {summary['frames']} frames, {summary['dots']} dots "
          f"({summary['dots_per_frame']:.1f}/frame), dropped {summary['dropped']}, "
          f"overflow {summary['overflow']}, {summary['ms_per_frame']:.3f} ms/frame "
          f"-> {args.out}/{summary['stream']}")
    return summary


def main(argv=None) -> int:
    from common.cli import main as lumocap_main

    return lumocap_main(["detect", *(argv if argv is not None else sys.argv[1:])])


if __name__ == "__main__":
    sys.exit(main())
