"""``builtin:arm``: the synthetic arm camera of the thesis's set-up, rendered.

A seated person's right arm (upper arm in a light sleeve, bare forearm, open
hand), torso and head in front of a textured dark wall and table, seen by a
640×480 camera 1.3 m from the shoulder and tilted 30° down (thesis Fig. 3.8).
The renderer is *not* the tracker's contour approximation: each limb is a
dense chain of spheres whose radii follow the cones (projected exactly as the
conics they are), the hand a flat plate facing the camera, the image is
rendered undistorted and then warped through the camera's distortion, with
optional loose-clothing deformation, a slow lighting drift, cast shadows on
the table and per-pixel noise.

Trajectories (all start in the arm's known pose ``theta0_rad`` and hold it
for ``HOLD_S``): ``rectangle`` (the hand tip traces a 15 × 20 cm rectangle
on the tabletop at 3 cm/s, thesis §3.1), ``reach`` (minimum-jerk reaches
between workspace targets, each revisited), ``wave`` (side to side over
30 cm at 1.5 Hz), ``cross`` (the left arm sweeps across in front of the
right arm) and ``occlusion`` (a board covers the whole arm for 0.4 s).

Session layout written by :func:`write_arm_session` (SPEC §4):

* ``session.toml``; ``calibration.toml`` (copy);
* ``frame.arm.msgpack`` — stream ``frame/arm``: the frames with the person,
  encoding ``ycrcb8`` (H×W×3 uint8, channel order Y, Cr, Cb as OpenCV's
  ``COLOR_BGR2YCrCb``);
* ``frame.arm-bg.msgpack`` — stream ``frame/arm-bg``: ``BACKGROUND_FRAMES``
  frames of the empty scene (no person), for ``track-arm --background
  replay:SESSION`` and the node's background model;
* ``arm.toml`` — the true arm model;
* ``ground_truth/arm.csv`` (SPEC §7 columns, true values, state
  ``tracking``; plus ``elbow_*``/``wrist_*`` columns) and
  ``ground_truth/calibration.toml``.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.calibration import Calibration, save_calibration
from common.camera import Camera
from common.messages import encode, topic

from .arm import ArmModel, forward_kinematics, save_arm

CAM_ID = "arm"
HOLD_S = 0.4
BACKGROUND_FRAMES = 30
SHOULDER_M = np.array([0.0, 0.0, 1.10])
TABLE_Z_M = 0.815  # the hand tip of REST_POSE rests on it
TRAJECTORIES = ("rectangle", "reach", "wave", "cross", "occlusion")

# colours (BGR, 0..255)
SLEEVE = np.array([205.0, 210.0, 215.0])
SKIN = np.array([120.0, 150.0, 205.0])
OTHER_SLEEVE = np.array([190.0, 200.0, 205.0])
BOARD = np.array([40.0, 150.0, 90.0])
HAIR = np.array([40.0, 50.0, 60.0])


def default_arm() -> ArmModel:
    """The simulated person's true right arm (the thesis's 7 shape parameters)."""
    return ArmModel(L_upper_m=0.30, L_fore_m=0.27, L_hand_m=0.18, r_upper_top_m=0.055,
                    r_upper_bottom_m=0.045, r_fore_top_m=0.042, r_fore_bottom_m=0.030,
                    shoulder_m=SHOULDER_M, theta0_rad=REST_POSE)


#: the known start pose: upper arm 50° down and a little out, forearm forward, hand on the
#: table (whose height is set by this pose)
REST_POSE = np.array([-0.25, 0.87, np.pi / 2, 0.75])


def thesis_camera(width: int = 640, height: int = 480, *, dist=(-0.06, 0.02, 0.0, 0.0, 0.0),
                  shoulder_m=SHOULDER_M) -> Camera:
    """640×480 camera 1.3 m from the shoulder, in front of the person (+X), tilted 30° down.

    The focal length scales with ``width`` so that the field of view (60°
    horizontally) stays that of the thesis's set-up at any resolution.
    """
    f = (width / 2) / math.tan(math.radians(30))
    eye = np.asarray(shoulder_m, float) + np.array([1.25, 0.0, 0.35])
    target = eye + np.array([-1.0, 0.0, -math.tan(math.radians(30))])
    return Camera.look_at(CAM_ID, width, height, f, eye, target, dist=np.asarray(dist, float))


# --------------------------------------------------------------------------
# inverse kinematics (trajectory generation only)
# --------------------------------------------------------------------------
def solve_ik(arm: ArmModel, hand_m, theta_start, ref=REST_POSE, w_ref: float = 0.05,
             iters: int = 50) -> np.ndarray:
    """Joint angles (4,) putting the hand tip at ``hand_m``; damped Gauss-Newton.

    The fourth (redundant) degree of freedom is resolved by a weak pull to ``ref``.
    """
    th = np.array(theta_start, float)
    ref = np.asarray(ref, float)
    for _ in range(iters):
        J, dJ = forward_kinematics(arm, th)
        r = np.concatenate([J[3] - hand_m, w_ref * (th - ref)])
        A = np.vstack([dJ[3], w_ref * np.eye(4)])
        step = np.linalg.lstsq(A.T @ A + 1e-6 * np.eye(4), A.T @ r, rcond=None)[0]
        th -= step
        if np.abs(step).max() < 1e-10:
            break
    return th


def min_jerk(tau):
    tau = np.clip(tau, 0.0, 1.0)
    return tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)


def _hand_path(traj: str, t: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """Hand-tip targets (T, 3) world metres of a trajectory."""
    out = np.repeat(rest[None], len(t), axis=0)
    tt = np.maximum(t - HOLD_S, 0.0)
    if traj == "rectangle":
        # corners relative to the rest position (on the table), traced at 3 cm/s
        c = rest + np.array([[0, 0, 0], [-0.15, 0, 0], [-0.15, -0.20, 0], [0, -0.20, 0],
                             [0, 0, 0]])
        seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
        s = (0.03 * tt) % seg.sum()
        cum = np.concatenate([[0], np.cumsum(seg)])
        k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
        frac = (s - cum[k]) / seg[k]
        out = c[k] + frac[:, None] * (c[k + 1] - c[k])
    elif traj in ("reach", "occlusion", "cross"):
        # minimum-jerk reaches between targets, 1.0 s each with 0.3 s pauses
        targets = rest + np.array([[0, 0, 0], [-0.10, -0.15, 0.20], [-0.15, 0.05, 0.15],
                                   [-0.10, -0.15, 0.20], [-0.05, -0.10, 0.05], [0, 0, 0]])
        dur, pause = (1.0, 0.3) if traj == "reach" else (1.6, 0.4)
        period = dur + pause
        k = (tt // period).astype(int) % (len(targets) - 1)
        tau = (tt - (tt // period) * period) / dur
        s = min_jerk(tau)
        out = targets[k] + s[:, None] * (targets[k + 1] - targets[k])
    elif traj == "wave":
        # hand lifted off the table, waving side to side across the view
        up = rest + np.array([-0.05, 0.0, 0.08])
        s = min_jerk(tt / 1.0)
        # the amplitude grows over the first second (no velocity step), then 30 cm
        # peak to peak at 1.5 Hz: up to 1.4 m/s and 13 m/s² at the hand
        amp = 0.15 * min_jerk((tt - 1.0) / 1.0)
        y = np.where(tt > 1.0, amp * np.sin(2 * np.pi * 1.5 * (tt - 1.0)), 0.0)
        out = rest + s[:, None] * (up - rest)
        out[:, 1] += y
    else:
        raise ValueError(f"trajectory must be one of {list(TRAJECTORIES)}, got {traj!r}")
    return out


def trajectory(arm: ArmModel, traj: str, t_s: np.ndarray) -> np.ndarray:
    """Joint angles (T, 4) of a named trajectory at times ``t_s`` (T,)."""
    hands = _hand_path(traj, np.asarray(t_s, float), joints_rest(arm))
    th = np.empty((len(t_s), 4))
    cur = arm.theta0_rad.copy()
    for i, h in enumerate(hands):
        cur = solve_ik(arm, h, cur, ref=arm.theta0_rad, iters=20)
        th[i] = cur
    return th


def joints_rest_default() -> np.ndarray:
    return forward_kinematics(default_arm(), REST_POSE)[0][3]


def joints_rest(arm: ArmModel) -> np.ndarray:
    return forward_kinematics(arm, arm.theta0_rad)[0][3]


# --------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------
SHIFT = 4  # cv2 sub-pixel bits
SCALE = float(1 << SHIFT)
#: masks are drawn without anti-aliasing on a grid SS times finer, then area-averaged:
#: coverage is then unbiased (OpenCV's LINE_AA fill grows shapes by about a pixel)
SS = 2


def _to_ss(x):
    return (np.asarray(x, float) + 0.5) * SS - 0.5


def _down(big: np.ndarray) -> np.ndarray:
    h, w = big.shape[0] // SS, big.shape[1] // SS
    return cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)


def _sphere_ellipses(cam: Camera, centres_m: np.ndarray, radii_m: np.ndarray):
    """Exact perspective outlines of spheres in ideal (undistorted) pixels.

    Returns centre (N, 2), semi-axes (N, 2) and angle (N,) degrees.  A sphere
    of angular radius α seen at angle β off the optical axis projects onto
    z = 1 as an ellipse, major axis radial, spanning tan(β ± α), semi-minor
    sin α / sqrt(cos²β − sin²α).
    """
    c = cam.world_to_camera(centres_m)
    D = np.linalg.norm(c, axis=1)
    alpha = np.arcsin(np.clip(radii_m / D, 0, 0.99))
    beta = np.arccos(np.clip(c[:, 2] / D, -1, 1))
    phi = np.arctan2(c[:, 1], c[:, 0])
    lo, hi = np.tan(beta - alpha), np.tan(beta + alpha)
    rc = 0.5 * (lo + hi)
    a = 0.5 * (hi - lo)
    b = np.sin(alpha) / np.sqrt(np.maximum(np.cos(beta) ** 2 - np.sin(alpha) ** 2, 1e-6))
    ctr = np.stack([rc * np.cos(phi), rc * np.sin(phi)], axis=1)
    ctr_px = ctr * [cam.fx, cam.fy] + [cam.cx, cam.cy]
    ax = np.stack([a * cam.fx, b * cam.fy], axis=1)
    ok = c[:, 2] > 0.05
    return ctr_px[ok], ax[ok], np.degrees(phi[ok])


def _draw_spheres(mask: np.ndarray, cam: Camera, centres_m, radii_m) -> None:
    """Draw on a supersampled mask (SS·H, SS·W)."""
    ctr, ax, ang = _sphere_ellipses(cam, centres_m, radii_m)
    ctr = _to_ss(ctr)
    ax = ax * SS
    for (x, y), (a, b), g in zip(ctr, ax, ang):
        if not (-5000 < x < 5000 and -5000 < y < 5000):
            continue
        cv2.ellipse(mask, (int(round(x * SCALE)), int(round(y * SCALE))),
                    (max(int(round(a * SCALE)), 1), max(int(round(b * SCALE)), 1)), float(g),
                    0, 360, 255, -1, cv2.LINE_8, SHIFT)


def _limb(p0, p1, r0, r1, step_m=0.012):
    n = max(int(np.linalg.norm(p1 - p0) / step_m) + 1, 2)
    s = np.linspace(0, 1, n)
    return p0 + s[:, None] * (p1 - p0), r0 + s * (r1 - r0)


def _cone_radii_at(arm: ArmModel, which: str, s_m: np.ndarray) -> np.ndarray:
    """The cone radius at distance s from the proximal joint, extended flat past the cone ends."""
    if which == "upper":
        L, rt, rb = arm.L_upper_m, arm.r_upper_top_m, arm.r_upper_bottom_m
    else:
        L, rt, rb = arm.L_fore_m, arm.r_fore_top_m, arm.r_fore_bottom_m
    g = arm.cone_gap_m
    u = np.clip((s_m - g) / (L - 2 * g), 0, 1)
    return rt + u * (rb - rt)


@dataclass
class Scene:
    """What the renderer needs besides the pose: the camera and the fixed scenery."""

    cam: Camera
    arm: ArmModel
    background: np.ndarray  # (H, W, 3) float32 BGR, ideal pixels
    map_x: np.ndarray
    map_y: np.ndarray
    noise_bank: np.ndarray  # (K, H, W, 3) float32
    noise: float
    loose: float = 0.0  # loose-clothing amplitude (True = 1)
    shadows: bool = True
    light_drift: float = 0.0  # relative gain change per second
    person_bg: np.ndarray | None = None  # background with torso and head
    torso_mask: np.ndarray | None = None


def _smooth_noise(rng, h, w, scales=(3, 9, 27, 81)):
    out = np.zeros((h, w), np.float32)
    for s in scales:
        n = rng.normal(0, 1, (h, w)).astype(np.float32)
        n = cv2.GaussianBlur(n, (0, 0), s * w / 640)
        out += n / (n.std() + 1e-9)
    return out / len(scales)


def make_scene(arm: ArmModel, cam: Camera, *, noise: float = 2.0, loose: float = 0.0,
               shadows: bool = True, light_drift: float = 0.0, rng=None) -> Scene:
    """Build the textured wall-and-table background and the distortion warp of a camera."""
    rng = np.random.default_rng(rng)
    h, w = cam.height, cam.width
    # rays through the ideal pixel grid: table plane or wall behind the person
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d_cam = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], axis=-1)
    d = d_cam @ cam.R
    o = cam.center_m
    with np.errstate(divide="ignore", invalid="ignore"):
        t_tab = (TABLE_Z_M - o[2]) / d[..., 2]
    hit = o + t_tab[..., None] * d
    table = (t_tab > 0) & (hit[..., 0] > -0.25)
    tex1 = _smooth_noise(rng, h, w)
    tex2 = _smooth_noise(rng, h, w, scales=(2, 5))
    wall = np.array([70.0, 55.0, 45.0]) + 18 * tex1[..., None] * np.array([1.0, 0.8, 0.6])
    wood = (np.array([30.0, 45.0, 65.0]) + 10 * tex2[..., None]
            + 6 * np.sin(hit[..., 1:2] * 60 + 3 * tex1[..., None]))
    bg = np.where(table[..., None], wood, wall).astype(np.float32)
    bg = np.clip(bg, 0, 255)
    # distortion warp: for each distorted output pixel, its ideal pixel position
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    ideal = cam.undistort_pixels(np.stack([uu.ravel(), vv.ravel()], axis=1))
    map_x = ideal[:, 0].reshape(h, w).astype(np.float32)
    map_y = ideal[:, 1].reshape(h, w).astype(np.float32)
    bank = rng.normal(0, noise, (6, h, w, 3)).astype(np.float32) if noise > 0 else \
        np.zeros((1, h, w, 3), np.float32)
    # the torso and head do not move: render them once
    person = bg.copy()
    mask = np.zeros((h * SS, w * SS), np.uint8)
    tp, tr, neck = _torso_spheres(arm)
    _draw_spheres(mask, cam, tp, tr)
    _composite(person, _down(mask), SLEEVE * 0.95)
    mask[:] = 0
    _draw_spheres(mask, cam, np.array([neck, neck + [0, 0, 0.15]]), np.array([0.05, 0.10]))
    _composite(person, _down(mask), SKIN)
    torso_mask = (np.abs(person - bg).sum(axis=2) > 1).astype(np.float32)
    return Scene(cam, arm, bg, map_x, map_y, bank, noise, loose, shadows, light_drift,
                 person, torso_mask)


def _arm_parts(arm: ArmModel, theta, t_s: float, loose: float):
    """Sphere chains (centres, radii) of the sleeve and skin parts, and the hand plate corners."""
    J, _ = forward_kinematics(arm, theta)
    S, E, W, H = J
    pu, _ = _limb(S, E, 0, 0)
    su = np.linalg.norm(pu - S, axis=1)
    ru = _cone_radii_at(arm, "upper", su)
    pf, _ = _limb(E, W, 0, 0)
    sf = np.linalg.norm(pf - E, axis=1)
    rf = _cone_radii_at(arm, "fore", sf)
    k = float(loose)
    if k > 0:
        # a loose sleeve: billowing upper arm (+0.6..1.8 cm at k = 1) and a sleeve rolled
        # half way down the forearm (+0.5..1.5 cm)
        ru = ru + k * (0.012 * (1 + np.sin(2 * np.pi * 0.8 * t_s + su * 20)) * 0.5 + 0.006)
        sleeve_f = sf < 0.5 * arm.L_fore_m
        rf_sleeve = rf[sleeve_f] + k * 0.010 * (1 + 0.5 * np.sin(2 * np.pi * 0.6 * t_s
                                                                 + sf[sleeve_f] * 25))
        sleeve = (np.concatenate([pu, pf[sleeve_f]]), np.concatenate([ru, rf_sleeve]))
    else:
        sleeve = (pu, ru)
    skin = (pf, rf)
    return J, sleeve, skin


def _hand_plate(cam: Camera, arm: ArmModel, J) -> np.ndarray:
    """Ideal-pixel corners (4, 2) of the open hand, a plate facing the camera."""
    W, H = J[2], J[3]
    ax = (H - W) / np.linalg.norm(H - W)
    view = cam.center_m - 0.5 * (W + H)
    m = np.cross(ax, view)
    m /= np.linalg.norm(m) + 1e-12
    hw = 0.5 * arm.hand_width_m
    corners = np.array([W + 0.8 * hw * m, H + hw * m, H - hw * m, W - 0.8 * hw * m])
    c = cam.world_to_camera(corners)
    return c[:, :2] / c[:, 2:3] * [cam.fx, cam.fy] + [cam.cx, cam.cy]


def _fill_poly(mask, pts_px):
    p = np.round(_to_ss(pts_px) * SCALE).astype(np.int32)
    cv2.fillConvexPoly(mask, p, 255, cv2.LINE_8, SHIFT)


def _composite(img, mask, colour):
    x, y, w, h = cv2.boundingRect(mask)
    if w == 0 or h == 0:
        return
    sub = img[y:y + h, x:x + w]
    a = mask[y:y + h, x:x + w].astype(np.float32)[..., None] * (1.0 / 255.0)
    sub *= 1 - a
    sub += a * colour.astype(np.float32)


def _torso_spheres(arm: ArmModel):
    S = arm.shoulder_m
    pts, rad = [], []
    for z in np.linspace(-0.55, -0.02, 12):
        for y in np.linspace(0.10, 0.26, 5):
            pts.append(S + [-0.03, y, z])
            rad.append(0.08)
    neck = S + [-0.03, 0.19, 0.10]
    return np.array(pts), np.array(rad), neck


def render_frame(scene: Scene, theta, t_s: float, *, other_arm=None, board: bool = False,
                 rng=None, person: bool = True) -> np.ndarray:
    """One YCrCb uint8 frame (H, W, 3) of the scene with the arm at ``theta``.

    ``other_arm`` (4, 3) joints of the left arm to draw in front; ``board``
    draws the occluding board over the arm; ``person=False`` the empty scene.
    """
    cam, arm = scene.cam, scene.arm
    h, w = cam.height, cam.width
    gain = 1.0 + scene.light_drift * t_s
    img = (scene.person_bg if person else scene.background).copy()
    mask = np.zeros((h * SS, w * SS), np.uint8)
    if person:
        J, sleeve, skin = _arm_parts(arm, theta, t_s, scene.loose)
        if scene.shadows:
            # light from above, behind-left of the camera: shadows of the arm on the table
            L = np.array([0.35, 0.25, -1.0])
            cen = np.concatenate([sleeve[0], skin[0], J[2:4]])
            rad = np.concatenate([sleeve[1], skin[1], [0.03, 0.03]])
            tt = (TABLE_Z_M - cen[:, 2]) / L[2]
            ok = tt > 0
            sh = cen[ok] + tt[ok, None] * L
            _draw_spheres(mask, cam, sh, rad[ok])
            a = cv2.GaussianBlur(_down(mask), (0, 0), 2.0 * w / 640).astype(np.float32) / 255.0
            a *= 1 - scene.torso_mask  # the shadow falls on the table, not on the torso
            # a shadow lowers the luminance and keeps the chroma (thesis §2.2.3): subtract
            # the same amount from B, G and R, which leaves R - Y and B - Y unchanged
            Y = img @ np.array([0.114, 0.587, 0.299], np.float32)
            img -= (0.45 * a * Y)[..., None]
            mask[:] = 0
        _draw_spheres(mask, cam, *sleeve)
        _composite(img, _down(mask), SLEEVE)
        mask[:] = 0
        _draw_spheres(mask, cam, *skin)
        _fill_poly(mask, _hand_plate(cam, arm, J))
        _composite(img, _down(mask), SKIN)
        if other_arm is not None:
            mask[:] = 0
            oS, oE, oW, oH = other_arm
            c, r = _limb(oS, oE, 0.05, 0.043)
            _draw_spheres(mask, cam, c, r)
            _composite(img, _down(mask), OTHER_SLEEVE)
            mask[:] = 0
            c, r = _limb(oE, oW, 0.04, 0.03)
            _draw_spheres(mask, cam, c, r)
            c, r = _limb(oW, oH, 0.035, 0.025)
            _draw_spheres(mask, cam, c, r)
            _composite(img, _down(mask), SKIN * 0.97)
        if board:
            mask[:] = 0
            Jc = cam.project(J)
            lo = np.nanmin(Jc, axis=0) - 60 * w / 640
            hi = np.nanmax(Jc, axis=0) + 60 * w / 640
            _fill_poly(mask, [[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
            _composite(img, _down(mask), BOARD)
    img *= gain
    out = cv2.remap(img, scene.map_x, scene.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if scene.noise > 0:
        rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
        k = int(rng.integers(len(scene.noise_bank)))
        dy, dx = int(rng.integers(h)), int(rng.integers(w))
        out += np.roll(scene.noise_bank[k], (dy, dx), axis=(0, 1))
    bgr = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2YCrCb)


def other_arm_joints(arm: ArmModel, t_s: float, theta_right=None, t0: float = 1.2,
                     dur: float = 1.6) -> np.ndarray | None:
    """Left arm joints (4, 3) sweeping across in front of the right forearm, or None.

    The left hand passes 10 cm in front of (towards the camera) and just above the
    middle of the right forearm at ``theta_right`` (default the rest pose).
    """
    if not t0 <= t_s <= t0 + dur:
        return None
    s = min_jerk((t_s - t0) / dur)
    J = forward_kinematics(arm, arm.theta0_rad if theta_right is None else theta_right)[0]
    mid = 0.5 * (J[1] + J[2])
    S = arm.shoulder_m + [0.0, 0.36, 0.0]
    y = (S[1] - 0.05) + s * (mid[1] - 0.30 - (S[1] - 0.05))
    H = np.array([mid[0] + 0.10, y, mid[2] + 0.03])
    E = S + [0.12, -0.05, -0.25]
    W = E + 0.62 * (H - E)
    return np.array([S, E, W, H])


# --------------------------------------------------------------------------
# the session
# --------------------------------------------------------------------------
def write_arm_session(out_dir, *, seconds: float = 10.0, trajectory: str = "rectangle",
                      rate_hz: float = 30.0, width: int = 640, height: int = 480,
                      noise: float = 2.0, loose: float = 0.0, shadows: bool = True,
                      light_drift: float = 0.01, arm: ArmModel | None = None,
                      rng=None, progress: bool = False) -> dict:
    """Render a simulated arm-camera session (layout in the module docstring).

    Parameters
    ----------
    out_dir : path-like
        Session directory (created).
    seconds : float
        Length of the motion (frames = round(seconds * rate_hz)).
    trajectory : {"rectangle", "reach", "wave", "cross", "occlusion"}
    rate_hz : float
    width, height : int
        Image size; the focal length scales with the width (same field of view).
    noise : float
        Per-pixel Gaussian noise, DN (BGR).
    loose : float or bool
        Loose-clothing deformation of the sleeve: its amplitude, 1 (True) = a sleeve
        billowing by 0.6-1.8 cm and rolled half way down the forearm (+0.5-1.5 cm).
    shadows : bool
        Cast shadows of the arm on the table.
    light_drift : float
        Relative change of the illumination per second (slow lighting change).
    arm : ArmModel, optional
        The true arm (default :func:`default_arm`).
    rng : int or Generator, optional

    Returns
    -------
    dict
        ``frames``, ``background_frames``, ``seconds``, ``rate_hz``, ``trajectory``,
        ``camera``, ``streams``, ``path``.
    """
    import sys

    from common.sessions import SessionWriter

    if trajectory not in TRAJECTORIES:
        raise ValueError(f"trajectory must be one of {list(TRAJECTORIES)}, got {trajectory!r}")
    if not (seconds > 0 and rate_hz > 0 and width >= 64 and height >= 48 and noise >= 0):
        raise ValueError("seconds and rate_hz must be positive, width >= 64, height >= 48, "
                         "noise >= 0")
    rng = np.random.default_rng(rng)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    arm = default_arm() if arm is None else arm
    cam = thesis_camera(width, height, shoulder_m=arm.shoulder_m)
    cal = Calibration([cam], world="table")
    gt = out / "ground_truth"
    gt.mkdir(exist_ok=True)
    save_calibration(cal, gt / "calibration.toml")
    save_arm(arm, out / "arm.toml")
    scene = make_scene(arm, cam, noise=noise, loose=loose, shadows=shadows,
                       light_drift=light_drift, rng=rng)
    n = int(round(seconds * rate_hz))
    t = np.arange(n) / rate_hz
    th = _trajectory_angles(arm, trajectory, t)
    src = "sim-arm"
    fr_topic, bg_topic = topic("frame", CAM_ID), topic("frame", CAM_ID + "-bg")
    t0_ns = 1_700_000_000_000_000_000
    dt_ns = int(round(1e9 / rate_hz))
    w = SessionWriter(out, rate_hz=rate_hz, calibration=gt / "calibration.toml",
                      extra={"simulated": "builtin:arm", "trajectory": trajectory})
    try:
        for i in range(BACKGROUND_FRAMES):
            img = render_frame(scene, arm.theta0_rad, 0.0, person=False, rng=rng)
            tn = t0_ns + i * dt_ns
            w.write(bg_topic, encode("frame", src, i, tn, cam=CAM_ID + "-bg", frame=i,
                                     width=width, height=height, encoding="ycrcb8",
                                     data=img.tobytes()), t_recv_ns=tn)
        rows = []
        start_ns = t0_ns + BACKGROUND_FRAMES * dt_ns
        for i in range(n):
            other = other_arm_joints(arm, t[i], th[i]) if trajectory == "cross" else None
            board = trajectory == "occlusion" and 1.6 <= t[i] < 2.0
            img = render_frame(scene, th[i], t[i], other_arm=other, board=board, rng=rng)
            tn = start_ns + i * dt_ns
            w.write(fr_topic, encode("frame", src, i, tn, cam=CAM_ID, frame=i, width=width,
                                     height=height, encoding="ycrcb8", data=img.tobytes()),
                    t_recv_ns=tn)
            J, _ = forward_kinematics(arm, th[i])
            rows.append([i, f"{t[i]:.6f}", *(f"{x:.6f}" for x in th[i]),
                         *(f"{x:.6f}" for x in J[3]), "tracking",
                         *(f"{x:.6f}" for x in J[1]), *(f"{x:.6f}" for x in J[2]),
                         int(board)])
            if progress and i % 100 == 0:
                print(f"builtin:arm {trajectory}: frame {i}/{n}", file=sys.stderr, flush=True)
    finally:
        w.close()
    with open(gt / "arm.csv", "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["frame", "t_s", "theta1", "theta2", "theta3", "theta4", "hand_x", "hand_y",
                     "hand_z", "state", "elbow_x", "elbow_y", "elbow_z", "wrist_x", "wrist_y",
                     "wrist_z", "occluded"])
        wr.writerows(rows)
    return {"path": str(out), "frames": n, "background_frames": BACKGROUND_FRAMES,
            "seconds": n / rate_hz, "rate_hz": rate_hz, "trajectory": trajectory,
            "camera": CAM_ID, "width": width, "height": height,
            "streams": [fr_topic, bg_topic]}


def _trajectory_angles(arm, traj, t):
    return trajectory(arm, traj, t)
