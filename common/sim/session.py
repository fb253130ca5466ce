"""``simulate``: a session as the studio would record it, plus ``ground_truth/`` (SPEC §4).

For every camera and frame the actor is rendered (:mod:`~common.sim.render`),
the capture node's own detector (:class:`capture_node.detect.Detector`) finds
the dots, and the ``dots`` message it would publish is recorded in
``dots.<cam>.msgpack``.  Timing: camera ``c``'s frame ``k`` is exposed at
``t0 + k / rate_hz + offset_c`` (``t_ns``, CLOCK_REALTIME ns) and shows the
scene at that instant; the recorder's ``t_recv_ns`` is ``t_ns`` plus a
detection-and-network latency of 2 ms + Exp(0.5 ms).  ``frame`` is the camera's
counter (``k``); a frame lost with probability ``drop_rate`` yields no message
and is counted in the next message's ``dropped``.  Synchronized cameras (no
offsets) carry ``trigger = 0`` (the trigger fired at their frame 0); cameras
with time offsets (unsynchronized webcams) carry ``trigger = -1``.

``ground_truth/`` holds

* ``markers.c3d`` — true bulb positions at the studio frame times ``k / rate``
  (the 18 markers of SPEC §6 for body motions; ``WAND_A`` (top), ``WAND_B`` for
  the wand; ``TRI_O``, ``TRI_X``, ``TRI_Y`` for the triangle), residual 0;
* ``calibration.toml`` — the true rig;
* ``frames.csv`` — per camera and frame: ``cam, index, frame, t_ns, dropped,
  offset_ns, visible, occluded, dots``;
* ``image_truth.npz`` — ``uv_px`` (C, T, M, 2) float32 true distorted pixel
  positions of the drawn bulbs (NaN otherwise), ``state`` (C, T, M) int8
  (0 visible, 1 outside/behind, 2 occluded, 3 absent, 4 frame dropped),
  ``cams``, ``labels``.
"""
from __future__ import annotations

import csv
import math
import sys
import time
from pathlib import Path

import numpy as np

from ..calibration import Calibration, load_calibration, save_calibration
from ..errors import InputError
from ..messages import encode, topic
from .actors import make_actor, parse_motion
from .render import Renderer
from .rig import default_rig

DROPPED = 4
LATENCY_NS = 2_000_000
LATENCY_JITTER_NS = 500_000


def _rig(cameras, calibration) -> Calibration:
    if calibration is not None:
        cal = load_calibration(calibration)
        bad = [c.id for c in cal.cameras if not c.has_extrinsics]
        if bad:
            raise InputError(f"calibration {calibration}: camera(s) {bad} have no rvec/tvec; the "
                             "simulator needs a full calibration")
        if not cal.cameras:
            raise InputError(f"calibration {calibration}: no [[camera]]")
        if cal.world.startswith("camera:"):
            raise InputError(f"calibration {calibration}: world = {cal.world!r}; the simulated "
                             "actors live in the floor frame, give a calibration after "
                             "'calibrate floor' (world = \"floor\")")
        return cal
    if not (isinstance(cameras, (int, np.integer)) and 1 <= cameras <= 16):
        raise InputError(f"--cameras must be an integer in 1..16, got {cameras!r}")
    return default_rig(int(cameras))


def _offsets(offsets_s, n: int) -> np.ndarray:
    if offsets_s is None:
        return np.zeros(n)
    o = np.atleast_1d(np.asarray(offsets_s, dtype=float))
    if o.size == 1:
        o = np.full(n, float(o[0]))
    if o.size != n or not np.isfinite(o).all():
        raise InputError(f"--offsets-ms: expected {n} finite values (one per camera), got "
                         f"{list(np.ravel(offsets_s))}")
    return o


def studio_table(cal: Calibration, motion: str, rate_hz: float, offsets: np.ndarray,
                 query: str = "") -> dict:
    """The ``[studio]`` table of a simulated session (a valid studio config, SPEC §4).

    Each camera's ``source`` is the ``sim:`` spec that renders the same frames
    (:class:`common.sim.frames.SimFrameSource`).
    """
    def src(i):
        q = query + (f"&offset_ms={offsets[i] * 1e3:.9g}" if offsets[i] else "")
        return f"sim:{motion}" + (f"?{q.lstrip('&')}" if q else "")

    return {"studio": {"name": "sim", "rate_hz": float(rate_hz)},
            "camera": [{"id": c.id, "source": src(i),
                        "publish": f"tcp://127.0.0.1:{5550 + i}", "width": int(c.width),
                        "height": int(c.height), "fps": float(rate_hz),
                        "time_offset_s": float(offsets[i])}
                       for i, c in enumerate(cal.cameras)]}


def simulate(motion: str, out, *, cameras: int = 4, calibration=None, seconds: float = 10.0,
             noise_px: float = 0.0, drop_rate: float = 0.0, frames: bool = False,
             rate_hz: float = 60.0, rng=None, seed: int | None = None, offsets_s=None,
             stray: int = 0, exposure_s: float = 0.0, threshold: float | None = None,
             t0_ns: int | None = None, rod_m: float = 1.5, triangle_m=(1.5, 1.0),
             progress: bool = True) -> dict:
    """Write a simulated session (module docstring) and return a summary.

    Parameters
    ----------
    motion : str
        ``builtin:walk|look|reach|wand|triangle|arm`` or ``c3d:PATH``.
    out : path-like
        Session directory (created; must not hold a session already).
    cameras : int
        Cameras of the default rig (ignored with ``calibration``).
    calibration : path-like, optional
        A calibration file replacing the default rig (needs extrinsics, world = floor).
    seconds : float
        Length of the take.
    noise_px : float
        Standard deviation (px, per axis) of a random displacement of every drawn spot, in
        addition to the photometric noise.
    drop_rate : float
        Probability that a frame is lost (0 <= r < 1).
    frames : bool
        Also record the rendered frames as ``frame/<cam>`` gray8 streams.
    rate_hz : float
        Camera and studio rate.
    rng, seed : Generator or int
        Randomness; ``seed`` is used when ``rng`` is None.  The actor's motion depends only on
        it (and on the motion, length and rate).
    offsets_s : float or sequence, optional
        Per-camera time offsets in seconds (unsynchronized webcams).
    stray : int
        Stray bright spots per camera.
    exposure_s : float
        Exposure time for motion blur (0 = none).
    threshold : float, optional
        Detector threshold in DN (None = the detector's automatic threshold).
    t0_ns : int, optional
        CLOCK_REALTIME of studio frame 0 (default: now, whole seconds).

    Returns
    -------
    dict
        ``session``, ``motion``, ``cameras``, ``frames``, ``seconds``, ``rate_hz``, ``dots``
        (per camera), ``dropped`` (per camera), ``visible_fraction`` (per camera), ``bytes``,
        ``wall_s``.
    """
    t_wall = time.monotonic()
    out = Path(out)
    kind, arg = parse_motion(motion)
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise InputError(f"--seconds must be positive, got {seconds!r}")
    if not (0.0 <= drop_rate < 1.0):
        raise InputError(f"--drop-rate must be in [0, 1), got {drop_rate!r}")
    if not (math.isfinite(noise_px) and noise_px >= 0):
        raise InputError(f"--noise must be a non-negative number of pixels, got {noise_px!r}")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(f"rate must be positive, got {rate_hz!r}")
    if out.exists() and (out / "session.toml").exists():
        raise InputError(f"--out {out}: a session exists there already")
    if rng is None:
        rng = np.random.default_rng(seed)
    else:
        rng = np.random.default_rng(rng)
    if kind == "builtin" and arg == "arm":
        try:
            from tracker_node.armsim import write_arm_session
        except ImportError as e:
            raise InputError(f"builtin:arm needs tracker_node.armsim ({e})") from None
        # the arm camera runs at its own rate (the tracker's 30 Hz), whatever rate_hz says
        summary = dict(write_arm_session(out, seconds=seconds, rng=rng, progress=progress))
        summary.setdefault("motion", motion)
        summary.setdefault("session", str(out))
        summary.setdefault("cameras", [summary.get("camera", "arm")])
        summary["bytes"] = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
        summary["wall_s"] = round(time.monotonic() - t_wall, 2)
        return summary
    from capture_node.detect import Detector  # numba: imported only when simulating
    from ..sessions import SessionWriter
    from ..markers import MarkerData, write_markers

    cal = _rig(cameras, calibration)
    offsets = _offsets(offsets_s, len(cal.cameras))
    synchronized = not np.any(offsets)
    # the actor draws from its own stream so the motion depends on the seed only
    actor_rng, cams_rng = rng.spawn(2) if hasattr(rng, "spawn") else (rng, rng)
    actor = make_actor(motion, seconds, rate_hz, actor_rng, rod_m=rod_m, triangle_m=triangle_m)
    T, M = actor.n_frames, len(actor.labels)
    C = len(cal.cameras)
    if t0_ns is None:
        t0_ns = (time.time_ns() // 1_000_000_000) * 1_000_000_000
    query = [f"seconds={seconds:.9g}", f"rate={rate_hz:.9g}"]
    if seed is not None:
        query.append(f"seed={int(seed)}")
    query.append(f"calibration={Path(calibration).resolve()}" if calibration is not None
                 else f"cameras={len(cal.cameras)}")
    for key, v in (("noise", noise_px), ("drop", drop_rate), ("stray", stray),
                   ("exposure_ms", exposure_s * 1e3)):
        if v:
            query.append(f"{key}={v:.9g}")
    writer = SessionWriter(out, rate_hz=rate_hz, studio=studio_table(cal, motion, rate_hz,
                                                                     offsets, "&".join(query)),
                           extra={"simulation": {
                               "motion": motion, "seconds": float(seconds),
                               "noise_px": float(noise_px), "drop_rate": float(drop_rate),
                               "offsets_s": [float(x) for x in offsets], "stray": int(stray),
                               "exposure_s": float(exposure_s),
                               "seed": -1 if seed is None else int(seed),
                               "frames": bool(frames), "t0_ns": int(t0_ns)}})
    gt = out / "ground_truth"
    gt.mkdir(parents=True, exist_ok=True)
    uv_all = np.full((C, T, M, 2), np.nan, np.float32)
    state_all = np.full((C, T, M), DROPPED, np.int8)
    rows = []
    summary_dots, summary_drop, summary_vis = {}, {}, {}
    cam_rngs = cams_rng.spawn(C) if hasattr(cams_rng, "spawn") else [cams_rng] * C
    try:
        for ci, cam in enumerate(cal.cameras):
            # separate streams: images, frame drops, latencies (SimFrameSource draws the same
            # images and drops without the latencies)
            render_rng, drop_rng, lat_rng = cam_rngs[ci].spawn(3)
            r = Renderer(cam, render_rng, noise_px=noise_px, exposure_s=exposure_s,
                         stray=stray)
            det = Detector(cam.width, cam.height, threshold=threshold)
            t_dots, t_frame = topic("dots", cam.id), topic("frame", cam.id)
            writer.add_stream(t_dots)
            if frames:
                writer.add_stream(t_frame)
            seq = 0
            pending = 0
            n_dots = n_drop = 0
            n_vis = n_seen = 0
            src = f"capture-{cam.id}"
            for k in range(T):
                t_s = k / rate_hz + offsets[ci]
                t_ns = t0_ns + int(round(t_s * 1e9))
                off_ns = int(round(offsets[ci] * 1e9))
                if k > 0 and drop_rate > 0 and drop_rng.random() < drop_rate:
                    pending += 1
                    n_drop += 1
                    rows.append((cam.id, k, k, t_ns, 1, off_ns, 0, 0, 0))
                    continue
                xyz, A, B = actor.at(t_s)
                motion_m = None
                if exposure_s > 0:
                    x1, _, _ = actor.at(t_s + 0.5 * exposure_s)
                    x0, _, _ = actor.at(t_s - 0.5 * exposure_s)
                    motion_m = x1 - x0
                img, info = r.render(xyz, A, B, actor.cap_r_m, motion_m)
                dots = det.detect(img)
                uv_all[ci, k] = info.uv_px
                state_all[ci, k] = info.state
                nv = int((info.state == 0).sum())
                n_vis += nv
                n_seen += int((info.state != 3).sum())
                t_recv = t_ns + LATENCY_NS + int(lat_rng.exponential(LATENCY_JITTER_NS))
                payload = encode("dots", src, seq, t_ns, cam=cam.id, frame=k, width=cam.width,
                                 height=cam.height, dots=dots, dropped=pending,
                                 trigger=0 if synchronized else -1)
                writer.write(t_dots, payload, t_recv)
                if frames:
                    fp = encode("frame", src, seq, t_ns, cam=cam.id, frame=k, width=cam.width,
                                height=cam.height, encoding="gray8", data=img.tobytes())
                    writer.write(t_frame, fp, t_recv + 100_000)
                seq += 1
                pending = 0
                n_dots += len(dots)
                rows.append((cam.id, k, k, t_ns, 0, off_ns, nv, int((info.state == 2).sum()),
                             len(dots)))
                if progress and (k + 1) % int(max(rate_hz * 5, 1)) == 0:
                    print(f"simulate: {cam.id} {k + 1}/{T} frames", file=sys.stderr, flush=True)
            summary_dots[cam.id] = n_dots
            summary_drop[cam.id] = n_drop
            summary_vis[cam.id] = n_vis / n_seen if n_seen else 0.0
            if progress:
                print(f"simulate: {cam.id} done: {T - n_drop} frames, {n_dots} dots, "
                      f"{n_drop} dropped", file=sys.stderr, flush=True)
    finally:
        writer.close()
    # ground truth ---------------------------------------------------------------
    write_markers(gt / "markers.c3d",
                  MarkerData(actor.labels, actor.xyz_m, rate_hz, 0,
                             np.where(np.isfinite(actor.xyz_m[..., 0]), 0.0, np.nan),
                             meta={"source": motion}))
    save_calibration(cal, gt / "calibration.toml")
    with open(gt / "frames.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["cam", "index", "frame", "t_ns", "dropped", "offset_ns", "visible",
                    "occluded", "dots"])
        w.writerows(rows)
    np.savez_compressed(gt / "image_truth.npz", uv_px=uv_all, state=state_all,
                        cams=np.array(cal.ids), labels=np.array(actor.labels))
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {"session": str(out), "motion": motion, "cameras": cal.ids, "frames": T,
            "seconds": T / rate_hz, "rate_hz": rate_hz, "dots": summary_dots,
            "dropped": summary_drop, "visible_fraction": summary_vis,
            "labels": actor.labels, "bytes": size,
            "wall_s": round(time.monotonic() - t_wall, 2)}
