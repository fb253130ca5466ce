"""The umbrella command ``lumocap`` (SPEC §2).

Each package contributes its subcommands through ``register(subparsers)`` in
its own ``cli`` module, listed in :data:`COMMAND_MODULES`.  ``register`` must
stay cheap: handlers import numba/OpenCV-heavy modules lazily.

A handler returns a JSON-able summary dict (or None); a summary carrying
``"_exit": N`` makes the command exit with N after writing it (a command that
ran to the end but whose result is a failure).  When the command was
given ``--json FILE`` the summary is written there.  Exit status: 0 success,
2 bad arguments or input (:class:`common.errors.InputError`, message names the
file/field at fault), 1 internal failure.
"""
from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
import traceback
from pathlib import Path

from .errors import DeviceError, InputError

COMMAND_MODULES = (
    "common.commands",
    "common.demo",
    "common.sim.cli",
    "capture_node.cli",
    "reconstruct_node.calibration.cli",
    "reconstruct_node.cli",
    "tracker_node.cli",
    "synth_node.cli",
)


def add_json_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", metavar="FILE", help="also write a JSON summary to FILE")


def write_json(path: str | Path, summary: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=2, default=_json_default) + "\n")


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lumocap", description="lumocap: optical motion capture, arm tracking and motion "
        "synthesis on a studio of capture, reconstruct, tracker and synth nodes (SPEC §2).")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name and (name == e.name or name.startswith(e.name + ".")):
                continue  # that package (or its cli module) does not exist yet
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        summary = args.func(args)
    except (InputError, DeviceError) as e:
        print(f"lumocap {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"lumocap {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception:
        traceback.print_exc()
        print(f"lumocap {args.command}: internal error (see traceback above)", file=sys.stderr)
        return 1
    status = 0
    if isinstance(summary, dict):
        status = int(summary.pop("_exit", 0))  # a command that ran but reports failure
    if getattr(args, "json", None) and summary is not None:
        write_json(args.json, summary)
    if isinstance(summary, int):
        return summary
    return status


if __name__ == "__main__":
    sys.exit(main())
