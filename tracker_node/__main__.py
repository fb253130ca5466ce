"""``tracker-node``: live monocular arm tracking on a capture node's ``frame/<cam>`` stream.

Subscribes to ``frame/<cam>`` (connect), publishes ``arm/<id>`` once per frame
and a 1 Hz ``status/tracker`` heartbeat (bind), and answers a REP control
socket: ``{"cmd": "init"}`` restarts tracking from the known pose (the
thesis's keypress) and replies ``{"ok": true}``; ``{"cmd": "status"}``
replies with the track state and counters.

The background model comes from ``--background SRC`` (frames of the empty
scene, any ``lumocap track-arm`` source) or, without it, from the first
``--learn-frames`` frames received (the person steps in afterwards; the node
reports ``state = "learning"`` meanwhile).  Frames of the wrong size or
encoding are counted as rejected and logged; the node keeps serving.

Settings come from the studio config's ``[tracker]`` section
(``--config``); flags override them.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time

import numpy as np

log = logging.getLogger("tracker_node")

POLL_MS = 50
LEARN_FRAMES = 30
NODE = "tracker"


class TrackerNode:
    """Socket-free core of the node: frames in, ``arm`` payloads out.

    Parameters
    ----------
    arm : ArmModel
    camera : Camera
    arm_id : str
        The ``<id>`` of ``arm/<id>``.
    background : BackgroundModel or None
        None: learn it from the first ``learn_frames`` frames.
    rate_hz : float
    """

    def __init__(self, arm, camera, arm_id: str = "arm", background=None,
                 rate_hz: float = 30.0, learn_frames: int = LEARN_FRAMES, config=None):
        from common.transport import Heartbeat

        self.arm, self.cam, self.arm_id = arm, camera, arm_id
        self.rate_hz = rate_hz
        self.config = config
        self.learn_frames = learn_frames
        self._learn: list[np.ndarray] = []
        self.tracker = None
        self.seq = 0
        self.hb = Heartbeat(NODE, "tracker")
        self.hb.state = "learning"
        if background is not None:
            self._start(background)

    def _start(self, background) -> None:
        from .tracker import ArmTracker

        self.tracker = ArmTracker(self.arm, self.cam, background, self.rate_hz, self.config)
        self.hb.state = self.tracker.state

    def handle_frame(self, payload: bytes) -> bytes | None:
        """The ``arm`` payload for one ``frame`` payload (None while learning or on a bad frame)."""
        from common.messages import MessageError, decode, encode

        from .offline import decode_frame

        t_recv = time.time_ns()
        try:
            msg = decode(payload, "frame")
            img = decode_frame(msg)
        except MessageError as e:
            self.hb.reject(e)
            log.warning("rejected frame: %s", e)
            return None
        if img.shape[:2] != (self.cam.height, self.cam.width):
            err = (f"frame {msg['frame']} of {msg['cam']} is {img.shape[1]}x{img.shape[0]}, "
                   f"camera {self.cam.id!r} is {self.cam.width}x{self.cam.height}")
            self.hb.reject(err)
            log.warning("rejected frame: %s", err)
            return None
        if self.tracker is None:
            from .segment import BackgroundModel

            self._learn.append(img.copy())
            if len(self._learn) >= self.learn_frames:
                self._start(BackgroundModel.from_frames(self._learn))
                self._learn = []
                log.info("background learned from %d frames", self.learn_frames)
            self.hb.item()
            return None
        try:
            r = self.tracker.step(img)
        except Exception as e:  # never die on one frame
            self.hb.error(e)
            log.exception("tracking failed on frame %s", msg.get("frame"))
            return None
        out = encode("arm", NODE, self.seq, msg["t_ns"], theta_rad=r.theta_rad,
                     theta_dot_rad_s=r.theta_dot_rad_s, joints_m=r.joints_m,
                     cov_diag=r.cov_diag, state=r.state)
        self.seq += 1
        self.hb.state = r.state
        self.hb.extra = {"fit": float(r.fit)}
        self.hb.item(latency_ms=(time.time_ns() - t_recv) / 1e6)
        return out

    def handle_control(self, req: dict) -> dict:
        cmd = req.get("cmd")
        if cmd == "init":
            if self.tracker is None:
                return {"ok": False, "error": "no background model yet (still learning)"}
            self.tracker.init()
            self.hb.state = "init"
            return {"ok": True}
        if cmd == "status":
            return {"ok": True, "state": self.hb.state, "frames": self.seq,
                    "rejected": self.hb.rejected, "errors": self.hb.errors}
        return {"ok": False, "error": f"unknown cmd {cmd!r} (init, status)"}

    @property
    def topic(self) -> str:
        return f"arm/{self.arm_id}"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tracker-node", description=__doc__.splitlines()[0])
    p.add_argument("--config", help="studio TOML ([tracker] section, camera endpoints)")
    p.add_argument("--frames", help="endpoint of the capture node publishing frame/<cam>")
    p.add_argument("--camera", help="camera id (the frame/<cam> stream and calibration entry)")
    p.add_argument("--publish", help="endpoint to publish arm/ and status/ on")
    p.add_argument("--bind", help="bind address when it differs from --publish")
    p.add_argument("--control", help="REP control endpoint ({'cmd': 'init'})")
    p.add_argument("--arm", help="ARM.toml")
    p.add_argument("--calibration", help="calibration TOML")
    p.add_argument("--id", help="arm id (topic arm/<id>)")
    p.add_argument("--rate", type=float, help="frame rate, Hz")
    p.add_argument("--background", help="frames of the empty scene (replay:/video:/images:)")
    p.add_argument("--learn-frames", type=int, default=LEARN_FRAMES,
                   help="without --background: learn it from the first N frames")
    p.add_argument("--seconds", type=float, default=None, help="stop after S seconds")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv=None) -> int:
    from common.errors import InputError

    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s tracker-node %(levelname)s %(message)s")
    try:
        return _run(args)
    except InputError as e:
        print(f"tracker-node: error: {e}", file=sys.stderr)
        return 2


def _run(args) -> int:
    import itertools

    from common.calibration import load_calibration
    from common.config import TrackerSection, load_config
    from common.errors import InputError
    from common.transport import Publisher, Replier, Subscriber, install_signal_handlers

    from .arm import load_arm
    from .offline import open_frames
    from .segment import BackgroundModel

    sec = TrackerSection()
    frames_ep = args.frames
    if args.config:
        cfg = load_config(args.config)
        sec = cfg.tracker
        cam_id = args.camera or sec.camera
        if not frames_ep and cam_id:
            frames_ep = cfg.camera(cam_id).publish
    cam_id = args.camera or sec.camera
    publish = args.publish or sec.publish
    bind = args.bind or sec.bind or None
    control = args.control or sec.control
    arm_path = args.arm or sec.arm
    cal_path = args.calibration or sec.calibration
    arm_id = args.id or sec.id
    rate = args.rate or sec.rate_hz
    for name, v in (("--frames", frames_ep), ("--arm", arm_path), ("--calibration", cal_path)):
        if not v:
            raise InputError(f"{name} is required (or set it in the studio config)")
    arm = load_arm(arm_path)
    cal = load_calibration(cal_path)
    if not cam_id:
        if len(cal.cameras) != 1:
            raise InputError(f"{cal_path}: {len(cal.cameras)} cameras; choose one with --camera")
        cam_id = cal.cameras[0].id
    try:
        cam = cal.camera(cam_id)
    except KeyError as e:
        raise InputError(f"{cal_path}: {e.args[0]}") from None
    if not cam.has_extrinsics:
        raise InputError(f"{cal_path}: camera {cam_id!r} has no rvec/tvec")
    from .arm import check_shoulder_in_view

    check_shoulder_in_view(arm, cam)
    bg = None
    background = args.background or getattr(sec, "background", "")
    if background:
        frames = list(itertools.islice(open_frames(background, cam=cam_id,
                                                   background=True), 60))
        if len(frames) < 2:
            raise InputError(f"--background {background}: fewer than 2 frames")
        if frames[0].shape[:2] != (cam.height, cam.width):
            raise InputError(f"--background frames are {frames[0].shape[1]}x{frames[0].shape[0]},"
                             f" camera {cam_id!r} is {cam.width}x{cam.height}")
        bg = BackgroundModel.from_frames(frames)
    node = TrackerNode(arm, cam, arm_id, bg, rate, args.learn_frames)
    stop = install_signal_handlers()
    pub = Publisher(publish, bind)
    try:
        rep = Replier(control)
    except OSError as e:
        pub.close()
        raise InputError(str(e)) from None
    sub = Subscriber([frames_ep], [f"frame/{cam_id}"])
    log.info("tracking frame/%s from %s, publishing %s on %s, control %s", cam_id, frames_ep,
             node.topic, publish, control)
    t_end = None if args.seconds is None else time.monotonic() + args.seconds
    try:
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            try:
                got = sub.recv(POLL_MS)
            except Exception as e:  # malformed multipart: count and go on
                node.hb.reject(e)
                got = None
            if got is not None:
                topic, payload = got
                if topic == f"frame/{cam_id}":
                    out = node.handle_frame(payload)
                    if out is not None:
                        pub.send(node.topic, out)
            while rep.serve_once(node.handle_control, 0):
                pass
            node.hb.publish_if_due(pub)
    finally:
        sub.close()
        rep.close()
        pub.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
