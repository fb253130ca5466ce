"""The virtual-cube test bed of thesis §3.2.1, a separate process on the ``arm/`` stream.

The application computer of the thesis received the arm pose over ethernet;
here ``python -m tracker_node.cubes`` subscribes to a tracker node's
``arm/<id>`` over ZeroMQ.  The task: a cube waits at a start position; when
the hand tip comes within ``tolerance_m`` of it the cube is grabbed and
follows the hand; when the carried cube comes within ``tolerance_m`` of its
target it is placed, and the next cube appears.  Only ``tracking`` poses
count.  The thesis found 2 cm reliable and 1 cm hard for people.

Modes:

* live: ``--arm-endpoint tcp://HOST:PORT [--show]`` — ``--show`` opens a
  window (matplotlib) with the perspective view of arm, cube and target and
  the X/Y/Z scales of thesis Fig. 3.7; ``--snapshot FILE.png`` writes that
  view once a second (headless picture);
* headless scoring of a recorded track: ``--csv TRACK.csv`` (``lumocap
  track-arm`` output) or ``--session S`` (its ``arm/`` stream).

Either way it prints and (``--json``) writes ``placed``, ``grabbed``,
``tasks``, ``mean_task_s`` and the event list.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

TOLERANCE_M = 0.02


@dataclass
class CubeGame:
    """Cubes to carry: ``tasks`` is a list of (start (3,), target (3,)) world metres."""

    tasks: list
    tolerance_m: float = TOLERANCE_M
    index: int = 0
    carrying: bool = False
    cube_m: np.ndarray | None = None
    events: list = field(default_factory=list)
    _t_start: float | None = None

    def __post_init__(self) -> None:
        if not self.tasks:
            raise ValueError("tasks: at least one (start, target) pair is needed")
        if not self.tolerance_m > 0:
            raise ValueError(f"tolerance_m must be positive, got {self.tolerance_m}")
        self.cube_m = np.asarray(self.tasks[0][0], float).copy()

    @property
    def done(self) -> bool:
        return self.index >= len(self.tasks)

    @property
    def target_m(self) -> np.ndarray | None:
        return None if self.done else np.asarray(self.tasks[self.index][1], float)

    def step(self, hand_m, t_s: float, state: str = "tracking") -> str | None:
        """Advance with one arm pose; returns ``"grab"``, ``"place"`` or None."""
        if self.done or state != "tracking":
            return None
        hand = np.asarray(hand_m, float)
        if self._t_start is None:
            self._t_start = t_s
        if not self.carrying:
            if np.linalg.norm(hand - self.cube_m) <= self.tolerance_m:
                self.carrying = True
                self.events.append({"t_s": t_s, "event": "grab", "task": self.index})
                return "grab"
            return None
        self.cube_m = hand.copy()
        if np.linalg.norm(self.cube_m - self.target_m) <= self.tolerance_m:
            self.events.append({"t_s": t_s, "event": "place", "task": self.index,
                                "task_s": t_s - self._t_start})
            self.carrying = False
            self.index += 1
            self._t_start = t_s
            if not self.done:
                self.cube_m = np.asarray(self.tasks[self.index][0], float).copy()
            return "place"
        return None

    def summary(self) -> dict:
        places = [e for e in self.events if e["event"] == "place"]
        return {"tasks": len(self.tasks), "placed": len(places),
                "grabbed": sum(e["event"] == "grab" for e in self.events),
                "mean_task_s": (float(np.mean([e["task_s"] for e in places]))
                                if places else float("nan")),
                "tolerance_m": self.tolerance_m, "events": self.events}


def reach_tasks() -> list:
    """Tasks on the ``builtin:arm`` reach: cube where the hand holds at one target, placed
    where it holds at another (the reach visits rest, T1, T2, T1, T3, rest)."""
    from .arm import forward_kinematics
    from .armsim import default_arm, trajectory

    arm = default_arm()
    tt = np.array([1.3, 2.6, 3.9, 5.2]) + 0.4 + 0.15  # within the holds at T1 T2 T1 T3
    pts = [forward_kinematics(arm, th)[0][3] for th in trajectory(arm, "reach", tt)]
    return [(pts[0], pts[1]), (pts[2], pts[3])]


# --------------------------------------------------------------------------
# the view
# --------------------------------------------------------------------------
def draw(ax_img, ax_scales, game: CubeGame, joints_m, cam) -> None:
    """Perspective view through ``cam`` of the arm, the cube (red) and the target (blue)."""
    ax_img.clear()
    ax_img.set_xlim(0, cam.width)
    ax_img.set_ylim(cam.height, 0)
    ax_img.set_aspect("equal")
    ax_img.set_facecolor("0.95")
    if joints_m is not None:
        uv = cam.project(joints_m)
        ax_img.plot(uv[:, 0], uv[:, 1], "-o", color="0.3", lw=6, ms=8)
    for pos, colour in ((game.cube_m, "red"), (game.target_m, "blue")):
        if pos is None:
            continue
        size = 0.04
        corners = np.array([[dx, dy, dz] for dx in (-1, 1) for dy in (-1, 1) for dz in (-1, 1)])
        uv = cam.project(pos + 0.5 * size * corners)
        for i in range(8):
            for j in range(i + 1, 8):
                if np.abs(corners[i] - corners[j]).sum() == 2:  # an edge
                    ax_img.plot(uv[[i, j], 0], uv[[i, j], 1], color=colour, lw=2)
    ax_img.set_title(f"placed {game.summary()['placed']}/{len(game.tasks)}"
                     + ("  (carrying)" if game.carrying else ""))
    ax_scales.clear()
    for k, name in enumerate("XYZ"):
        ax_scales.plot([k, k], [-0.5, 0.5], color="0.6", lw=8)
        for pos, colour in ((game.cube_m, "red"), (game.target_m, "blue"),
                            (None if joints_m is None else joints_m[3], "k")):
            if pos is not None:
                rel = pos[k] - (game.tasks[0][0][k] if game.tasks else 0)
                ax_scales.plot([k - 0.2, k + 0.2], [rel, rel], color=colour, lw=2)
    ax_scales.set_xticks([0, 1, 2], list("XYZ"))
    ax_scales.set_ylim(-0.5, 0.5)
    ax_scales.set_ylabel("m from the first cube")


def snapshot(path, game, joints_m, cam) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 4.5), gridspec_kw={"width_ratios": [4, 1]})
    draw(a, b, game, joints_m, cam)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)


# --------------------------------------------------------------------------
# the process
# --------------------------------------------------------------------------
def _score_csv(game: CubeGame, path: Path, arm=None, snap_t: float | None = None):
    """Score a track CSV; returns (game copy, joints) at ``snap_t`` for the picture."""
    import copy

    from .arm import forward_kinematics

    snap = (None, None)
    with open(path) as f:
        for r in csv.DictReader(f):
            t = float(r["t_s"])
            game.step([float(r["hand_x"]), float(r["hand_y"]), float(r["hand_z"])], t,
                      r["state"])
            if snap_t is not None and snap[0] is None and t >= snap_t:
                J = None
                if arm is not None:
                    J = forward_kinematics(arm, [float(r[f"theta{k}"]) for k in range(1, 5)])[0]
                snap = (copy.deepcopy(game), J)
    return snap


def _score_session(game: CubeGame, path: Path, arm_id: str) -> None:
    from common.sessions import SessionReader

    r = SessionReader(path)
    topic = f"arm/{arm_id}"
    t0 = None
    for m in r.messages(topic, "arm"):
        t0 = m["t_ns"] if t0 is None else t0
        game.step(m["joints_m"][3], (m["t_ns"] - t0) * 1e-9, m["state"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tracker_node.cubes", description=__doc__.splitlines()[0])
    p.add_argument("--arm-endpoint", help="tracker node endpoint publishing arm/<id> (live)")
    p.add_argument("--id", default="arm", help="arm id (default arm)")
    p.add_argument("--csv", help="score a track-arm CSV instead (headless)")
    p.add_argument("--session", help="score the arm/<id> stream of a session (headless)")
    p.add_argument("--tasks", default="reach",
                   help="'reach' (the builtin:arm reach targets) or a JSON file "
                        "[[[sx,sy,sz],[tx,ty,tz]], ...]")
    p.add_argument("--tolerance", type=float, default=TOLERANCE_M, help="metres (default 0.02)")
    p.add_argument("--seconds", type=float, default=None, help="live: stop after S seconds")
    p.add_argument("--show", action="store_true", help="live: open a window")
    p.add_argument("--snapshot", help="write the view to this PNG (live: once a second)")
    p.add_argument("--calibration", help="camera for the view (default: the builtin:arm camera)")
    p.add_argument("--arm", help="ARM.toml: draw the whole arm in offline snapshots")
    p.add_argument("--snapshot-at", type=float, default=None,
                   help="offline: time (s) of the snapshot (default the end)")
    p.add_argument("--json", help="write the score here")
    args = p.parse_args(argv)
    if args.tasks == "reach":
        tasks = reach_tasks()
    else:
        try:
            tasks = [(np.asarray(a, float), np.asarray(b, float))
                     for a, b in json.loads(Path(args.tasks).read_text())]
        except (OSError, ValueError, TypeError) as e:
            print(f"cubes: error: --tasks {args.tasks}: {e}", file=sys.stderr)
            return 2
    try:
        game = CubeGame(tasks, args.tolerance)
    except ValueError as e:
        print(f"cubes: error: {e}", file=sys.stderr)
        return 2
    if args.calibration:
        from common.calibration import load_calibration

        cam = load_calibration(args.calibration).cameras[0]
    else:
        from .armsim import thesis_camera

        cam = thesis_camera()
    last_joints = None
    snap_game = game
    if args.csv:
        from .arm import load_arm

        arm = load_arm(args.arm) if args.arm else None
        g, j = _score_csv(game, Path(args.csv), arm, args.snapshot_at)
        if g is not None:
            snap_game, last_joints = g, j
    elif args.session:
        _score_session(game, Path(args.session), args.id)
    elif args.arm_endpoint:
        last_joints = _live(game, args, cam)
    else:
        print("cubes: error: give --arm-endpoint, --csv or --session", file=sys.stderr)
        return 2
    if args.snapshot and not args.arm_endpoint:
        snapshot(args.snapshot, snap_game, last_joints, cam)
    s = game.summary()
    print(f"cubes: placed {s['placed']}/{s['tasks']} (grabbed {s['grabbed']}), tolerance "
          f"{game.tolerance_m * 100:.1f} cm, mean {s['mean_task_s']:.2f} s per cube")
    if args.json:
        Path(args.json).write_text(json.dumps(s, indent=2, default=float))
    return 0


def _live(game: CubeGame, args, cam):
    from common.messages import MessageError, decode
    from common.transport import Subscriber, install_signal_handlers

    stop = install_signal_handlers()
    sub = Subscriber([args.arm_endpoint], [f"arm/{args.id}"])
    fig = None
    if args.show:
        import matplotlib.pyplot as plt

        plt.ion()
        fig, (a, b) = plt.subplots(1, 2, figsize=(9, 4.5), gridspec_kw={"width_ratios": [4, 1]})
    t_end = None if args.seconds is None else time.monotonic() + args.seconds
    t0 = None
    joints = None
    next_draw = 0.0
    try:
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end) and not game.done:
            try:
                got = sub.recv(50)
            except MessageError:
                continue
            if got is not None:
                try:
                    m = decode(got[1], "arm")
                except MessageError:
                    continue
                t0 = m["t_ns"] if t0 is None else t0
                joints = np.array(m["joints_m"], float)
                ev = game.step(joints[3], (m["t_ns"] - t0) * 1e-9, m["state"])
                if ev:
                    print(f"cubes: {ev} (task {game.index})", flush=True)
            now = time.monotonic()
            if now >= next_draw:
                next_draw = now + (0.05 if fig is not None else 1.0)
                if fig is not None:
                    draw(a, b, game, joints, cam)
                    fig.canvas.draw_idle()
                    fig.canvas.flush_events()
                if args.snapshot:
                    snapshot(args.snapshot, game, joints, cam)
    finally:
        sub.close()
    if args.snapshot:
        snapshot(args.snapshot, game, joints, cam)
    return joints


if __name__ == "__main__":
    sys.exit(main())
