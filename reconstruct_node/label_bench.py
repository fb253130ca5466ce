"""In-process measure of the live labelling step (:meth:`reconstruct_node.label.Labeller.step`).

``python -m reconstruct_node.label_bench [--take soak|bench|all] [--repeat N] [--save F]
[--compare F] [--offline]``

The grouper's output of a take (thread ids, points and merges of every frame) is
recorded once (cached in ``--cache``, default the temp folder: the grouper does not
depend on the labelling) and replayed through a fresh :class:`Labeller` exactly as
:class:`~reconstruct_node.live.LiveReconstructor` drives it (merged threads keep
their label, then ``step``).  Each ``step`` is timed with ``time.thread_time`` (CPU
time of this thread: robust to the other processes of a loaded machine); frames
before the initial labelling (the anatomical search) are left out of the figures.
Per branch (duplicates, new threads, swap tests, statistics) the time of the
labeller's sub-steps is reported when the code has them.

Takes: ``soak`` = the live soak's walk (``builtin:walk`` seed 7, 20 s, default
4-camera rig, 0.1 px noise, occlusion); ``bench`` = ``lumocap bench reconstruct``'s
walk (seed 0, 8 s).  ``--save F`` writes every frame's labels and the events (and
with ``--offline`` the offline ``label_sequence`` result of the same take) so that
``--compare F`` can check another version of the code labels alike.
"""
from __future__ import annotations

import argparse
import os
import pickle
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

TAKES = {"soak": (7, 20.0), "bench": (0, 8.0)}
BRANCHES = ("_dedupe", "_assign_new", "_finish")


def record(take: str, cache_dir: Path) -> list:
    """(tids, xyz_m, merged) of every frame of the take, from the live grouper (cached)."""
    seed, seconds = TAKES[take]
    path = cache_dir / f"lumocap_label_bench_{take}_{seed}_{seconds:g}.pkl"
    if path.is_file():
        with open(path, "rb") as f:
            return pickle.load(f)
    from common.sim.actors import make_actor
    from common.sim.rig import default_rig

    from .live import LiveReconstructor
    from .simdots import project_dots

    cams = default_rig(4).cameras
    xyz = make_actor("builtin:walk", seconds=seconds, rate_hz=60.0, rng=seed).xyz_m
    frames, _ = project_dots(cams, xyz, noise_px=0.1, occlude=True, seed=1)
    lr = LiveReconstructor(cams)
    out = []
    step = lr.grouper.step

    def grab(*a, **k):
        fr = step(*a, **k)
        out.append((np.array(fr.tids, np.int64), np.array(fr.xyz_m, float),
                    [(int(a_), int(b_)) for a_, b_ in fr.merged]))
        return fr

    lr.grouper.step = grab
    lr.labeller.step = lambda t, tids, xyz: np.full(len(tids), -1)  # not needed here
    for k, fr in enumerate(frames):
        lr.step(k, {c.id: fr[i] for i, c in enumerate(cams)})
    with open(path, "wb") as f:
        pickle.dump(out, f)
    return out


def replay(frames: list, branches: bool = False):
    """Labels of every frame, events, per-frame CPU ms and per-branch CPU ms (labelled frames)."""
    from .label import Labeller, LabelRules

    lab_ = Labeller(LabelRules())
    br = {}
    if branches:
        for name in BRANCHES:
            fn = getattr(lab_, name, None)
            if fn is None:
                continue
            acc = br.setdefault(name, [0.0])

            def timed(*a, _fn=fn, _acc=acc, **k):
                t0 = time.thread_time()
                r = _fn(*a, **k)
                _acc[0] += time.thread_time() - t0
                return r

            setattr(lab_, name, timed)
    labels, ms, on = [], [], []
    per_branch = {name: [] for name in br}
    for t, (tids, xyz, merged) in enumerate(frames):
        st = lab_.state
        for keep, gone in merged:  # as LiveReconstructor.step: a merged thread keeps its label
            if gone in st.label_of and keep not in st.label_of:
                st.label_of[keep] = st.label_of.pop(gone)
            else:
                st.label_of.pop(gone, None)
        was = st.initialized
        for acc in br.values():
            acc[0] = 0.0
        t0 = time.thread_time()
        lab = lab_.step(t, tids, xyz)
        ms.append(1e3 * (time.thread_time() - t0))
        on.append(was)
        for name, acc in br.items():
            per_branch[name].append(1e3 * acc[0])
        labels.append(np.array(lab, np.int64))
    on = np.array(on)
    return (labels, list(lab_.state.events), np.array(ms)[on],
            {k: np.array(v)[on] for k, v in per_branch.items()})


def offline_labels(frames: list):
    """``label_sequence`` (the offline labelling) of the recorded take."""
    from .label import label_sequence

    fr = [SimpleNamespace(tids=tids, xyz_m=xyz, merged=merged) for tids, xyz, merged in frames]
    res = label_sequence(fr)
    return res.label_of_point, res.events, res.init_frame


def _same(a_lab, a_ev, b_lab, b_ev) -> tuple[int, int, bool]:
    """(frames whose labels differ, point labels that differ, events equal)."""
    nf = npnt = 0
    for x, y in zip(a_lab, b_lab):
        if len(x) != len(y) or (x != y).any():
            nf += 1
            npnt += int((x != y).sum()) if len(x) == len(y) else len(x)
    nf += abs(len(a_lab) - len(b_lab))
    return nf, npnt, _events_key(a_ev) == _events_key(b_ev)


def _events_key(ev):
    return [tuple(sorted((k, round(v, 9) if isinstance(v, float) else
                          (tuple(v) if isinstance(v, list) else v)) for k, v in e.items()))
            for e in ev]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--take", choices=("soak", "bench", "all"), default="all")
    ap.add_argument("--repeat", type=int, default=3, help="replays per take (figures: min, median)")
    ap.add_argument("--cache", default=tempfile.gettempdir())
    ap.add_argument("--save", help="write labels and events (pickle) to this file")
    ap.add_argument("--compare", help="compare labels and events with this --save file")
    ap.add_argument("--offline", action="store_true", help="also the offline label_sequence")
    args = ap.parse_args(argv)
    takes = list(TAKES) if args.take == "all" else [args.take]
    import reconstruct_node.label as L

    print(f"code: {Path(L.__file__).resolve()}  load: {os.getloadavg()[0]:.2f}", flush=True)
    saved = {}
    for take in takes:
        frames = record(take, Path(args.cache))
        replay(frames[:200])  # warm-up: imports, numba caches
        p50, p99, brs = [], [], []
        for _ in range(max(args.repeat, 1)):
            labels, events, ms, br = replay(frames, branches=True)
            p50.append(np.median(ms))
            p99.append(np.percentile(ms, 99))
            brs.append({k: (float(v.mean()), float(np.percentile(v, 99))) for k, v in br.items()})
        labelled = np.mean([int((x >= 0).sum()) for x in labels])
        print(f"{take}: {len(frames)} frames ({len(ms)} after the initial labelling), "
              f"{labelled:.2f} labelled points per frame, {len(events)} events; "
              f"step CPU ms p50 min/median {min(p50):.3f}/{np.median(p50):.3f}, "
              f"p99 min/median {min(p99):.3f}/{np.median(p99):.3f}, "
              f"mean {ms.mean():.3f}", flush=True)
        for k in brs[0]:
            m = [b[k][0] for b in brs]
            q = [b[k][1] for b in brs]
            print(f"    {k:12s} mean min/median {min(m):.3f}/{np.median(m):.3f} ms, "
                  f"p99 {min(q):.3f}/{np.median(q):.3f} ms")
        saved[take] = {"labels": labels, "events": events}
        if args.offline:
            t0 = time.thread_time()
            saved[take]["offline"] = offline_labels(frames)
            print(f"    offline label_sequence: {time.thread_time() - t0:.2f} s CPU, "
                  f"initial frame {saved[take]['offline'][2]}", flush=True)
    print(f"load: {os.getloadavg()[0]:.2f}")
    if args.save:
        with open(args.save, "wb") as f:
            pickle.dump(saved, f)
    bad = 0
    if args.compare:
        with open(args.compare, "rb") as f:
            ref = pickle.load(f)
        for take, got in saved.items():
            if take not in ref:
                continue
            r = ref[take]
            nf, npnt, ev = _same(r["labels"], r["events"], got["labels"], got["events"])
            print(f"compare {take} live: {nf} frames / {npnt} labels differ, events "
                  f"{'equal' if ev else 'DIFFER'}")
            bad += nf + (not ev)
            if "offline" in r and "offline" in got:
                nf, npnt, ev = _same(r["offline"][0], r["offline"][1], got["offline"][0],
                                     got["offline"][1])
                same_init = r["offline"][2] == got["offline"][2]
                print(f"compare {take} offline: {nf} frames / {npnt} labels differ, events "
                      f"{'equal' if ev else 'DIFFER'}, initial frame "
                      f"{'equal' if same_init else 'DIFFERS'}")
                bad += nf + (not ev) + (not same_init)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
