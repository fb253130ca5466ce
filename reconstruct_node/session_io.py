"""Reading a recorded session's dots into studio frames (offline).

Studio frames are assembled as the live node does: when every camera's
messages carry a trigger (``trigger >= 0``) the studio index is
``frame - trigger``; otherwise by timestamps, ``round((t_ns - t_ref) /
period)``, with ``t_ref`` the studio clock origin (the simulator's
``t0_ns`` when the session records it, else the earliest camera's frame 0).
Without a trigger each camera's median offset from the studio grid is kept
(``dt_frames``) for the optional 2-D interpolation to studio time.
"""
from __future__ import annotations

import numpy as np

from common.errors import InputError
from common.sessions import SessionReader


def load_dots(session, calibration, progress: bool = False) -> dict:
    """Dots of every calibrated camera of ``session`` per studio frame.

    Returns
    -------
    dict with ``cameras`` (list of Camera, calibration order restricted to the
    cameras the session has), ``frames_uv`` (list over T of list over C of
    (N, 2)), ``first_frame`` (studio index of row 0), ``dt_frames`` (C,)
    (studio time minus exposure time, frames; zeros with a trigger),
    ``sync`` (``"trigger"`` or ``"timestamp"``), ``rate_hz``, ``t_ns`` (T,)
    newest capture time per studio frame, ``rejected`` (per topic) and
    ``collisions`` (messages that fell on an occupied studio slot).
    """
    rd = session if isinstance(session, SessionReader) else SessionReader(session)
    rate = rd.rate_hz
    period_ns = 1e9 / rate
    topics = {t.split("/", 1)[1]: t for t in rd.topics_of("dots")}
    cams = [c for c in calibration.cameras if c.id in topics]
    if len(cams) < 2:
        raise InputError(f"session {rd.path}: needs dots of at least 2 calibrated cameras; "
                         f"streams {sorted(topics)}, calibration {calibration.ids}")
    for c in cams:
        if not c.has_extrinsics:
            raise InputError(f"calibration: camera {c.id} has no extrinsics (rvec/tvec)")
    msgs = {}
    for c in cams:
        rows = []
        for m in rd.messages(topics[c.id], "dots"):
            if m["cam"] != c.id:
                continue
            rows.append((int(m["frame"]), int(m["trigger"]), int(m["t_ns"]),
                         np.array(m["dots"][:, :2], float)))
        msgs[c.id] = rows
        if progress:
            import sys
            print(f"reconstruct: read {len(rows)} dots messages of {c.id}", file=sys.stderr,
                  flush=True)
    if not any(msgs.values()):
        raise InputError(f"session {rd.path}: no valid dots messages")
    trig = all(rows and all(r[1] >= 0 for r in rows) for rows in msgs.values())
    sim = rd.meta.get("simulation", {}) if isinstance(rd.meta.get("simulation"), dict) else {}
    if trig:
        idx = {cid: [r[0] - r[1] for r in rows] for cid, rows in msgs.items()}
        dt = np.zeros(len(cams))
        sync = "trigger"
    else:
        origins = [rows[0][2] - rows[0][0] * period_ns for rows in msgs.values() if rows]
        t_ref = float(sim.get("t0_ns", min(origins)))
        idx, dt = {}, np.zeros(len(cams))
        for i, c in enumerate(cams):
            rows = msgs[c.id]
            k = [int(round((r[2] - t_ref) / period_ns)) for r in rows]
            idx[c.id] = k
            if rows:
                dt[i] = float(np.median([(kk * period_ns + t_ref - r[2]) / period_ns
                                         for kk, r in zip(k, rows)]))
        sync = "timestamp"
    lo = min(min(v) for v in idx.values() if v)
    hi = max(max(v) for v in idx.values() if v)
    T = hi - lo + 1
    frames = [[np.zeros((0, 2)) for _ in cams] for _ in range(T)]
    t_ns = np.zeros(T, np.int64)
    collisions = 0
    filled = np.zeros((T, len(cams)), bool)
    for i, c in enumerate(cams):
        for k, r in zip(idx[c.id], msgs[c.id]):
            j = k - lo
            if filled[j, i]:
                collisions += 1
                continue
            filled[j, i] = True
            frames[j][i] = r[3]
            t_ns[j] = max(t_ns[j], r[2])
    return {"cameras": cams, "frames_uv": frames, "first_frame": int(lo), "dt_frames": dt,
            "sync": sync, "rate_hz": rate, "t_ns": t_ns,
            "rejected": {k: v for k, v in rd.rejected.items() if v}, "collisions": collisions}
