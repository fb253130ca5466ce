"""Actors of the simulated studio: ground-truth point trajectories and body capsules.

An :class:`Actor` holds, at the studio rate, the world positions of its bulbs
(``xyz_m (T, M, 3)``, labels) and the capsules that stand for its body
(``cap_a_m``, ``cap_b_m (T, K, 3)``, ``cap_r_m (K,)``), which the renderer uses
for occlusion.  :func:`make_actor` builds one from a motion string:

``builtin:walk``
    A procedural walker: stands, starts, walks straight and curved paths
    between random waypoints on the floor at 0.8-1.4 m/s with step lengths
    varying around 0.6 m, stops (the last steps bring the feet together),
    turns on the spot with small steps, and goes on.  Feet are planted during
    stance (heel rise before lift-off, toe-up at heel strike), the pelvis bobs
    at the step frequency, knees come from two-link inverse kinematics, arms
    swing against the legs.
``builtin:look``
    Standing, looking around: head yaw and pitch, torso following, weight
    shifts.
``builtin:reach``
    Standing, reaching with either arm to random targets in front.
``builtin:wand``
    Two bulbs on a rod (default 1.5 m, labels ``WAND_A`` top, ``WAND_B``
    bottom) carried through the volume, mostly vertical, tilted up to ~35°.
``builtin:triangle``
    Three bulbs lying on the floor (SPEC §4): ``TRI_O`` at the right angle =
    world origin, ``TRI_X`` at (A, 0, 0), ``TRI_Y`` at (0, B, 0); A × B =
    1.5 × 1.0 m by default.
``c3d:PATH``
    Real marker data (:func:`common.markers.read_markers` +
    :func:`~common.markers.to_marker_set`), resampled to the studio rate and
    moved onto the floor (see :func:`c3d_actor`); capsules from the markers.

Body-marker actors give the 18 markers of :data:`common.conventions.MARKERS`.
All randomness comes from the ``rng`` argument: the same seed gives the same
motion in every process.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..conventions import MARKERS, MARKER_INDEX
from ..errors import InputError
from .rig import FLOOR_HALF_X_M, FLOOR_HALF_Y_M

BULB_DIAMETER_M = 0.01  # thesis B.1.2: ML-1483 bulbs, 1 cm
WAND_LABELS = ("WAND_A", "WAND_B")
TRIANGLE_LABELS = ("TRI_O", "TRI_X", "TRI_Y")
BUILTIN = ("walk", "look", "reach", "wand", "triangle")

# --- body dimensions (m) of a 1.75 m actor -----------------------------------
HIP_HALF_W = 0.09       # hip joint centres, lateral
THIGH, SHANK = 0.45, 0.44
ANKLE_H, TOE_H = 0.07, 0.03
FOOT_L = 0.16           # ankle marker to toe marker, horizontal
PELVIS_H = 0.875        # hip joint height standing (legs nearly straight)
TORSO_L = 0.52          # hip-joint line to shoulder line
SHO_HALF_W = 0.155
UPPER_ARM, FOREARM = 0.29, 0.26
NECK_PIVOT = 0.08       # above the shoulder line
STEP_WIDTH = 0.09       # lateral half distance of the footprints

# capsule names, in order; radii in CAPSULE_R
CAPSULES = ("pelvis", "chest", "head", "l_upperarm", "r_upperarm", "l_forearm", "r_forearm",
            "l_thigh", "r_thigh", "l_shank", "r_shank", "l_foot", "r_foot")
CAPSULE_R = np.array([0.11, 0.13, 0.095, 0.045, 0.045, 0.035, 0.035, 0.065, 0.065, 0.045, 0.045,
                      0.035, 0.035])


@dataclass
class Actor:
    """Ground truth of one simulated take.

    Attributes
    ----------
    name : str
        The motion string.
    labels : list of str
        Bulb labels (M,).
    xyz_m : (T, M, 3) ndarray
        World positions at the studio rate (NaN = bulb absent).
    rate_hz : float
    cap_a_m, cap_b_m : (T, K, 3) ndarray
        Capsule axis end points.
    cap_r_m : (K,) ndarray
        Capsule radii.
    capsule_names : list of str
    meta : dict
    """

    name: str
    labels: list[str]
    xyz_m: np.ndarray
    rate_hz: float
    cap_a_m: np.ndarray
    cap_b_m: np.ndarray
    cap_r_m: np.ndarray
    capsule_names: list[str] = field(default_factory=list)
    meta: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.xyz_m.shape[0])

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Markers (M, 3) and capsule ends (K, 3), (K, 3) at time ``t_s`` (linear interpolation,
        clamped to the take)."""
        f = min(max(t_s * self.rate_hz, 0.0), self.n_frames - 1.0)
        i0 = int(math.floor(f))
        i1 = min(i0 + 1, self.n_frames - 1)
        w = f - i0
        if w == 0.0:
            return self.xyz_m[i0], self.cap_a_m[i0], self.cap_b_m[i0]
        lerp = lambda a: a[i0] * (1 - w) + a[i1] * w  # noqa: E731
        return lerp(self.xyz_m), lerp(self.cap_a_m), lerp(self.cap_b_m)


# =============================================================================
# small geometry helpers
# =============================================================================
def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 1e-12, n, 1.0)


def _smooth(x):
    """Minimum-jerk ramp 0→1 of x in [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10 - 15 * x + 6 * x * x)


def _two_link(root, end, l1, l2, pole):
    """Middle joint of a two-link chain from ``root`` to ``end`` (…, 3), bending towards ``pole``."""
    d = end - root
    dist = np.linalg.norm(d, axis=-1, keepdims=True)
    dist_c = np.clip(dist, abs(l1 - l2) + 1e-6, (l1 + l2) * 0.9995)
    u = d / np.where(dist > 1e-9, dist, 1.0)
    a = (l1 * l1 - l2 * l2 + dist_c * dist_c) / (2 * dist_c)
    h = np.sqrt(np.maximum(l1 * l1 - a * a, 0.0))
    p = pole - np.sum(pole * u, axis=-1, keepdims=True) * u
    p = _unit(p)
    return root + a * u + h * p


def _frame_vectors(psi):
    """Forward, left unit vectors (T, 3) of headings ``psi`` (T,)."""
    c, s = np.cos(psi), np.sin(psi)
    z = np.zeros_like(psi)
    return np.stack([c, s, z], -1), np.stack([-s, c, z], -1)


# =============================================================================
# the walker
# =============================================================================
def _plan_root(T: int, dt: float, rng: np.random.Generator, mode: str):
    """Root program: position (T, 2), heading (T,), speed (T,), stepping rate (T,) in steps/s,
    step length (T,).

    ``mode`` "walk" alternates walks along curved paths between random floor waypoints, stops
    and on-the-spot turns; "stand" stays put.
    """
    pos = np.zeros((T, 2))
    psi = np.zeros(T)
    speed = np.zeros(T)
    rate = np.zeros(T)
    step_len = np.full(T, 0.6)
    lim = np.array([FLOOR_HALF_X_M - 0.45, FLOOR_HALF_Y_M - 0.45])
    p = np.array([rng.uniform(-0.4, 0.4), -lim[1] + rng.uniform(0.0, 0.4)])
    h = math.pi / 2 + rng.uniform(-0.3, 0.3)
    t = 0
    if mode == "stand":
        pos[:] = p
        psi[:] = math.pi / 2 + rng.uniform(-0.2, 0.2)
        return pos, psi, speed, rate, step_len
    stand = int(rng.uniform(0.6, 1.2) / dt)
    while t < T:
        # -- stand still -------------------------------------------------------
        n = min(stand, T - t)
        pos[t:t + n], psi[t:t + n] = p, h
        t += n
        if t >= T:
            break
        # -- pick the next waypoint, turn towards it on the spot if it is far round
        for _ in range(20):
            goal = rng.uniform(-lim, lim)
            if np.linalg.norm(goal - p) > 1.8:
                break
        to_goal = math.atan2(goal[1] - p[1], goal[0] - p[0])
        dh = (to_goal - h + math.pi) % (2 * math.pi) - math.pi
        straight = rng.random() < 0.4  # a straight leg: face the goal first, then walk the chord
        if abs(dh) > math.radians(5 if straight else 50):
            turn = dh if straight else dh - math.copysign(math.radians(rng.uniform(10, 30)), dh)
            dur = max(0.8, abs(turn) / math.radians(90.0))
            n = min(int(dur / dt), T - t)
            s = _smooth(np.arange(1, n + 1) / max(n, 1))
            pos[t:t + n] = p
            psi[t:t + n] = h + turn * s
            rate[t:t + n] = 2.0  # small steps while turning
            t += n
            h = h + turn * (s[-1] if n else 0.0)
            if t >= T:
                break
        # -- walk along a curve (cubic Hermite) from p, heading h, to the goal ----
        v_cruise = rng.uniform(0.8, 1.4)
        L_nominal = rng.uniform(0.52, 0.72) * (0.75 + 0.25 * v_cruise / 1.1)
        chord = np.linalg.norm(goal - p)
        end_dir = to_goal + (0.0 if straight else rng.uniform(-0.9, 0.9))
        m0 = chord * np.array([math.cos(h), math.sin(h)])
        m1 = chord * np.array([math.cos(end_dir), math.sin(end_dir)])
        us = np.linspace(0.0, 1.0, 400)
        h00, h10 = 2 * us**3 - 3 * us**2 + 1, us**3 - 2 * us**2 + us
        h01, h11 = -2 * us**3 + 3 * us**2, us**3 - us**2
        curve = (h00[:, None] * p + h10[:, None] * m0 + h01[:, None] * goal + h11[:, None] * m1)
        curve = np.clip(curve, -lim - 0.2, lim + 0.2)
        seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        length = arc[-1]
        # speed profile: ramp up over ~1.5 steps, cruise, ramp down; the distance is walked
        ramp = min(0.9, length / 3)
        s_pos, v_list = 0.0, []
        while s_pos < length and t + len(v_list) < T:
            v = v_cruise * min(1.0, math.sqrt(max(s_pos, 0.0) / ramp) * 0.85 + 0.15,
                               math.sqrt(max(length - s_pos, 0.0) / ramp) * 0.9 + 0.1)
            v *= 1.0 + 0.05 * math.sin(0.7 * (t + len(v_list)) * dt)
            v_list.append(v)
            s_pos += v * dt
        n = len(v_list)
        if n:
            vv = np.asarray(v_list)
            ss = np.minimum(np.cumsum(vv) * dt, length)
            xy = np.stack([np.interp(ss, arc, curve[:, 0]), np.interp(ss, arc, curve[:, 1])], -1)
            d = np.gradient(curve, axis=0)
            tang = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
            hh = np.interp(ss, arc, tang)
            hh += 2 * math.pi * round((h - tang[0]) / (2 * math.pi))  # continuous heading
            pos[t:t + n], psi[t:t + n], speed[t:t + n] = xy, hh, vv
            Lk = L_nominal * (1.0 + 0.08 * np.sin(np.arange(n) * dt * 1.3 + rng.uniform(0, 6)))
            step_len[t:t + n] = Lk
            rate[t:t + n] = np.maximum(vv / Lk, 1.2)
            t += n
            p, h = xy[-1].copy(), float(hh[-1])
        stand = int(rng.uniform(0.5, 1.5) / dt)
    return pos, psi, speed, rate, step_len


def _walker(T: int, rate_hz: float, rng: np.random.Generator, mode: str = "walk",
            upper=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Markers (T, 18, 3) and capsules of the procedural walker (see module docstring)."""
    dt = 1.0 / rate_hz
    pos, psi, speed, srate, step_len = _plan_root(T, dt, rng, mode)
    # --- step phase: integer at each heel strike (odd: left foot, even: right) --------
    phase = np.zeros(T)
    ph = 0.0
    closing = None  # stop: finish up to two closing steps, then hold
    for i in range(T):
        r = srate[i]
        if r <= 0.0:
            if closing is None:
                closing = math.floor(ph) + (2 if ph - math.floor(ph) > 1e-9 else 0)
            if ph < closing:
                ph = min(ph + 2.2 * dt, closing)
        else:
            closing = None
            ph += r * dt
        phase[i] = ph
    # heel strike times of each step k = 1, 2, ... (phase crosses k)
    kmax = int(math.floor(phase[-1]))
    t_axis = np.arange(T) * dt
    strikes = np.interp(np.arange(1, kmax + 1), phase, t_axis) if kmax >= 1 else np.zeros(0)
    fwd, left = _frame_vectors(psi)
    pos3 = np.concatenate([pos, np.zeros((T, 1))], -1)

    def root_at(t):
        i = np.clip(t * rate_hz, 0, T - 1)
        x = np.interp(i, np.arange(T), pos[:, 0])
        y = np.interp(i, np.arange(T), pos[:, 1])
        hh = np.interp(i, np.arange(T), np.unwrap(psi))
        return np.array([x, y, 0.0]), hh

    # footprints: step k lands foot k % 2 (0 left) ahead of the pelvis by half the distance
    # the pelvis covers before the next strike
    n_steps = kmax + 1
    prints = np.zeros((n_steps + 2, 3))
    heads = np.zeros(n_steps + 2)
    t_land = np.zeros(n_steps + 2)
    for k in range(n_steps + 2):
        if k < 2:  # initial stance: both feet under the start position
            p0, h0 = root_at(0.0)
            tk = -1.0
            ahead = p0
        else:
            tk = strikes[k - 2] if k - 2 < len(strikes) else t_axis[-1] + 10.0
            t_next = strikes[k - 1] if k - 1 < len(strikes) else tk + 0.5
            p0, h0 = root_at(tk)
            p1, _ = root_at(min(t_next, tk + 0.6, t_axis[-1]))
            ahead = p0 + 0.55 * (p1 - p0)
        side = 1.0 if k % 2 == 0 else -1.0
        lat = np.array([-math.sin(h0), math.cos(h0), 0.0])
        prints[k] = ahead + side * STEP_WIDTH * lat
        heads[k] = h0
        t_land[k] = tk
    # each step index k >= 2 is phase crossing (k - 1): step list index j = k - 2 ↔ strike j+1.
    # Foot of print k: k % 2.  Foot f plants prints f, f+2, f+4, ...

    ankle = np.zeros((2, T, 3))
    toe = np.zeros((2, T, 3))
    P_HEEL, P_TOE = math.radians(35), math.radians(14)
    alpha0 = math.atan2(TOE_H - ANKLE_H, FOOT_L)
    LV = math.hypot(FOOT_L, TOE_H - ANKLE_H)
    for f in (0, 1):
        ks = np.arange(f, n_steps + 2, 2)
        for i, t in enumerate(t_axis):
            # the last print of foot f landed at or before t
            landed = ks[t_land[ks] <= t + 1e-12]
            kc = landed[-1] if len(landed) else ks[0]
            knext = kc + 2
            fwd_c = np.array([math.cos(heads[kc]), math.sin(heads[kc]), 0.0])
            up = np.array([0.0, 0.0, 1.0])
            swing_start = swing_end = None
            if knext < n_steps + 2 and t_land[knext] < t_axis[-1] + 5:
                t_end = t_land[knext]
                t_other = t_land[knext - 1] if knext - 1 >= 0 else t_end - 0.5
                dur = min(0.8 * (t_end - t_other), 0.6) if t_end > t_other else 0.35
                swing_start, swing_end = t_end - dur, t_end
            base_a = prints[kc] + up * ANKLE_H

            def foot(alpha, fw):
                return LV * (math.cos(alpha) * fw + math.sin(alpha) * up)

            if swing_start is not None and t >= swing_start:
                tau = (t - swing_start) / (swing_end - swing_start)
                fwd_n = np.array([math.cos(heads[knext]), math.sin(heads[knext]), 0.0])
                fw = _unit(fwd_c * (1 - tau) + fwd_n * tau)
                # lift-off pose: heel up about the planted toe
                toe_c = base_a + foot(alpha0, fwd_c)
                a_lo = toe_c - foot(alpha0 - P_HEEL, fwd_c)
                a_land = prints[knext] + up * ANKLE_H
                s = float(_smooth(np.array(tau)))
                a = a_lo * (1 - s) + a_land * s
                a = a + up * (0.085 * math.sin(math.pi * tau) ** 1.5)
                pitch = (-P_HEEL) * (1 - s) + P_TOE * s
                ankle[f, i] = a
                toe[f, i] = a + foot(alpha0 + pitch, fw)
            else:
                # stance: flat, toe-up right after landing, heel rise before lift-off
                pitch = 0.0
                if t_land[kc] > -0.5:
                    since = t - t_land[kc]
                    if since < 0.12:
                        pitch = P_TOE * (1 - since / 0.12)
                if swing_start is not None:
                    # heel rise over the last 40 % of the stance (0.15-0.35 s)
                    roll = min(max(0.4 * (swing_start - max(t_land[kc], 0.0)), 0.15), 0.35)
                    if swing_start - t < roll:
                        pitch = -P_HEEL * (1 - max(swing_start - t, 0.0) / roll) ** 1.5
                if pitch >= 0:  # rolling about the heel (ankle fixed)
                    ankle[f, i] = base_a
                    toe[f, i] = base_a + foot(alpha0 + pitch, fwd_c)
                else:  # rolling about the toe
                    toe_c = base_a + foot(alpha0, fwd_c)
                    ankle[f, i] = toe_c - foot(alpha0 + pitch, fwd_c)
                    toe[f, i] = toe_c
    # --- pelvis ---------------------------------------------------------------------
    vnorm = np.clip(speed / 1.2, 0.0, 1.0)
    bob = 0.03 * vnorm * 0.5 * (1 + np.cos(2 * math.pi * phase))  # lowest at heel strike
    # the left foot lands when the phase crosses an odd integer, the right at even ones
    sway = -0.025 * np.sin(math.pi * phase) * np.clip(srate / 2.0, 0, 1)  # over the stance foot
    yaw_osc = math.radians(6) * np.cos(math.pi * phase) * vnorm  # forward hip goes forward
    pel = pos3.copy()  # the pelvis follows the root, swaying over the stance foot
    pel += sway[:, None] * left
    if upper is not None and "sway_m" in upper:
        pel += upper["sway_m"]
    pel[:, 2] = PELVIS_H - bob - (upper["crouch_m"] if upper is not None and "crouch_m" in upper
                                   else 0.0)
    # --- upper body frame -------------------------------------------------------------
    pel_psi = psi + yaw_osc
    p_fwd, p_left = _frame_vectors(pel_psi)
    # pelvic obliquity: the swing side drops (left stance between odd and even phases)
    obl = (-0.012 * np.sin(math.pi * phase) * vnorm)[:, None] * np.array([0.0, 0.0, 1.0])
    hip_l = pel + HIP_HALF_W * p_left + obl
    hip_r = pel - HIP_HALF_W * p_left - obl
    # the legs cannot be longer than thigh + shank: where a foot is far ahead or behind, the
    # pelvis drops (smoothly: a running max of the needed drop, then a box average >= it)
    reach = 0.995 * (THIGH + SHANK)
    need = np.zeros(T)
    for hip, ank in ((hip_l, ankle[0]), (hip_r, ankle[1])):
        hd2 = np.sum((hip[:, :2] - ank[:, :2]) ** 2, axis=1)
        z_max = ank[:, 2] + np.sqrt(np.maximum(reach * reach - hd2, 0.0))
        need = np.maximum(need, hip[:, 2] - z_max)
    if need.max() > 0:
        w = max(int(round(0.08 * rate_hz)), 1)
        padded = np.pad(need, w, mode="edge")
        dil = np.max(np.lib.stride_tricks.sliding_window_view(padded, 2 * w + 1), axis=1)
        drop = np.convolve(np.pad(dil, w, mode="edge"), np.ones(2 * w + 1) / (2 * w + 1),
                           mode="valid")
        down = drop[:, None] * np.array([0.0, 0.0, 1.0])
        pel, hip_l, hip_r = pel - down, hip_l - down, hip_r - down
    lean = math.radians(4) * vnorm + (upper["lean_rad"] if upper is not None and "lean_rad"
                                      in upper else 0.0)
    tor_psi = psi - 0.8 * yaw_osc + (upper["torso_yaw"] if upper is not None and "torso_yaw"
                                     in upper else 0.0)
    t_fwd, t_left = _frame_vectors(tor_psi)
    up = np.array([0.0, 0.0, 1.0])
    if np.ndim(lean) == 0:
        lean = np.full(T, lean)
    t_up = np.cos(lean)[:, None] * up + np.sin(lean)[:, None] * t_fwd
    t_fwd = np.cos(lean)[:, None] * t_fwd - np.sin(lean)[:, None] * up
    sho_c = pel + TORSO_L * t_up
    sho_l = sho_c + SHO_HALF_W * t_left
    sho_r = sho_c - SHO_HALF_W * t_left
    # --- knees ------------------------------------------------------------------------
    knee_l = _two_link(hip_l, ankle[0], THIGH, SHANK, p_fwd + 0.1 * p_left)
    knee_r = _two_link(hip_r, ankle[1], THIGH, SHANK, p_fwd - 0.1 * p_left)
    # --- arms: swing against the legs (left arm back when the left heel strikes) ------
    amp = math.radians(6) + math.radians(26) * vnorm
    swing_l = amp * np.cos(math.pi * phase)
    swing_r = -amp * np.cos(math.pi * phase)
    arms = {}
    for side, sho, sw, sgn in (("l", sho_l, swing_l, 1.0), ("r", sho_r, swing_r, -1.0)):
        abd = math.radians(7)
        down = -t_up
        d_up = (np.cos(sw)[:, None] * down + np.sin(sw)[:, None] * t_fwd)
        d_up = np.cos(abd) * d_up + np.sin(abd) * sgn * t_left
        elb = sho + UPPER_ARM * d_up
        flex = math.radians(20) + 0.9 * np.maximum(sw, 0.0)  # more flexed when forward
        d_fo = np.cos(flex)[:, None] * d_up + np.sin(flex)[:, None] * t_fwd
        wri = elb + FOREARM * _unit(d_fo)
        if upper is not None and f"{side}_wrist_target" in upper:
            target = upper[f"{side}_wrist_target"]  # (T, 3) or NaN rows = no target
            wgt = upper[f"{side}_reach_w"][:, None]
            tgt = np.where(np.isfinite(target), target, wri)
            wri_t = wri * (1 - wgt) + tgt * wgt
            pole = -t_up + sgn * 0.6 * t_left - 0.3 * t_fwd
            elb = _two_link(sho, wri_t, UPPER_ARM, FOREARM, pole)
            # keep the forearm length exact
            wri = elb + FOREARM * _unit(wri_t - elb)
        arms[side] = (elb, wri)
    # --- head ---------------------------------------------------------------------------
    neck_pivot = sho_c + NECK_PIVOT * t_up
    h_yaw = np.zeros(T) if upper is None or "head_yaw" not in upper else upper["head_yaw"]
    h_pitch = np.zeros(T) if upper is None or "head_pitch" not in upper else upper["head_pitch"]
    h_fwd0, h_left = _frame_vectors(tor_psi + h_yaw)
    h_fwd = np.cos(h_pitch)[:, None] * h_fwd0 - np.sin(h_pitch)[:, None] * up
    h_up = np.cross(h_fwd, h_left)
    head_c = neck_pivot + 0.11 * h_up + 0.01 * h_fwd
    # --- markers (offset out of the capsules, facing forward where the thesis says so) ---
    X = np.zeros((T, len(MARKERS), 3))
    I = MARKER_INDEX
    X[:, I["FHEAD"]] = head_c + 0.115 * h_fwd + 0.03 * h_up
    X[:, I["LHEAD"]] = head_c + 0.20 * h_left + 0.05 * h_up
    X[:, I["RHEAD"]] = head_c - 0.20 * h_left + 0.05 * h_up
    X[:, I["NECK"]] = sho_c - 0.10 * t_fwd + 0.04 * t_up
    X[:, I["LSHO"]] = sho_l + 0.04 * t_up + 0.04 * t_fwd + 0.01 * t_left
    X[:, I["RSHO"]] = sho_r + 0.04 * t_up + 0.04 * t_fwd - 0.01 * t_left
    X[:, I["LELB"]] = arms["l"][0] + 0.06 * t_left
    X[:, I["RELB"]] = arms["r"][0] - 0.06 * t_left
    X[:, I["LWRI"]] = arms["l"][1] + 0.05 * t_left
    X[:, I["RWRI"]] = arms["r"][1] - 0.05 * t_left
    X[:, I["LHIP"]] = hip_l + 0.09 * p_fwd + 0.03 * p_left + 0.07 * up
    X[:, I["RHIP"]] = hip_r + 0.09 * p_fwd - 0.03 * p_left + 0.07 * up
    # knee bulbs on the front of the knee: along the outer bisector of the knee angle
    kdir_l = _unit(_unit(knee_l - hip_l) + _unit(knee_l - ankle[0]) + 0.15 * p_fwd)
    kdir_r = _unit(_unit(knee_r - hip_r) + _unit(knee_r - ankle[1]) + 0.15 * p_fwd)
    X[:, I["LKNE"]] = knee_l + 0.08 * kdir_l + 0.02 * p_left
    X[:, I["RKNE"]] = knee_r + 0.08 * kdir_r - 0.02 * p_left
    X[:, I["LANK"]] = ankle[0] + 0.05 * p_left
    X[:, I["RANK"]] = ankle[1] - 0.05 * p_left
    X[:, I["LTOE"]] = toe[0]
    X[:, I["RTOE"]] = toe[1]
    # --- capsules -------------------------------------------------------------------------
    K = len(CAPSULES)
    A = np.zeros((T, K, 3))
    B = np.zeros((T, K, 3))
    ends = {
        "pelvis": (pel - 0.06 * p_left, pel + 0.06 * p_left),
        "chest": (pel + 0.2 * t_up, sho_c - 0.06 * t_up),
        "head": (head_c - 0.03 * h_up, head_c + 0.03 * h_up),
        "l_upperarm": (sho_l, arms["l"][0]), "r_upperarm": (sho_r, arms["r"][0]),
        "l_forearm": (arms["l"][0], arms["l"][1]), "r_forearm": (arms["r"][0], arms["r"][1]),
        "l_thigh": (hip_l, knee_l), "r_thigh": (hip_r, knee_r),
        "l_shank": (knee_l, ankle[0]), "r_shank": (knee_r, ankle[1]),
        "l_foot": (ankle[0] - 0.02 * up, toe[0] - 0.045 * _unit(toe[0] - ankle[0])),
        "r_foot": (ankle[1] - 0.02 * up, toe[1] - 0.045 * _unit(toe[1] - ankle[1])),
    }
    for k, name in enumerate(CAPSULES):
        A[:, k], B[:, k] = ends[name]
    meta = {"steps": int(kmax), "distance_m": float(np.sum(np.linalg.norm(np.diff(pos, axis=0),
                                                                          axis=1)))}
    return X, A, B, meta


def _look_upper(T, dt, rng):
    """Head and torso program of builtin:look: glances left/right/up/down with holds."""
    yaw = np.zeros(T)
    pitch = np.zeros(T)
    t = 0
    cur_y, cur_p = 0.0, 0.0
    while t < T:
        ny = math.radians(rng.uniform(-70, 70))
        npi = math.radians(rng.uniform(-25, 30))
        dur = int(rng.uniform(0.5, 1.0) / dt)
        hold = int(rng.uniform(0.3, 1.0) / dt)
        s = _smooth(np.arange(1, dur + 1) / dur)
        n = min(dur, T - t)
        yaw[t:t + n] = cur_y + (ny - cur_y) * s[:n]
        pitch[t:t + n] = cur_p + (npi - cur_p) * s[:n]
        t += n
        n = min(hold, T - t)
        yaw[t:t + n], pitch[t:t + n] = ny, npi
        t += n
        cur_y, cur_p = ny, npi
    torso = 0.35 * yaw
    head = yaw - torso
    sway = np.zeros((T, 3))
    tt = np.arange(T) * dt
    sway[:, 0] = 0.02 * np.sin(2 * math.pi * tt / 4.3)
    sway[:, 1] = 0.03 * np.sin(2 * math.pi * tt / 5.1 + 1.0)
    return {"head_yaw": head, "head_pitch": pitch, "torso_yaw": torso, "sway_m": sway}


def _reach_upper(T, dt, rng, start_xy, heading):
    """Arm program of builtin:reach: alternate arms reach to random targets and come back."""
    up = {"l_wrist_target": np.full((T, 3), np.nan), "r_wrist_target": np.full((T, 3), np.nan),
          "l_reach_w": np.zeros(T), "r_reach_w": np.zeros(T), "lean_rad": np.zeros(T),
          "head_pitch": np.zeros(T)}
    fwd = np.array([math.cos(heading), math.sin(heading), 0.0])
    left = np.array([-math.sin(heading), math.cos(heading), 0.0])
    base = np.array([start_xy[0], start_xy[1], 0.0])
    t = int(0.5 / dt)
    while t < T:
        side = "l" if rng.random() < 0.5 else "r"
        sgn = 1.0 if side == "l" else -1.0
        tgt = (base + fwd * rng.uniform(0.35, 0.6) + left * sgn * rng.uniform(-0.05, 0.35)
               + np.array([0, 0, rng.uniform(0.8, 1.6)]))
        go = int(rng.uniform(0.6, 1.0) / dt)
        hold = int(rng.uniform(0.2, 0.6) / dt)
        back = int(rng.uniform(0.6, 1.0) / dt)
        prof = np.concatenate([_smooth(np.arange(1, go + 1) / go), np.ones(hold),
                               1 - _smooth(np.arange(1, back + 1) / back),
                               np.zeros(int(rng.uniform(0.2, 0.6) / dt))])
        n = min(len(prof), T - t)
        up[f"{side}_wrist_target"][t:t + n] = tgt
        up[f"{side}_reach_w"][t:t + n] = prof[:n]
        low = max(0.0, 1.1 - tgt[2])
        up["lean_rad"][t:t + n] = math.radians(8 + 25 * low) * prof[:n]
        up["head_pitch"][t:t + n] = math.radians(20) * prof[:n]
        t += n
    return up


def body_actor(kind: str, seconds: float, rate_hz: float, rng: np.random.Generator) -> Actor:
    """``builtin:walk``, ``builtin:look`` or ``builtin:reach``."""
    T = max(int(round(seconds * rate_hz)), 2)
    dt = 1.0 / rate_hz
    if kind == "walk":
        X, A, B, meta = _walker(T, rate_hz, rng, "walk")
    else:
        # the stand program draws the same numbers whatever the upper-body program is
        sub = np.random.default_rng(rng.integers(2**63))
        pos, psi, *_ = _plan_root(T, dt, np.random.default_rng(sub.integers(2**63)), "stand")
        upper = (_look_upper(T, dt, sub) if kind == "look"
                 else _reach_upper(T, dt, sub, pos[0], psi[0]))
        X, A, B, meta = _walker(T, rate_hz, np.random.default_rng(sub.integers(2**63)), "stand",
                                upper=upper)
    return Actor(f"builtin:{kind}", list(MARKERS), X, rate_hz, A, B, CAPSULE_R.copy(),
                 list(CAPSULES), meta)


def wand_actor(seconds: float, rate_hz: float, rng: np.random.Generator,
               rod_m: float = 1.5) -> Actor:
    """Two bulbs ``rod_m`` apart waved through the volume, mostly vertical (thesis B.1.3)."""
    T = max(int(round(seconds * rate_hz)), 2)
    t = np.arange(T) / rate_hz
    lim = np.array([FLOOR_HALF_X_M - 0.3, FLOOR_HALF_Y_M - 0.3])
    # a smooth random path through the floor: sums of slow sinusoids, plus a slow sweep in y
    c = np.zeros((T, 3))
    for ax in (0, 1):
        for k in range(3):
            f = rng.uniform(0.03, 0.12) * (k + 1)
            c[:, ax] += rng.uniform(0.3, 1.0) / (k + 1) * np.sin(2 * math.pi * f * t
                                                                  + rng.uniform(0, 6.3))
        c[:, ax] = c[:, ax] / max(np.abs(c[:, ax]).max(), 1e-9) * lim[ax]
    c[:, 2] = 1.0 + 0.25 * np.sin(2 * math.pi * 0.13 * t + rng.uniform(0, 6.3))
    tilt = math.radians(35) * np.abs(np.sin(2 * math.pi * 0.07 * t + rng.uniform(0, 6.3)))
    az = 2 * math.pi * 0.05 * t + rng.uniform(0, 6.3)
    d = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], -1)
    top = c + 0.5 * rod_m * d
    bot = c - 0.5 * rod_m * d
    bot[:, 2] = np.maximum(bot[:, 2], 0.08)
    top = bot + rod_m * _unit(top - bot)
    X = np.stack([top, bot], axis=1)
    # the rod itself (1.2 cm), stopping short of the bulbs
    u = _unit(top - bot)
    A = (bot + 0.03 * u)[:, None]
    B = (top - 0.03 * u)[:, None]
    return Actor("builtin:wand", list(WAND_LABELS), X, rate_hz, A, B, np.array([0.006]),
                 ["rod"], {"rod_m": rod_m})


def triangle_actor(seconds: float, rate_hz: float, legs_m=(1.5, 1.0)) -> Actor:
    """Three bulbs on the floor (SPEC §4): right angle at the origin, legs along +X and +Y."""
    a, b = legs_m
    if abs(a - b) < 0.1:
        raise InputError(f"triangle legs {a} x {b} m must differ by at least 0.1 m (SPEC §4)")
    T = max(int(round(seconds * rate_hz)), 2)
    P = np.array([[0.0, 0.0, 0.0], [a, 0.0, 0.0], [0.0, b, 0.0]])
    X = np.broadcast_to(P, (T, 3, 3)).copy()
    return Actor("builtin:triangle", list(TRIANGLE_LABELS), X, rate_hz, np.zeros((T, 0, 3)),
                 np.zeros((T, 0, 3)), np.zeros(0), [], {"legs_m": [a, b]})


# capsules of real marker data: (marker a, marker b, radius); ends pulled in so that the
# markers themselves stay outside
_MARKER_CAPSULES = (("torso", ("LHIP", "RHIP"), ("LSHO", "RSHO"), 0.11),
                    ("head", ("LHEAD", "RHEAD"), ("LHEAD", "RHEAD"), 0.09),
                    ("l_upperarm", ("LSHO",), ("LELB",), 0.04),
                    ("r_upperarm", ("RSHO",), ("RELB",), 0.04),
                    ("l_forearm", ("LELB",), ("LWRI",), 0.035),
                    ("r_forearm", ("RELB",), ("RWRI",), 0.035),
                    ("l_thigh", ("LHIP",), ("LKNE",), 0.06),
                    ("r_thigh", ("RHIP",), ("RKNE",), 0.06),
                    ("l_shank", ("LKNE",), ("LANK",), 0.045),
                    ("r_shank", ("RKNE",), ("RANK",), 0.045),
                    ("l_foot", ("LANK",), ("LTOE",), 0.03),
                    ("r_foot", ("RANK",), ("RTOE",), 0.03))


def capsules_from_markers(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """Approximate body capsules (T, K, 3) x 2 and radii (K,) from 18-marker data (T, 18, 3)."""
    T = X.shape[0]
    K = len(_MARKER_CAPSULES)
    A = np.zeros((T, K, 3))
    B = np.zeros((T, K, 3))
    R = np.zeros(K)
    names = []
    for k, (name, ma, mb, r) in enumerate(_MARKER_CAPSULES):
        a = X[:, [MARKER_INDEX[m] for m in ma]].mean(axis=1)
        b = X[:, [MARKER_INDEX[m] for m in mb]].mean(axis=1)
        if name == "head":
            a = a - np.array([0, 0, 0.02])
            b = b + np.array([0, 0, 0.02])
        else:
            u = _unit(b - a)
            gap = r + 0.02
            L = np.linalg.norm(b - a, axis=-1, keepdims=True)
            g = np.minimum(gap, 0.45 * L)
            a, b = a + g * u, b - g * u
        A[:, k], B[:, k], R[k] = a, b, r
        names.append(name)
    return np.nan_to_num(A, nan=1e6), np.nan_to_num(B, nan=1e6), R, names


def c3d_actor(path: str, rate_hz: float, seconds: float | None = None) -> Actor:
    """Real marker data as an actor.

    The data is mapped to the 18 markers, resampled to ``rate_hz`` and placed on the
    capture floor: rotated about Z by a multiple of 90° so that its longer horizontal extent
    runs along the floor's Y (5 m) axis, then translated so that the centre of the pelvis's
    horizontal bounding box is the world origin.  ``seconds`` (optional) truncates it.
    """
    from ..markers import read_markers, resample, to_marker_set

    md = resample(to_marker_set(read_markers(path)), rate_hz)
    X = md.xyz_m.copy()
    if seconds is not None:
        X = X[: max(int(round(seconds * rate_hz)), 2)]
    pel = 0.5 * (X[:, MARKER_INDEX["LHIP"]] + X[:, MARKER_INDEX["RHIP"]])
    ext = np.nanmax(pel[:, :2], axis=0) - np.nanmin(pel[:, :2], axis=0)
    if ext[0] > ext[1]:
        X = X @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]).T
        pel = 0.5 * (X[:, MARKER_INDEX["LHIP"]] + X[:, MARKER_INDEX["RHIP"]])
    centre = 0.5 * (np.nanmax(pel[:, :2], axis=0) + np.nanmin(pel[:, :2], axis=0))
    X[:, :, :2] -= centre
    A, B, R, names = capsules_from_markers(X)
    return Actor(f"c3d:{path}", list(MARKERS), X, rate_hz, A, B, R, names,
                 {"source": str(path), "source_rate_hz": md.meta.get("rate_hz"),
                  "mapping": md.meta.get("mapping")})


def parse_motion(motion: str) -> tuple[str, str]:
    """``("builtin", name)`` or ``("c3d", path)``; :class:`InputError` otherwise."""
    if not isinstance(motion, str) or ":" not in motion:
        raise InputError(f"--motion {motion!r}: expected builtin:NAME or c3d:PATH")
    kind, arg = motion.split(":", 1)
    if kind == "builtin":
        if arg not in BUILTIN + ("arm",):
            raise InputError(f"--motion {motion!r}: unknown builtin motion (known: "
                             f"{', '.join('builtin:' + b for b in BUILTIN + ('arm',))})")
        return kind, arg
    if kind == "c3d":
        if not arg:
            raise InputError(f"--motion {motion!r}: c3d: needs a file path")
        return kind, arg
    raise InputError(f"--motion {motion!r}: expected builtin:NAME or c3d:PATH")


def make_actor(motion: str, seconds: float = 10.0, rate_hz: float = 60.0, rng=None,
               rod_m: float = 1.5, triangle_m=(1.5, 1.0)) -> Actor:
    """The actor of a motion string (see the module docstring).

    Parameters
    ----------
    motion : str
        ``builtin:walk|look|reach|wand|triangle`` or ``c3d:PATH``.
    seconds : float
        Length of the take (a c3d take is cut to it, never extended).
    rate_hz : float
        Studio rate.
    rng : numpy Generator, int or None
        Randomness (seed or generator).
    """
    if not (seconds > 0 and math.isfinite(seconds)):
        raise InputError(f"seconds must be positive, got {seconds!r}")
    rng = np.random.default_rng(rng)
    kind, arg = parse_motion(motion)
    if kind == "c3d":
        return c3d_actor(arg, rate_hz, seconds)
    if arg in ("walk", "look", "reach"):
        return body_actor(arg, seconds, rate_hz, rng)
    if arg == "wand":
        return wand_actor(seconds, rate_hz, rng, rod_m)
    if arg == "triangle":
        return triangle_actor(seconds, rate_hz, triangle_m)
    raise InputError(f"--motion {motion!r}: builtin:arm is rendered by tracker_node.armsim")
