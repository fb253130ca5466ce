"""``synth-node``: the synthesis node's process shell (SPEC §1, §3).

What exists now: the node's loop, its ``status/synth`` heartbeat, and the REP
command socket with the command schema of SPEC §3 validated in full
(``walk``, ``stand``, ``obstacle``, plus ``status``).  Motion models (thesis
chapters 6-8) and the ``character/`` stream arrive with the synthesis issues;
until a model is loaded, motion commands are answered
``{"ok": false, "error": "no motion model loaded ..."}`` and the node keeps
serving.  Nothing here pretends to synthesize.
"""
from __future__ import annotations

import argparse
import logging
import math
import sys

from common.config import load_config
from common.errors import InputError
from common.transport import Heartbeat, Publisher, Replier, install_signal_handlers

log = logging.getLogger("synth-node")
POLL_MS = 50

#: command -> {key: (type, lo, hi)}; all keys optional unless listed in REQUIRED
COMMANDS = {
    "walk": {"step_m": (float, 0.1, 1.5), "turn_deg_s": (float, -180.0, 180.0),
             "happiness": (float, 0.0, 1.0)},
    "stand": {},
    "obstacle": {"xy_m": (list, 2, 2), "size_m": (list, 2, 2), "height_m": (float, 0.0, 1.5)},
    "status": {},
}
REQUIRED = {"obstacle": ("xy_m", "size_m", "height_m")}


def validate_command(req: dict) -> dict:
    """The command map with its values checked; raises ValueError naming the key."""
    cmd = req.get("cmd")
    if cmd not in COMMANDS:
        raise ValueError(f"unknown cmd {cmd!r} (known: {sorted(COMMANDS)})")
    spec = COMMANDS[cmd]
    for key in REQUIRED.get(cmd, ()):
        if key not in req:
            raise ValueError(f"{cmd}: missing key {key!r}")
    out = {"cmd": cmd}
    for key, value in req.items():
        if key == "cmd":
            continue
        if key not in spec:
            raise ValueError(f"{cmd}: unknown key {key!r} (known: {sorted(spec)})")
        tp, lo, hi = spec[key]
        if tp is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{cmd}: {key} must be a finite number, got {value!r}")
            if not lo <= value <= hi:
                raise ValueError(f"{cmd}: {key} = {value} outside [{lo}, {hi}]")
            out[key] = float(value)
        else:
            if (not isinstance(value, list) or not lo <= len(value) <= hi
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                               and math.isfinite(v) for v in value)):
                raise ValueError(f"{cmd}: {key} must be a list of {lo} finite numbers")
            out[key] = [float(v) for v in value]
    return out


class SynthState:
    """What the node knows: loaded models (none yet), obstacles, last command."""

    def __init__(self, models: list[str]):
        self.models = models
        self.last_command: dict | None = None

    def handle(self, req: dict) -> dict:
        cmd = validate_command(req)
        if cmd["cmd"] == "status":
            return {"ok": True, "models": self.models, "last_command": self.last_command}
        return {"ok": False, "error": "no motion model loaded: the synth node cannot move a "
                                      "character until motion models exist (lumocap train)"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="synth-node", description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True, help="studio.toml")
    ap.add_argument("--publish", help="override [synth] publish")
    ap.add_argument("--command", help="override [synth] command (REP endpoint)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s synth-node %(levelname)s %(message)s")
    try:
        cfg = load_config(args.config)
    except InputError as e:
        print(f"synth-node: error: {e}", file=sys.stderr)
        return 2
    sec = cfg.synth
    stop = install_signal_handlers()
    pub = Publisher(args.publish or sec.publish, bind=sec.bind or None)
    rep = Replier(args.command or sec.command)
    hb = Heartbeat("synth", "synth")
    hb.state = "idle"
    state = SynthState(list(sec.models))
    log.info("serving commands on %s, status on %s", args.command or sec.command, pub.endpoint)

    def handler(req):
        try:
            reply = state.handle(req)
        except ValueError as e:
            hb.reject(e)
            return {"ok": False, "error": str(e)}
        hb.item()
        return reply

    try:
        while not stop.is_set():
            rep.serve_once(handler, timeout_ms=POLL_MS)
            hb.publish_if_due(pub)
    finally:
        hb.state = "stopped"  # the last heartbeat says so, as every node's does
        try:
            pub.send(hb.topic, hb.payload())
        finally:
            rep.close()
            pub.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
