"""``lumocap bench reconstruct``: offline throughput, live-step latency, unsynchronized-camera gain.

Rows (SPEC §2):

* ``offline 4cam x 18`` / ``offline 8cam x 40``: ms per frame of the offline
  pipeline (segments + correspondence + triangulation, + labelling for the 18
  markers) against a same-run baseline, the naive per-frame brute force
  (:func:`naive_frame`: every dot pair of every camera pair tested in every
  frame, greedy grouping, no segments), with both implementations' 3-D RMS
  error and ghosts;
* ``live step 4cam x 18``: the live node's per-frame work
  (:class:`~reconstruct_node.live.LiveReconstructor`), p50 and p99;
* ``unsync 4cam offsets<=0.5 frame``: 3-D RMS error against truth with the
  cameras up to half a frame apart, with the 2-D tracks interpolated to studio
  time against without (``gain`` = RMS without / RMS with).

Data: the simulator's walking actor, the default studio rig, projected dots
with 0.1 px noise and body occlusion (:mod:`reconstruct_node.simdots`); 40
markers = the first 40 of the real CMU 07_01 41-marker set when
``../shared/data`` is present (no occlusion model for it), else the 18 plus 22
extra markers at random offsets from body markers.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from common.bench import with_speedup

from .evaluate import evaluate
from .offline import rays_of, reconstruct_frames
from .simdots import project_dots
from .triangulate import refine_nview, triangulate_nview, two_ray_error


def naive_frame(cameras, uv_list, match_error_m: float = 0.007) -> np.ndarray:
    """Brute-force single-frame correspondence: points (P, 3) of one frame.

    Every dot pair of every camera pair is tested by its two-ray error; pairs
    below ``match_error_m`` are merged greedily (best first, one dot per camera
    per point) and each group is triangulated.  No temporal information: the
    ghosts of thesis Fig. B.4 are not suppressed.
    """
    C = len(cameras)
    rays = [rays_of(c, np.asarray(u, float).reshape(-1, 2)) for c, u in zip(cameras, uv_list)]
    centers = [c.center_m for c in cameras]
    cand = []
    for i in range(C):
        for j in range(i + 1, C):
            Di, Dj = rays[i][1], rays[j][1]
            if not len(Di) or not len(Dj):
                continue
            e = two_ray_error(centers[i], Di[:, None], centers[j], Dj[None])
            for a, b in zip(*np.nonzero(e < match_error_m)):
                cand.append((e[a, b], i, int(a), j, int(b)))
    cand.sort()
    group_of: dict = {}
    groups: list[dict] = []
    for _, i, a, j, b in cand:
        ga, gb = group_of.get((i, a)), group_of.get((j, b))
        if ga is None and gb is None:
            groups.append({i: a, j: b})
            group_of[(i, a)] = group_of[(j, b)] = len(groups) - 1
        elif ga is not None and gb is None and j not in groups[ga]:
            groups[ga][j] = b
            group_of[(j, b)] = ga
        elif gb is not None and ga is None and i not in groups[gb]:
            groups[gb][i] = a
            group_of[(i, a)] = gb
    if not groups:
        return np.zeros((0, 3))
    xy = np.full((C, len(groups), 2), np.nan)
    for p, g in enumerate(groups):
        for c, k in g.items():
            xy[c, p] = rays[c][0][k]
    Rt = np.stack([np.hstack([c.R, c.tvec[:, None]]) for c in cameras])
    f = np.array([c.fx for c in cameras])
    X = triangulate_nview(Rt, xy)
    return refine_nview(Rt, xy, X, None, f)


def _extra_markers(xyz18: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 18, n)
    off = rng.normal(0, 0.07, (n, 3))
    return xyz18[:, base] + off[None]


REAL_41 = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "markers_c3d_trc" \
    / "cmu" / "07_01.c3d"


def _data(n_cams: int, seconds: float, n_markers: int = 18, offsets=None):
    from common.sim.actors import make_actor
    from common.sim.rig import default_rig

    xyz = make_actor("builtin:walk", seconds=seconds, rate_hz=60.0, rng=0).xyz_m
    if n_markers > 18 and REAL_41.is_file():
        # the real CMU 41-marker set (first n_markers), 120 Hz taken every other frame
        from common.markers import read_markers

        raw = read_markers(REAL_41).xyz_m[::2, :n_markers]
        xyz = raw - np.array([np.nanmean(raw[..., 0]), np.nanmean(raw[..., 1]), 0.0])
    elif n_markers > 18:
        xyz = np.concatenate([xyz, _extra_markers(xyz, n_markers - 18)], axis=1)
    cams = default_rig(n_cams).cameras
    frames, _ = project_dots(cams, xyz, noise_px=0.1, occlude=n_markers == 18, seed=1,
                             time_offsets_frames=offsets)
    return cams, xyz, frames


def _naive_eval(cams, frames, xyz):
    t0 = time.perf_counter()
    pts = [naive_frame(cams, fr) for fr in frames]
    ms = 1e3 * (time.perf_counter() - t0) / len(frames)
    ghosts, err = 0, []
    for t, P in enumerate(pts):
        if not len(P):
            continue
        d = np.linalg.norm(P[:, None] - xyz[t][None], axis=2)
        dm = np.nanmin(d, axis=1)
        ghosts += int((dm > 0.03).sum())
        err += list(dm[dm <= 0.02])
    rms = float(np.sqrt(np.mean(np.square(err)))) if err else float("nan")
    return ms, rms, ghosts


def _unlabelled_eval(rec, xyz):
    ghosts, err = 0, []
    for t, fr in enumerate(rec.frames):
        if not len(fr.tids):
            continue
        d = np.linalg.norm(fr.xyz_m[:, None] - xyz[t][None], axis=2)
        dm = np.nanmin(d, axis=1)
        ghosts += int((dm > 0.03).sum())
        err += list(dm[dm <= 0.02])
    return float(np.sqrt(np.mean(np.square(err)))) if err else float("nan"), ghosts


def run(quick: bool) -> list[dict]:
    from ._kernels import warm_up

    warm_up()  # numba: compile / load the cache once, outside the timings
    rows = []
    seconds = 3.0 if quick else 8.0
    # offline, 4 cameras x 18 markers, labelled
    cams, xyz, frames = _data(4, seconds)
    t0 = time.perf_counter()
    rec = reconstruct_frames(cams, frames)
    ms = 1e3 * (time.perf_counter() - t0) / len(frames)
    ev = evaluate(rec, xyz, cams, frames)
    b_ms, b_rms, b_ghosts = _naive_eval(cams, frames, xyz)
    rows.append(with_speedup({
        "bench": "reconstruct", "case": "offline 4cam x 18", "impl": "segments+threads+labels",
        "ms": ms, "frames_per_s": 1e3 / ms, "rms_mm": 1e3 * ev["rms_m"],
        "floor_mm": 1e3 * ev["floor_rms_m"], "reconstructed": ev["reconstructed_fraction"],
        "right_labels": ev["right_label_fraction"], "ghosts": ev["ghosts"],
        "baseline_rms_mm": 1e3 * b_rms, "baseline_ghosts": b_ghosts},
        "naive per-frame brute force", b_ms))
    # offline, 8 cameras x 40 markers, unlabelled
    cams8, xyz8, frames8 = _data(8, seconds / 2, 40)
    t0 = time.perf_counter()
    rec8 = reconstruct_frames(cams8, frames8, label=False)
    ms8 = 1e3 * (time.perf_counter() - t0) / len(frames8)
    rms8, g8 = _unlabelled_eval(rec8, xyz8)
    b_ms8, b_rms8, b_g8 = _naive_eval(cams8, frames8, xyz8)
    rows.append(with_speedup({
        "bench": "reconstruct", "case": "offline 8cam x 40", "impl": "segments+threads",
        "ms": ms8, "frames_per_s": 1e3 / ms8, "rms_mm": 1e3 * rms8, "ghosts": g8,
        "baseline_rms_mm": 1e3 * b_rms8, "baseline_ghosts": b_g8},
        "naive per-frame brute force", b_ms8))
    # live step latency, 4 cameras x 18
    from .live import LiveReconstructor

    lr = LiveReconstructor(cams)
    lat, labelled = [], []
    for k, fr in enumerate(frames):
        uv = {c.id: fr[i] for i, c in enumerate(cams)}
        labelled.append(lr.labeller.state.initialized)  # before: the initial frame excluded
        t0 = time.perf_counter()
        lr.step(k, uv)
        lat.append(1e3 * (time.perf_counter() - t0))
    lat = np.array(lat[10:])
    after = np.array(lat)[np.array(labelled[10:])]
    rows.append({"bench": "reconstruct", "case": "live step 4cam x 18",
                 "impl": "LiveReconstructor.step", "ms": float(np.median(lat)),
                 "p99_ms": float(np.percentile(lat, 99)), "max_ms": float(lat.max()),
                 "p99_ms_labelled": float(np.percentile(after, 99)) if after.size else
                 float("nan"), "budget_ms_60hz": 1e3 / 60})
    # unsynchronized cameras: offsets up to half a frame
    off = np.array([0.0, 0.5, -0.35, 0.25])
    cu, xu, fu = _data(4, seconds, offsets=off)
    rec_off = reconstruct_frames(cu, fu, label=False)
    rec_on = reconstruct_frames(cu, fu, label=False, dt_frames=-off)
    rms_off, g_off = _unlabelled_eval(rec_off, xu)
    rms_on, g_on = _unlabelled_eval(rec_on, xu)
    rows.append({"bench": "reconstruct", "case": "unsync 4cam offsets<=0.5 frame",
                 "impl": "2-D tracks interpolated to studio time",
                 "ms": rec_on.timing["ms_per_frame"], "rms_mm": 1e3 * rms_on, "ghosts": g_on,
                 "baseline_impl": "no interpolation",
                 "baseline_ms": rec_off.timing["ms_per_frame"],
                 "speedup": rec_off.timing["ms_per_frame"] / rec_on.timing["ms_per_frame"],
                 "baseline_rms_mm": 1e3 * rms_off, "baseline_ghosts": g_off,
                 "gain": rms_off / rms_on if rms_on > 0 else float("nan"),
                 "points": sum(len(f.tids) for f in rec_on.frames),
                 "baseline_points": sum(len(f.tids) for f in rec_off.frames)})
    return rows


def live_step_phases(seconds: float = 20.0, seed: int = 7, skip: int = 10) -> dict:
    """CPU time (``time.thread_time``) per frame of the live step on the soak's take, by phase.

    The take of ``python -m reconstruct_node.soak --source replay`` (``builtin:walk`` seed 7,
    default 4-camera rig, 0.1 px noise, occlusion) fed in process through
    :class:`~reconstruct_node.live.LiveReconstructor` (no sockets, initial labelling inline).
    Phases: ``tracking`` (2-D segments, every camera), ``table`` (segment table rows),
    ``grouper`` (:meth:`Grouper.step`), ``labeller`` and ``other`` (rays, output, bookkeeping).
    Returns ``{phase: {"p50_ms", "p99_ms", "mean_ms"}}`` over the frames after ``skip``.
    """
    from common.sim.actors import make_actor
    from common.sim.rig import default_rig

    from ._kernels import warm_up
    from .live import LiveReconstructor

    warm_up()
    cams = default_rig(4).cameras
    xyz = make_actor("builtin:walk", seconds=seconds, rate_hz=60.0, rng=seed).xyz_m
    frames, _ = project_dots(cams, xyz, noise_px=0.1, occlude=True, seed=1)
    lr = LiveReconstructor(cams)
    acc = {"tracking": 0.0, "table": 0.0, "grouper": 0.0, "labeller": 0.0}

    def timed(fn, name):
        def run(*a, **kw):
            t0 = time.thread_time()
            try:
                return fn(*a, **kw)
            finally:
                acc[name] += time.thread_time() - t0
        return run

    for tr in lr.trackers:  # step: the generic path; step_pairs: the message dots' path
        tr.step = timed(tr.step, "tracking")
        tr.step_pairs = timed(tr.step_pairs, "tracking")
    lr.table.add = timed(lr.table.add, "table")
    lr.grouper.step = timed(lr.grouper.step, "grouper")
    lr.labeller.step = timed(lr.labeller.step, "labeller")
    rows = []
    for k, fr in enumerate(frames):
        for n in acc:
            acc[n] = 0.0
        t0 = time.thread_time()
        lr.step(k, {c.id: fr[i] for i, c in enumerate(cams)})
        total = time.thread_time() - t0
        rows.append([total] + list(acc.values()) + [total - sum(acc.values())])
    a = 1e3 * np.array(rows[skip:])
    names = ["total"] + list(acc) + ["other"]
    return {n: {"p50_ms": float(np.median(a[:, i])), "p99_ms": float(np.percentile(a[:, i], 99)),
                "mean_ms": float(a[:, i].mean())} for i, n in enumerate(names)}


if __name__ == "__main__":  # python -m reconstruct_node.bench: the live step's phase split
    import os

    res = live_step_phases()
    print(f"live step phases (CPU ms per frame, soak take), load {os.getloadavg()[0]:.1f}")
    for n, v in res.items():
        print(f"  {n:9s} p50 {v['p50_ms']:.3f}  p99 {v['p99_ms']:.3f}  mean {v['mean_ms']:.3f}")
