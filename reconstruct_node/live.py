"""Live reconstruction: studio-frame assembly and incremental reconstruction + labelling.

:class:`FrameAssembler` groups the cameras' ``dots`` messages into studio
frames — by trigger-aligned frame counters (``frame - trigger``) when the
messages carry a trigger, otherwise by timestamps, ``round((t_ns - t_ref) /
period)`` with ``t_ref`` the first message's time — and releases a frame when
every camera is in, or when ``wait_ns`` has passed since its first message
arrived (a dead or late camera never stalls the stream).  A message for a
frame already released is counted ``late`` and dropped.

:class:`LiveReconstructor` runs the offline stages incrementally: each frame
extends the 2-D segments, groups them (overlap tests see the past only),
labels threads (:class:`~reconstruct_node.label.Labeller`, initial labelling
at the first frame where all 18 markers are reconstructed) and returns the
``markers`` message fields.  :func:`markers_payload` encodes it (SPEC §3).
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass

import msgpack
import numpy as np

from common.conventions import MARKERS
from common.messages import MAX_MARKERS, MAX_STR, SCHEMA_VERSION, encode, topic

from . import _live_kernels as lk
from ._kernels import _undistort_rays, undistort_args
from .correspond import Grouper, MatchRules, SegmentTable
from .label import Labeller, LabelRules, LabelState
from .offline import RAY_ITERATIONS, rays_of, shift_to_studio_time
from .segments import SegmentRules, SegmentTracker

_F4, _F8, _I8 = np.dtype(np.float32), np.dtype(np.float64), np.dtype(np.int64)
_M = len(MARKERS)


#: live (async_init): frames in a row with fewer than half of >= 9 points labelled before the
#: labelling starts again from the anatomical search (2 s at 60 Hz)
RELABEL_FRAMES = 120


class FrameAssembler:
    """Studio frames from per-camera messages.

    Parameters
    ----------
    cam_ids : list of str
    rate_hz : float
    sync : ``"trigger"``, ``"timestamp"`` or ``"auto"`` (trigger when a message has one)
    wait_ms : float
        Longest wait for the missing cameras of a frame after its first message.
    tolerance_ms : float
        Timestamp mode: a message farther than this from the studio grid is
        counted ``off_grid`` (still placed on the nearest slot).
    """

    def __init__(self, cam_ids, rate_hz: float, sync: str = "auto", wait_ms: float = 30.0,
                 tolerance_ms: float = 4.0):
        if sync not in ("trigger", "timestamp", "auto"):
            raise ValueError(f"sync must be trigger|timestamp|auto, got {sync!r}")
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.cam_ids = list(cam_ids)
        self.index = {c: i for i, c in enumerate(self.cam_ids)}
        self.period_ns = 1e9 / rate_hz
        self.sync = sync
        self.wait_ns = wait_ms * 1e6
        self.tol_ns = tolerance_ms * 1e6
        self.t_ref: float | None = None
        self.pending: dict[int, dict] = {}  # studio index -> {"first": ns, "msgs": {cam: msg}}
        self.next_index: int | None = None  # smallest index not yet released
        self.counters = {"late": 0, "duplicate": 0, "off_grid": 0, "incomplete": 0,
                         "unknown_camera": 0}
        self.arrival_ns: dict[int, tuple] = {}  # released frame -> (first, last arrival, busy,
        #                                           release) ns, latency breakdown
        self.newest: dict[str, int] = {}  # camera -> newest studio index it delivered
        # running mean of each camera's offset from the grid (frames), timestamp mode: Python
        # floats (numpy's per-element updates cost more than the arithmetic), offset_frames
        # the array
        self.offsets: list[float] = [0.0] * len(self.cam_ids)
        self._n_off = [0.0] * len(self.cam_ids)

    @property
    def offset_frames(self) -> np.ndarray:
        """Each camera's mean offset from the studio grid (C,), frames (timestamp mode)."""
        return np.array(self.offsets)

    def studio_index(self, msg: dict) -> int:
        if (self.sync == "trigger" or (self.sync == "auto" and msg["trigger"] >= 0)) \
                and msg["trigger"] >= 0:
            return int(msg["frame"] - msg["trigger"])
        t = float(msg["t_ns"])
        if self.t_ref is None:
            self.t_ref = t
        k = int(round((t - self.t_ref) / self.period_ns))
        off = t - (self.t_ref + k * self.period_ns)
        if abs(off) > self.tol_ns:
            self.counters["off_grid"] += 1
        i = self.index[msg["cam"]]
        n = self._n_off[i] = self._n_off[i] + 1.0
        o = self.offsets
        o[i] += (off / self.period_ns - o[i]) / n
        return k

    def add(self, msg: dict, now_ns: int, busy_ns: int = 0) -> None:
        """One camera message read at ``now_ns``; ``busy_ns``: how long the reader had been
        busy when it read it (kept for the frame's newest message, latency breakdown)."""
        cam = msg["cam"]
        if cam not in self.index:
            self.counters["unknown_camera"] += 1
            return
        k = self.studio_index(msg)
        if self.next_index is not None and k < self.next_index:
            self.counters["late"] += 1
            return
        slot = self.pending.setdefault(k, {"first": now_ns, "msgs": {}})
        if cam in slot["msgs"]:
            self.counters["duplicate"] += 1
            return
        slot["msgs"][cam] = msg
        slot["last"] = now_ns  # arrival of the newest message (latency breakdown)
        slot["busy"] = busy_ns
        if k > self.newest.get(cam, k - 1):
            self.newest[cam] = k

    def ready(self, now_ns: int) -> list[tuple[int, dict]]:
        """Frames to process now, in order: complete ones, those whose every missing camera has
        already delivered a later frame (a camera's messages arrive in order, so the missing
        one was dropped at the source: waiting longer cannot complete it), and those waited
        for ``wait_ms`` (a silent camera)."""
        out = []
        while self.pending:
            k = min(self.pending)
            slot = self.pending[k]
            complete = len(slot["msgs"]) == len(self.cam_ids)
            passed = not complete and all(
                c in slot["msgs"] or self.newest.get(c, -1 << 62) > k for c in self.cam_ids)
            if complete or passed or now_ns - slot["first"] >= self.wait_ns:
                if not complete:
                    self.counters["incomplete"] += 1
                del self.pending[k]
                self.next_index = k + 1
                # first and last arrival, the reader's busy time at the last, release
                self.arrival_ns[k] = (slot["first"], slot.get("last", slot["first"]),
                                      slot.get("busy", 0), now_ns)
                out.append((k, slot["msgs"]))
            else:
                break
        return out


@dataclass
class LiveFrame:
    frame: int
    xyz_m: np.ndarray  # (18, 3)
    residual_m: np.ndarray  # (18,)
    support: np.ndarray  # (18,)
    unlabeled_m: np.ndarray  # (K, 3)
    t_ns: int  # newest contributing capture time
    n_cameras: int


def _anatomy_job(xyz: np.ndarray, start_pose: str, max_missing: int = 0
                 ) -> tuple[np.ndarray, float]:
    """The initial-labelling search (:func:`~reconstruct_node.label.anatomy_labels`), in a worker."""
    from .label import anatomy_labels

    return anatomy_labels(xyz, start_pose, max_missing)


class _DeferredLabeller(Labeller):
    """A :class:`Labeller` whose anatomical search runs in the owner's worker process.

    ``Labeller.step`` keeps deciding when to try (its throttling, full frames and frames
    with gaps); a try only submits the search and fails for now.  The owner applies the
    answer later through ``Labeller.try_init(..., result=...)`` — the same logic.
    """

    def __init__(self, owner, *args, **kw):
        super().__init__(*args, **kw)
        self._owner = owner

    def try_init(self, t, tids, xyz, confirmed=False, result=None) -> bool:
        if result is not None:
            return super().try_init(t, tids, xyz, confirmed, result)
        self._owner._submit(t, tids, xyz, confirmed)
        return False


def _orphan_watch(parent: int) -> None:
    """In the labelling worker: exit when the node that started it is gone (a SIGKILLed node
    must not leave a worker behind; systemd's cgroup would reap it, a shell would not)."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(0)


def _worker_init() -> None:
    import threading

    threading.Thread(target=_orphan_watch, args=(os.getppid(),), name="orphan-watch",
                     daemon=True).start()
    try:
        # the worker must not take the CPU from the frame loop, nor starve behind the capture
        # nodes (its answer must come while the threads it labels live): niceness 2
        os.nice(max(0, -os.nice(0)) + 2)
    except OSError:
        pass


class LiveReconstructor:
    """Incremental reconstruction and labelling, one studio frame at a time.

    ``async_init``: the initial (anatomical) labelling search, tens of ms, runs in a
    worker process instead of on the frame that qualifies for it: the frame is
    published unlabelled at once and the labels found for its threads are applied
    when the worker answers (a few frames later; threads merged meanwhile are
    followed).  Off (the default: tests, offline-like use) the search runs inline
    through :meth:`Labeller.step` as before.  The labelling logic is the same.
    """

    def __init__(self, cameras, seg_rules: SegmentRules | None = None,
                 match_rules: MatchRules | None = None, label_rules: LabelRules | None = None,
                 start_pose: str = "auto", interpolate: bool = False,
                 keep_frames: int = 600, async_init: bool = False):
        self.cameras = list(cameras)
        self.ids = [c.id for c in self.cameras]
        self._sid = [0]
        self.trackers = [SegmentTracker(seg_rules, self._sid) for _ in self.cameras]
        self.table = SegmentTable()
        self.grouper = Grouper(self.cameras, match_rules, self.table)
        self.labeller = (_DeferredLabeller(self, label_rules, start_pose=start_pose) if async_init
                         else Labeller(label_rules, start_pose=start_pose))
        self.interpolate = interpolate
        self.keep_frames = keep_frames
        self.t = -1
        self.start_pose = start_pose
        self._pool = None
        self._job = None  # (frame, tids, xyz, confirmed, future) of the running search
        self._merged_since: dict[int, int] = {}  # gone -> keep, while a job runs
        self._poor = 0  # frames in a row with most points unlabelled (async_init recovery)
        self._ahead: dict[int, tuple] = {}  # camera index -> (uv, sids, xy, d), prepare()
        self._ahead_frame: int | None = None
        # each camera's undistortion arguments (rays_of's own), taken once like the grouper's
        # projections
        self._ray_args = [undistort_args(c) for c in self.cameras]
        lk.warm_up()
        if async_init:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"),
                                             initializer=_worker_init)
            # start the worker and import its modules now (start-up), not on the first
            # qualifying frame
            self._pool.submit(_anatomy_job, np.zeros((len(MARKERS), 3)),
                              start_pose).result(timeout=300)

    def close(self) -> None:
        """Stop the initial-labelling worker (async_init)."""
        if self._pool is not None:
            # the worker is stopped, not waited for: a node must exit at once on SIGINT/SIGTERM
            # even while a search (or the worker's own start-up) is running
            procs = list(getattr(self._pool, "_processes", {}).values())
            self._pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                p.terminate()
            for p in procs:
                p.join(2.0)
                if p.is_alive():
                    p.kill()
            self._pool = None

    def _watch_labels(self, t: int, lab: np.ndarray) -> None:
        """Live recovery (async_init): once labelled, if for ``RELABEL_FRAMES`` frames in a row
        fewer than half of the points (at least 9) carry a label (threads broken by a burst of
        dropped or skipped frames, whose successors the distance statistics cannot place yet),
        start the labelling again from the anatomical search."""
        st = self.labeller.state
        if not st.initialized:
            self._poor = 0
            return
        P = len(lab)
        if P >= len(MARKERS) // 2 and int((lab >= 0).sum()) < P // 2:
            self._poor += 1
        else:
            self._poor = 0
        if self._poor >= RELABEL_FRAMES:
            events = st.events
            self.labeller.state = LabelState()
            self.labeller.state.events = events
            self.labeller.state.events.append({"frame": int(t), "event": "initial_again",
                                               "labelled": int((lab >= 0).sum()), "points": P})
            self.labeller._swap_run[:] = 0
            self.labeller._last_try = self.labeller._last_try_full = None
            self.labeller._pending = None
            self.labeller._foot_ev.clear()
            self._poor = 0

    def _submit(self, t: int, tids, xyz, confirmed: bool) -> None:
        """Start the anatomical search of frame t in the worker (one at a time)."""
        if self._job is not None:
            return
        self._merged_since.clear()
        fut = self._pool.submit(_anatomy_job, np.array(xyz, copy=True), self.start_pose,
                                int(self.labeller.rules.init_missing))
        self._job = (int(t), np.array(tids, copy=True), np.array(xyz, copy=True),
                     bool(confirmed), fut)

    def _apply_answer(self, t: int, merged: list) -> None:
        """Apply a finished search to the threads of its frame (followed through merges)."""
        for keep, gone in merged:
            self._merged_since[gone] = keep
        if self._job is None or not self._job[4].done():
            return
        t0, tids0, xyz0, confirmed, fut = self._job
        self._job = None
        st = self.labeller.state
        try:
            res = fut.result()
        except Exception as e:  # a failed search is a failed attempt, never fatal
            st.events.append({"frame": t0, "event": "initial_failed", "error": str(e)[:200]})
            return
        tids = []
        for u in tids0.tolist():
            while u in self._merged_since:
                u = self._merged_since[u]
            tids.append(u)
        self._merged_since.clear()
        if not self.labeller.try_init(t0, np.array(tids, np.int64), xyz0, confirmed, res):
            return
        alive = self.grouper.members
        if any(u not in alive for u in st.label_of):
            # some labelled threads ended before the answer came: the labeller would start
            # with missing labels and no statistics; try again on the next qualifying frame
            n = sum(1 for u in st.label_of if u in alive)
            st.label_of.clear()
            st.initialized = False
            self.labeller._last_try = self.labeller._last_try_full = None
            st.events.append({"frame": t0, "event": "initial_stale", "alive": n,
                              "applied_frame": int(t)})
            return
        st.events[-1]["applied_frame"] = int(t)

    def _camera_part(self, c: int, uv, t: int):
        """The 2-D part of a step for camera c: its segments, rays, and the table rows."""
        if (type(uv) is np.ndarray and uv.ndim == 2 and uv.shape[1] >= 2
                and (uv.dtype == _F4 or uv.dtype == _F8) and uv.flags.c_contiguous):
            # the message's dots (or any float array): pixel pairs and their finiteness in one
            # kernel, the tracker and undistortion kernels without their wrappers' conversions
            # (the same arrays and the same arguments as the generic path below)
            uv2, finite = lk.uv_pairs(uv)
            s = self.trackers[c].step_pairs(uv2, finite)
            xy, d = _undistort_rays(uv2, *self._ray_args[c], RAY_ITERATIONS)
        else:
            uv = np.zeros((0, 2)) if uv is None else np.asarray(uv, float).reshape(len(uv), -1)[:, :2]
            s = self.trackers[c].step(uv)
            xy, d = rays_of(self.cameras[c], uv)
        self.table.add(t, c, s, xy, d)
        return s, xy, d

    def prepare(self, frame: int, uv_by_cam: dict) -> int:
        """Do the 2-D part of the next :meth:`step` (of ``frame``) ahead, while the node waits
        for the frame's other cameras: for the cameras in ``uv_by_cam``, in camera order and
        only as far as it goes unbroken (camera c after 0..c-1: segment ids and table order
        stay those of :meth:`step`, so the output is identical).  The caller must then step
        ``frame`` next, with the same arrays for these cameras.  Returns how many cameras
        are done."""
        if self._ahead and self._ahead_frame != frame:
            raise RuntimeError(f"frame {self._ahead_frame} is prepared, not {frame}")
        self._ahead_frame = frame
        c = len(self._ahead)
        while c < len(self.cameras) and self.cameras[c].id in uv_by_cam:
            uv = uv_by_cam[self.cameras[c].id]
            self._ahead[c] = (uv, *self._camera_part(c, uv, self.t + 1))
            c += 1
        return c

    @property
    def prepared_frame(self) -> int | None:
        """The frame whose cameras :meth:`prepare` did (some of), None when none."""
        return self._ahead_frame if self._ahead else None

    def step(self, frame: int, uv_by_cam: dict, dt_frames=None, t_ns: int = 0) -> LiveFrame:
        """Reconstruct one studio frame.

        Parameters
        ----------
        frame : int
            Studio frame index (reported as is).
        uv_by_cam : dict cam id -> (N, 2|3) ndarray
            Dots of the cameras that delivered this frame (others: none).
        dt_frames : (C,) array, optional
            Studio time minus each camera's exposure time (frames), used when
            ``interpolate`` is on.
        t_ns : int
            Newest contributing capture time.
        """
        self.t += 1
        t = self.t
        ahead = self._ahead
        if ahead and self._ahead_frame != frame:
            raise RuntimeError(f"cameras of frame {self._ahead_frame} were prepared, "
                               f"frame {frame} stepped")
        sids, xys, ds = [], [], []
        for c, cam in enumerate(self.cameras):
            uv = uv_by_cam.get(cam.id)
            if c in ahead:
                done_uv, s, xy, d = ahead[c]
                if uv is not done_uv:
                    raise RuntimeError(f"camera {cam.id} of frame {frame} was prepared with "
                                       "other dots")
            else:
                s, xy, d = self._camera_part(c, uv, t)
            sids.append(s)
            xys.append(xy)
            ds.append(d)
        ahead.clear()
        if self.interpolate and dt_frames is not None:
            xys, ds = shift_to_studio_time(self.table, sids, xys, ds, self.cameras, dt_frames, t)
        fr = self.grouper.step(t, sids, xys, ds)
        st = self.labeller.state
        for keep, gone in fr.merged:  # a merged thread keeps its label
            if gone in st.label_of and keep not in st.label_of:
                st.label_of[keep] = st.label_of.pop(gone)
            else:
                st.label_of.pop(gone, None)
        if self._pool is not None and not st.initialized:
            self._apply_answer(t, fr.merged)
        lab = self.labeller.step(t, fr.tids, fr.xyz_m)
        if self._pool is not None:
            self._watch_labels(t, lab)
        M = len(MARKERS)
        xyz = np.full((M, 3), np.nan)
        res = np.full(M, np.nan)
        sup = np.zeros(M, np.int64)
        ok = lab >= 0
        xyz[lab[ok]] = fr.xyz_m[ok]
        res[lab[ok]] = fr.residual_m[ok]
        sup[lab[ok]] = fr.support[ok]
        if t % 120 == 0 and t > self.keep_frames:
            self.grouper.forget_before(t - self.keep_frames)
        return LiveFrame(frame, xyz, res, sup, fr.xyz_m[~ok].reshape(-1, 3), t_ns,
                         sum(1 for c in self.ids if c in uv_by_cam))


def _packed_parts() -> dict:
    """The constant msgpack bytes of a ``markers`` map as :func:`~common.messages.encode`
    packs it (keys in :func:`~common.messages.build` order: the common keys, then the
    fields as :func:`markers_payload` passes them), between the values that change."""
    pk = msgpack.Packer(use_bin_type=True).pack
    M = len(MARKERS)

    def arr(key, dtype, shape=None):  # up to the data bytes (or the shape when it varies)
        head = pk(key) + b"\x83" + pk("dtype") + pk(dtype) + pk("shape")
        return head + (pk(list(shape)) + pk("data") if shape is not None else b"")

    return {"head": b"\x8c" + pk("v") + pk(SCHEMA_VERSION) + pk("kind") + pk("markers")
            + pk("src"), "seq": pk("seq"), "t_ns": pk("t_ns"), "frame": pk("frame"),
            "labels": pk("labels") + pk(list(MARKERS)), "xyz": arr("xyz_m", "<f4", (M, 3)),
            "res": arr("residual_m", "<f4", (M,)), "sup": arr("support", "<u2", (M,)),
            "unl": arr("unlabeled_m", "<f4"), "data": pk("data"), "lat": pk("latency_ns"),
            "pack": pk}


_PARTS = _packed_parts()


def markers_payload(fr: LiveFrame, src: str, seq: int, now_ns: int | None = None) -> bytes:
    """The ``markers`` message of a frame (SPEC §3), ``latency_ns`` = now - newest capture.

    The node builds every field itself, so for the usual frame (float64 and int64 arrays of
    the right shapes, the unlabelled points finite) the generic validation (~0.1 ms a frame,
    most of the encode) is replaced by the checks its construction leaves open: one kernel
    makes the wire dtypes and msgpack's packer the values between the constant parts of the
    map, the same bytes as :func:`encode` (tested).  Anything else goes through the validated
    :func:`encode`, which raises the usual :class:`~common.messages.MessageError`.
    """
    now = time.time_ns() if now_ns is None else now_ns
    M = len(MARKERS)
    X, R, S, U = fr.xyz_m, fr.residual_m, fr.support, fr.unlabeled_m
    t_ns = int(fr.t_ns)
    frame = int(fr.frame)
    lat = int(now - fr.t_ns)
    if (type(X) is np.ndarray and type(R) is np.ndarray and type(S) is np.ndarray
            and type(U) is np.ndarray and X.dtype == _F8 and R.dtype == _F8 and S.dtype == _I8
            and U.dtype == _F8 and X.shape == (M, 3) and R.shape == (M,) and S.shape == (M,)
            and U.ndim == 2 and U.shape[1] == 3 and len(U) <= MAX_MARKERS
            and X.flags.c_contiguous and R.flags.c_contiguous and S.flags.c_contiguous
            and U.flags.c_contiguous and 0 <= t_ns < 2**63 and -(2**63) <= frame < 2**63
            and -(2**63) <= lat < 2**63 and type(src) is str and len(src) <= MAX_STR
            and type(seq) is int and 0 <= seq <= 2**64 - 1):
        x4, r4, s2, u4, finite = lk.markers_arrays(X, R, S, U)
        if finite:
            P = _PARTS
            pk = P["pack"]
            return b"".join((P["head"], pk(src), P["seq"], pk(seq), P["t_ns"], pk(t_ns),
                             P["frame"], pk(frame), P["labels"], P["xyz"], pk(x4.tobytes()),
                             P["res"], pk(r4.tobytes()), P["sup"], pk(s2.tobytes()), P["unl"],
                             pk([len(u4), 3]), P["data"], pk(u4.tobytes()), P["lat"], pk(lat)))
    # anything else (other dtypes or layouts, a non-finite unlabelled point): the validated
    # encode, which raises MessageError naming what is off
    return encode("markers", src, seq, t_ns, frame=frame, labels=list(MARKERS),
                  xyz_m=X.astype("<f4"), residual_m=R.astype("<f4"),
                  support=np.clip(S, 0, 65535).astype("<u2"), unlabeled_m=U.astype("<f4"),
                  latency_ns=lat)


def markers_topic(studio: str) -> str:
    return topic("markers", studio)
