"""``lumocap demo``: the whole appliance on the built-in simulated studio.

Every node runs as its own process, talking over real ZeroMQ sockets on
loopback, exactly as on a lab network:

1. **calibration** — simulate a wand recording and a floor triangle, run
   ``lumocap calibrate wand`` and ``calibrate floor`` (intrinsics come from the
   simulated rig: the checkerboard step is exercised on real images in the
   tests), compare the result with the true rig.
2. **capture** — four ``capture-node`` processes render the simulated walking
   actor live (``sim:`` sources) and publish ``dots/``; a fifth replays the
   simulated arm camera and publishes ``frame/``.
3. **reconstruction** — ``reconstruct-node`` triangulates and labels live;
   ``tracker-node`` tracks the arm live; ``lumocap record`` records every
   stream; the demo itself listens to every ``status/`` heartbeat.
4. **offline** — ``lumocap reconstruct`` and ``lumocap track-arm`` on what was
   recorded, scored against the simulator's ground truth.
5. **report** — ``DIR/report.json`` (one object per stage plus ``nodes``) and
   ``DIR/report.html`` with plots.

A stage that fails is reported with its error and the demo goes on with what
it can (e.g. the true calibration when the wand calibration failed); the exit
status is 1 when any implemented stage failed.
"""
from __future__ import annotations

import base64
import io
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from .cli import add_json_option

log = logging.getLogger("lumocap.demo")

N_CAMERAS = 4
WALK_SEED = 7
ARM_CAMERA = "arm"
STARTUP_S = 12.0  # time the nodes get to start before the simulated scene begins
TRIANGLE = "1.5x1.0"
ROD_M = 1.5


def register(sub) -> None:
    p = sub.add_parser("demo", help="the whole appliance on the simulated studio, with a report",
                       description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0, help="live capture duration (default 10)")
    p.add_argument("--out", default="demo-out", help="output directory (default demo-out)")
    p.add_argument("--wand-seconds", type=float, default=30.0,
                   help="length of the simulated wand recording (default 30)")
    add_json_option(p)
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------
def _env() -> dict:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _lumocap(args: list, log_path: Path, timeout: float) -> tuple[int, str]:
    """Run a ``lumocap`` subcommand; returns (exit status, tail of its output)."""
    cmd = [sys.executable, "-m", "common.cli", *map(str, args)]
    print(f"demo: $ lumocap {' '.join(map(str, args))}", file=sys.stderr, flush=True)
    with open(log_path, "w") as f:
        try:
            rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=_env(),
                                timeout=timeout).returncode
        except subprocess.TimeoutExpired:
            rc = -1
    text = log_path.read_text(errors="replace")
    if rc == -1:
        text += f"\n(timed out after {timeout:.0f} s)"
    return rc, "\n".join(text.strip().splitlines()[-8:])


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


class Stage:
    """Context manager recording a stage's status, time and error into the report."""

    def __init__(self, report: dict, name: str):
        self.report, self.name = report, name
        self.data = report.setdefault(name, {})

    def __enter__(self):
        self.t0 = time.monotonic()
        print(f"demo: --- {self.name} ---", file=sys.stderr, flush=True)
        return self.data

    def __exit__(self, et, ev, tb):
        self.data["wall_s"] = round(time.monotonic() - self.t0, 2)
        if et is not None:
            self.data["ok"] = False
            self.data["error"] = f"{et.__name__}: {ev}"
            log.exception("stage %s failed", self.name)
        else:
            self.data.setdefault("ok", True)
        return et is not None and not issubclass(et, KeyboardInterrupt)


def _strip_extrinsics(src: Path, dst: Path) -> None:
    from .calibration import Calibration, load_calibration, save_calibration

    cal = load_calibration(src)
    for c in cal.cameras:
        c.rvec = c.tvec = None
        c.quality = {"source": "simulated rig (known intrinsics)"}
    save_calibration(Calibration(cal.cameras, "camera:" + cal.cameras[0].id), dst)


def _compare_calibrations(est_path: Path, true_path: Path) -> dict:
    import numpy as np

    from .calibration import load_calibration

    est, true = load_calibration(est_path), load_calibration(true_path)
    rows = {}
    for c in true.cameras:
        try:
            e = est.camera(c.id)
        except KeyError:
            continue
        if e.rvec is None:
            continue
        dR = e.R @ c.R.T
        ang = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
        rows[c.id] = {"center_err_mm": float(np.linalg.norm(e.center_m - c.center_m) * 1e3),
                      "orientation_err_deg": ang}
    return rows


# ---------------------------------------------------------------------------
def toml_value(v) -> str:
    """A TOML value: bool, int, finite float, or a string (escaped: a path may hold quotes
    or backslashes; JSON's string escapes are TOML basic-string escapes)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v != v or v in (float("inf"), float("-inf")):
            raise ValueError(f"no TOML for the float {v}")
        return repr(v)
    return json.dumps(str(v))


def studio_toml(studio: dict, cameras: list[dict], **sections: dict) -> str:
    """The text of a studio TOML: ``[studio]``, one ``[[camera]]`` per map, then each
    ``[section]`` (``reconstruct={...}``, ...) — the one writer of the demo and the soaks."""
    lines = ["[studio]"] + [f"{k} = {toml_value(v)}" for k, v in studio.items()] + [""]
    for cam in cameras:
        lines += ["[[camera]]"] + [f"{k} = {toml_value(v)}" for k, v in cam.items()] + [""]
    for name, sec in sections.items():
        lines += [f"[{name}]"] + [f"{k} = {toml_value(v)}" for k, v in sec.items()] + [""]
    return "\n".join(lines)


def walk_source(seconds: float, cameras: int, epoch_ns, seed: int = WALK_SEED) -> str:
    """The ``sim:`` source of one camera of the demo's walk (``builtin:walk``), every camera on
    one studio-wide ``epoch_ns`` (scene time 0) so that they watch the same scene."""
    return (f"sim:builtin:walk?seconds={seconds:g}&seed={seed}&cameras={cameras}"
            f"&epoch_ns={epoch_ns}")


def _write_studio(out: Path, ports: dict, calibration: Path, arm_session: Path | None,
                  seconds: float, epoch_ns: int) -> Path:
    cams = [{"id": f"cam{i + 1}", "source": walk_source(seconds + 30, N_CAMERAS, epoch_ns),
             "publish": f"tcp://127.0.0.1:{ports[f'cam{i + 1}']}", "fps": 60}
            for i in range(N_CAMERAS)]
    sections = {}
    if arm_session is not None:
        cams.append({"id": ARM_CAMERA, "source": f"replay:{arm_session}",
                     "publish": f"tcp://127.0.0.1:{ports[ARM_CAMERA]}", "fps": 30,
                     "frames": "ycrcb8"})
    sections["reconstruct"] = {"publish": f"tcp://127.0.0.1:{ports['reconstruct']}",
                               "calibration": str(calibration)}
    if arm_session is not None:
        sections["tracker"] = {"publish": f"tcp://127.0.0.1:{ports['tracker']}",
                               "control": f"tcp://127.0.0.1:{ports['tracker_control']}",
                               "camera": ARM_CAMERA, "arm": str(arm_session / "arm.toml"),
                               "calibration": str(arm_session / "ground_truth"
                                                  / "calibration.toml"),
                               "background": f"replay:{arm_session}", "rate_hz": 30}
    sections["synth"] = {"publish": f"tcp://127.0.0.1:{ports['synth']}",
                         "command": f"tcp://127.0.0.1:{ports['synth_command']}"}
    path = out / "studio.toml"
    path.write_text(studio_toml({"name": "demo", "rate_hz": 60, "sessions_dir": str(out),
                                 "recorder_publish": f"tcp://127.0.0.1:{ports['recorder']}"},
                                cams, **sections))
    return path


class Processes:
    """The node processes of the demo; all are stopped (SIGINT, then SIGKILL) on exit."""

    def __init__(self, logs: Path):
        self.logs = logs
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, module: str, args: list) -> None:
        f = open(self.logs / f"{name}.log", "w")
        cmd = [sys.executable, "-m", module, *map(str, args)]
        print(f"demo: starting {name}: {' '.join(cmd[2:])}", file=sys.stderr, flush=True)
        self.procs[name] = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=_env())

    def dead(self) -> dict[str, int]:
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def stop(self, names=None, timeout: float = 15.0) -> dict[str, int]:
        names = list(self.procs) if names is None else names
        for n in names:
            p = self.procs[n]
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + timeout
        codes = {}
        for n in names:
            p = self.procs[n]
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            codes[n] = p.returncode
        return codes


def warm_node_kernels() -> None:
    """Put the live nodes' numba kernels in numba's cache (compiled, or loaded when there):
    the capture node's detector (uint8 frames, the type of its start-up warm-up), the
    reconstruct node's and its labeller's.  Nodes started together on a cold cache would
    otherwise each compile their own copy at once (~40 s of CPU a capture node for the
    detector on the 2-core machine) inside a short live window."""
    import numpy as np

    from capture_node.detect import Detector
    from reconstruct_node._kernels import warm_up
    from reconstruct_node._label_kernels import warm_up as warm_up_labelling

    Detector(64, 48).detect(np.zeros((48, 64), np.uint8))
    warm_up()
    warm_up_labelling()


def _wait_status(endpoint: str, node: str, timeout_s: float) -> bool:
    """True once ``status/<node>`` is heard on ``endpoint`` (False after ``timeout_s``)."""
    from .messages import MessageError
    from .transport import Subscriber

    end = time.monotonic() + timeout_s
    with Subscriber(endpoint, [f"status/{node}"]) as sub:
        while time.monotonic() < end:
            try:
                if sub.recv(200) is not None:
                    return True
            except MessageError:
                continue
    return False


def _collect_status(endpoints: list[str], seconds: float, expect: tuple[str, ...] = (),
                    run_s: float = 0.0, grace_s: float = 0.0) -> dict[str, dict]:
    """Listen to every status/ stream for ``seconds``; the last message of each node.

    A node of ``expect`` first heard late (a loaded machine starts ten processes slowly; the
    simulated scene then begins where its clock is) still gets ``run_s`` of listening after it
    is heard, up to ``grace_s`` beyond ``seconds``: while one is still unheard the listening
    goes on past ``seconds`` (up to ``grace_s``) instead of ending without it.
    """
    from .messages import MessageError, decode
    from .transport import Subscriber

    last: dict[str, dict] = {}
    history: dict[str, list] = {}
    t0 = time.monotonic()
    end = t0 + seconds
    missing = set(expect)
    limit = t0 + seconds + grace_s
    with Subscriber(endpoints, ["status/"]) as sub:
        while time.monotonic() < (end if not missing else limit):
            try:
                got = sub.recv(200)
            except MessageError:
                continue
            if got is None:
                continue
            try:
                m = decode(got[1], "status")
            except MessageError as e:
                log.warning("bad status message on %s: %s", got[0], e)
                continue
            last[m["src"]] = m
            history.setdefault(m["src"], []).append((m["t_ns"], m["rate_hz"]))
            if m["src"] in missing:
                missing.discard(m["src"])
                if not missing:  # every expected node is up: it gets run_s from now on
                    end = min(max(end, time.monotonic() + run_s), limit)
                    if end > t0 + seconds:
                        log.info("nodes started late: listening %.1f s longer",
                                 end - t0 - seconds)
    out = {}
    for src, m in last.items():
        out[src] = {k: m[k] for k in ("role", "state", "rate_hz", "latency_p50_ms",
                                      "latency_p99_ms", "dropped", "rejected", "errors")}
        out[src]["heartbeats"] = len(history[src])
        if m.get("last_error"):
            out[src]["last_error"] = m["last_error"]
    return out


# ---------------------------------------------------------------------------
def run(args) -> dict:
    from .transport import free_port

    out = Path(args.out).resolve()
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    logs = out / "logs"
    logs.mkdir()
    t_start = time.monotonic()
    report: dict = {"demo": {"seconds": args.seconds, "out": str(out)}}
    failed: list[str] = []

    # 1. calibration --------------------------------------------------------
    cal_used = out / "calibration.toml"
    with Stage(report, "calibration") as st:
        wand = out / "wand"
        rc, tail = _lumocap(["simulate", "--motion", "builtin:wand", "--out", wand,
                             "--cameras", N_CAMERAS, "--seconds", args.wand_seconds,
                             "--noise", 0.1, "--seed", 1], logs / "simulate-wand.log", 600)
        if rc != 0:
            raise RuntimeError(f"simulate builtin:wand failed ({rc}): {tail}")
        true_cal = wand / "ground_truth" / "calibration.toml"
        shutil.copyfile(true_cal, out / "true_calibration.toml")
        _strip_extrinsics(true_cal, out / "intrinsics.toml")
        rc, tail = _lumocap(["calibrate", "wand", "--session", wand, "--rod-length", ROD_M,
                             "--calibration", out / "intrinsics.toml", "--out", out / "wand_cal.toml",
                             "--json", out / "calibrate_wand.json"], logs / "calibrate-wand.log", 600)
        st["wand"] = _read_json(out / "calibrate_wand.json") or {"exit": rc, "output": tail}
        if rc != 0:
            raise RuntimeError(f"calibrate wand failed ({rc}): {tail}")
        tri = out / "triangle"
        rc, tail = _lumocap(["simulate", "--motion", "builtin:triangle", "--out", tri,
                             "--calibration", true_cal, "--seconds", 2, "--noise", 0.1,
                             "--seed", 2], logs / "simulate-triangle.log", 300)
        if rc != 0:
            raise RuntimeError(f"simulate builtin:triangle failed ({rc}): {tail}")
        rc, tail = _lumocap(["calibrate", "floor", "--session", tri, "--triangle", TRIANGLE,
                             "--calibration", out / "wand_cal.toml", "--out", cal_used,
                             "--json", out / "calibrate_floor.json"], logs / "calibrate-floor.log", 300)
        st["floor"] = _read_json(out / "calibrate_floor.json") or {"exit": rc, "output": tail}
        if rc != 0:
            raise RuntimeError(f"calibrate floor failed ({rc}): {tail}")
        st["vs_truth"] = _compare_calibrations(cal_used, true_cal)
    if not report["calibration"]["ok"]:
        failed.append("calibration")
        true_cal = out / "wand" / "ground_truth" / "calibration.toml"
        if true_cal.exists():
            shutil.copyfile(true_cal, cal_used)
            report["calibration"]["used"] = "ground truth (the calibration stage failed)"
        else:
            from .sim.rig import default_rig
            from .calibration import save_calibration

            save_calibration(default_rig(N_CAMERAS), cal_used)
            report["calibration"]["used"] = "default simulated rig (the calibration stage failed)"
    else:
        report["calibration"]["used"] = "lumocap calibrate wand + floor"

    # 2. arm camera recording (frames to replay through a capture node) ---------
    arm_session = out / "arm-sim"
    with Stage(report, "tracking") as st:
        rc, tail = _lumocap(["simulate", "--motion", "builtin:arm", "--out", arm_session,
                             "--seconds", args.seconds + 5, "--seed", 3],
                            logs / "simulate-arm.log", 600)
        if rc != 0:
            raise RuntimeError(f"simulate builtin:arm failed ({rc}): {tail}")
    have_arm = report["tracking"].get("ok", False)
    if not have_arm:
        failed.append("tracking")

    # offline tracking first: it also fills the numba cache the live tracker then loads
    if have_arm:
        with Stage(report, "tracking") as st:
            rc, tail = _lumocap(["track-arm", "--source", f"replay:{arm_session}",
                                 "--background", f"replay:{arm_session}",
                                 "--calibration", arm_session / "ground_truth" / "calibration.toml",
                                 "--arm", arm_session / "arm.toml", "--out", out / "arm.csv",
                                 "--json", out / "track_arm.json"], logs / "track-arm.log", 900)
            st["offline"] = _read_json(out / "track_arm.json") or {"exit": rc, "output": tail}
            if rc != 0:
                raise RuntimeError(f"track-arm failed ({rc}): {tail}")
        if not report["tracking"]["ok"] and "tracking" not in failed:
            failed.append("tracking")


    # 3. live: nodes as processes --------------------------------------------
    # the nodes' kernels compile here, once, into the numba cache the nodes then load: on a
    # fresh install the compile (tens of seconds on 2 busy cores, in each of the five capture
    # nodes at once for the detector) would otherwise fall inside the short live window
    try:
        t_w = time.monotonic()
        warm_node_kernels()
        log.info("detector and reconstruct kernels ready in %.1f s", time.monotonic() - t_w)
    except Exception as e:  # the nodes compile them themselves then
        log.warning("node kernels not precompiled: %s", e)
    names = [f"cam{i + 1}" for i in range(N_CAMERAS)] + [ARM_CAMERA, "reconstruct", "tracker",
                                                          "tracker_control", "synth",
                                                          "synth_command", "recorder"]
    ports = {n: free_port() for n in names}
    # scene time 0 of every simulated camera, far enough ahead for the nodes to start
    epoch_ns = time.time_ns() + int(STARTUP_S * 1e9)
    studio = _write_studio(out, ports, cal_used, arm_session if have_arm else None, args.seconds,
                           epoch_ns)
    session = out / "session"
    procs = Processes(logs)
    live = report.setdefault("capture", {})
    try:
        with Stage(report, "capture") as st:
            procs.start("recorder", "common.cli", ["record", "--config", studio, "--out", session])
            procs.start("reconstruct-node", "reconstruct_node", ["--config", studio])
            procs.start("synth-node", "synth_node", ["--config", studio])
            if have_arm:
                procs.start("tracker-node", "tracker_node", ["--config", studio])
            time.sleep(1.5)  # subscribers connect before the publishers start (slow joiner)
            for i in range(N_CAMERAS):
                procs.start(f"capture-cam{i + 1}", "capture_node",
                            ["--config", studio, "--camera", f"cam{i + 1}"])
            if have_arm:
                # the arm camera replays from its first frame at once: start it only when the
                # tracker listens, or its first frames would go unheard
                st["tracker_ready"] = _wait_status(f"tcp://127.0.0.1:{ports['tracker']}",
                                                   "tracker", STARTUP_S)
                procs.start(f"capture-{ARM_CAMERA}", "capture_node",
                            ["--config", studio, "--camera", ARM_CAMERA])
            endpoints = [f"tcp://127.0.0.1:{ports[n]}" for n in
                         [f"cam{i + 1}" for i in range(N_CAMERAS)] + [ARM_CAMERA, "reconstruct",
                                                                      "tracker", "synth",
                                                                      "recorder"]]
            st["live_seconds"] = args.seconds
            st["epoch_ns"] = epoch_ns
            listen_s = (epoch_ns - time.time_ns()) * 1e-9 + args.seconds + 1.0
            expect = tuple(f"capture-cam{i + 1}" for i in range(N_CAMERAS)) + ("reconstruct",)
            nodes = _collect_status(endpoints, listen_s, expect=expect,
                                    run_s=args.seconds + 2.0, grace_s=60.0)
            report["nodes"] = nodes
            st["died_early"] = procs.dead()
    finally:
        codes = procs.stop([n for n in procs.procs if n.startswith("capture-")])
        time.sleep(1.0)  # let the reconstruct node and the recorder drain
        codes.update(procs.stop())
    live["exit_codes"] = codes
    bad_exit = {n: c for n, c in codes.items() if c not in (0, -signal.SIGINT, 130)}
    if bad_exit:
        live["ok"] = False
        live["error"] = f"nodes exited abnormally: {bad_exit} (logs in {logs})"
    caps = {k: v for k, v in report.get("nodes", {}).items() if v.get("role") == "capture"}
    live["cameras_reporting"] = sorted(caps)
    if caps:
        live["rate_hz"] = {k: round(v["rate_hz"], 2) for k, v in caps.items()}
        live["dropped"] = {k: v["dropped"] for k, v in caps.items()}
    if not live.get("ok", True) or len(caps) < N_CAMERAS:
        live["ok"] = False
        live.setdefault("error", f"only {len(caps)} capture nodes reported status")
        failed.append("capture")

    # 4. offline reconstruction of the recorded session ------------------------
    with Stage(report, "reconstruction") as st:
        gt_src = out / "walk-truth"
        rc, tail = _lumocap(["simulate", "--motion", "builtin:walk", "--out", gt_src,
                             "--calibration", out / "true_calibration.toml"
                             if (out / "true_calibration.toml").exists() else cal_used,
                             "--seconds", args.seconds + 30, "--seed", WALK_SEED],
                            logs / "simulate-walk-truth.log", 900)
        if rc == 0 and (gt_src / "ground_truth").is_dir() and session.is_dir():
            shutil.copytree(gt_src / "ground_truth", session / "ground_truth", dirs_exist_ok=True)
        rc, tail = _lumocap(["reconstruct", "--session", session, "--calibration", cal_used,
                             "--out", out / "walk.c3d", "--json", out / "reconstruct.json"],
                            logs / "reconstruct.log", 900)
        st.update(_read_json(out / "reconstruct.json") or {"exit": rc, "output": tail})
        if rc != 0:
            raise RuntimeError(f"reconstruct failed ({rc}): {tail}")
    if not report["reconstruction"]["ok"]:
        failed.append("reconstruction")

    for name in ("synthesis", "mapping"):
        report[name] = {"ok": None, "status": "not implemented yet: motion models and skeleton "
                                              "mapping arrive with the synthesis issues"}
    if session.is_dir():
        from .sessions import SessionReader

        rd = SessionReader(session)
        report["capture"]["recorded_streams"] = {t: sum(1 for _ in rd.records(t)) for t in rd.topics}
    report["demo"]["wall_s"] = round(time.monotonic() - t_start, 1)
    report["demo"]["failed_stages"] = failed
    (out / "report.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    _write_html(out, report)
    _print_summary(report, out)
    return report if not failed else {**report, "_exit": 1}


def _print_summary(report: dict, out: Path) -> None:
    print(f"lumocap demo: {out}/report.json, {out}/report.html "
          f"({report['demo']['wall_s']} s wall)")
    for name in ("calibration", "capture", "reconstruction", "tracking", "synthesis", "mapping"):
        st = report.get(name, {})
        ok = {True: "ok", False: "FAILED", None: "n/a"}.get(st.get("ok"), "?")
        extra = st.get("error") or st.get("status") or ""
        print(f"  {name:15s} {ok:7s} {extra}")
    for node, s in sorted(report.get("nodes", {}).items()):
        print(f"  node {node:22s} {s['role']:12s} {s['state']:10s} {s['rate_hz']:7.1f} Hz  "
              f"p50 {s['latency_p50_ms']:.2f} ms  p99 {s['latency_p99_ms']:.2f} ms  "
              f"dropped {s['dropped']}  rejected {s['rejected']}  errors {s['errors']}")


def _fig_to_img(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    return f'<img src="data:image/png;base64,{base64.b64encode(buf.getvalue()).decode()}">'


def _write_html(out: Path, report: dict) -> None:
    import html

    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parts = ["<!doctype html><meta charset='utf-8'><title>lumocap demo report</title>",
             "<style>body{font-family:sans-serif;max-width:70em;margin:2em auto}"
             "pre{background:#f4f4f4;padding:1em;overflow:auto}</style>",
             "<h1>lumocap demo report</h1>"]
    nodes = report.get("nodes", {})
    if nodes:
        fig, ax = plt.subplots(1, 2, figsize=(10, 3))
        names = sorted(nodes)
        ax[0].barh(names, [nodes[n]["rate_hz"] for n in names])
        ax[0].set_xlabel("rate (Hz)")
        ax[1].barh(names, [np.nan_to_num(nodes[n]["latency_p99_ms"]) for n in names])
        ax[1].set_xlabel("latency p99 (ms)")
        parts.append("<h2>Nodes</h2>" + _fig_to_img(fig))
        plt.close(fig)
    try:
        from .markers import read_markers

        c3d = out / "walk.c3d"
        if c3d.exists():
            md = read_markers(c3d)
            fig, ax = plt.subplots(figsize=(8, 4))
            t = (md.first_frame + np.arange(len(md.xyz_m))) / md.rate_hz
            for j, lab in enumerate(md.labels[:18]):
                ax.plot(t, md.xyz_m[:, j, 2], lw=0.8, label=lab)
            ax.set_xlabel("time (s)")
            ax.set_ylabel("height z (m)")
            ax.legend(ncol=6, fontsize=6)
            parts.append("<h2>Reconstructed marker heights</h2>" + _fig_to_img(fig))
            plt.close(fig)
    except Exception as e:  # the report must still be written
        parts.append(f"<p>(trajectory plot unavailable: {html.escape(str(e))})</p>")
    for png in sorted(out.rglob("*.png")):
        if png.stat().st_size < 3_000_000:
            rel = png.relative_to(out)
            parts.append(f"<h3>{html.escape(str(rel))}</h3><img src='{html.escape(str(rel))}' "
                         "style='max-width:100%'>")
    parts.append("<h2>report.json</h2><pre>" +
                 html.escape(json.dumps(report, indent=2, default=str)) + "</pre>")
    (out / "report.html").write_text("\n".join(parts))
