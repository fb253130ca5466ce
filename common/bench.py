"""``lumocap bench``: the registry of benchmarks and the table they print.

Each benchmark module exposes ``run(quick: bool) -> list[dict]``, one row per
measured case with at least ``bench``, ``case``, ``impl``, ``ms`` (median per
item) and, for same-run comparisons, ``baseline_impl``, ``baseline_ms`` and
``speedup`` (= baseline_ms / ms).  Extra keys (``floor_ms``, ``per_s``,
accuracy figures) are printed too.
"""
from __future__ import annotations

import importlib
import statistics
import time
from typing import Callable

#: bench name -> module providing run(quick)
BENCHES = {
    "spine": "common.bench_spine",
    "detect": "capture_node.bench",
    "calibrate": "reconstruct_node.calibration.bench",
    "reconstruct": "reconstruct_node.bench",
    "track": "tracker_node.bench",
    "synth": "synth_node.bench",
}


def available() -> list[str]:
    out = []
    for name, mod in BENCHES.items():
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name and (mod == e.name or mod.startswith(e.name + ".")):
                continue
            raise
        out.append(name)
    return out


def time_median_ms(fn: Callable[[], object], repeat: int, number: int = 1,
                   warmup: int = 1) -> float:
    """Median over ``repeat`` runs of the time per call of ``fn`` (ms), ``number`` calls a run."""
    for _ in range(warmup):
        fn()
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        runs.append((time.perf_counter() - t0) / number * 1e3)
    return statistics.median(runs)


def with_speedup(row: dict, baseline_impl: str, baseline_ms: float) -> dict:
    row["baseline_impl"] = baseline_impl
    row["baseline_ms"] = baseline_ms
    row["speedup"] = baseline_ms / row["ms"] if row["ms"] > 0 else float("inf")
    return row


def _fmt(v) -> str:
    if isinstance(v, float):
        if v == 0 or 0.01 <= abs(v) < 1e5:
            return f"{v:.4g}" if abs(v) < 1 else f"{v:.4g}"
        return f"{v:.3e}"
    return str(v)


def format_table(rows: list[dict]) -> str:
    if not rows:
        return "(no rows)"
    keys = ["bench", "case", "impl", "ms"]
    for r in rows:
        for k in r:
            if k not in keys:
                keys.append(k)
    cells = [[_fmt(r.get(k, "")) for k in keys] for r in rows]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    lines = ["  ".join(k.ljust(w) for k, w in zip(keys, widths)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in cells]
    return "\n".join(lines)


def run(names: list[str], quick: bool) -> list[dict]:
    rows: list[dict] = []
    for name in names:
        mod = importlib.import_module(BENCHES[name])
        got = mod.run(quick)
        print(format_table(got), flush=True)
        print(flush=True)
        rows.extend(got)
    return rows
