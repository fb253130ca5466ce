"""The 4-DOF arm model of thesis §2.2.1-2.2.2: shape, kinematics, contour, projection.

Letters: B boundaries (5), S samples.  Angles in radians, lengths in metres.

Kinematics (SPEC §5, thesis eq. 2.1): a point of the forearm or hand moves as
``P = g1(θ1) g2(θ2) g3(θ3) g4(θ4) P0`` in the shoulder frame (axes parallel to
the world's, origin at ``shoulder_m``); in the zero pose the straight arm
points along +X.  θ1 turns about Z, θ2 about Y, θ3 about X, all through the
shoulder; θ4 about the axis parallel to Z through the elbow ``(L1, 0, 0)``
(the translation column of eq. 2.5).  The upper-arm points only see
``g1 g2 g3`` (g4 fixes them).  The Jacobians are those of the twists: the
velocity of a point P due to joint i is ``ω_i × (P − q_i)`` with ω_i the
joint's axis carried by the joints before it and q_i a point on that axis.

Contour (Figs 2.5-2.7): each truncated cone's axis end points T, B (``cone_gap_m``
from the joint centres) are projected to ideal normalized coordinates t, b;
their radii are scaled by the depth, ρ = r / z, and laid off perpendicular to
t-b.  The two sides of the upper arm, the two of the forearm and the hand-tip
line (perpendicular to the forearm at the hand tip, ``hand_width_m`` wide)
are the five boundaries.  Each boundary end point is then distorted into
pixels (eq. 2.13, the full OpenCV model of :class:`common.camera.Camera`) and
the boundary is taken as straight between them (the thesis's approximation).
Every quantity comes with its exact derivative with respect to θ.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from common.camera import Camera
from common.errors import InputError
from common.tomlio import load_toml

#: ARM.toml keys (SPEC §4), required then optional with their defaults.
REQUIRED_KEYS = ("L_upper_m", "L_fore_m", "L_hand_m", "r_upper_top_m", "r_upper_bottom_m",
                 "r_fore_top_m", "r_fore_bottom_m", "shoulder_m", "theta0_rad")
OPTIONAL_KEYS = {"cone_gap_m": 0.05, "hand_width_m": 0.08}
N_BOUNDARIES = 5
BOUNDARY_NAMES = ("upper+", "upper-", "fore+", "fore-", "hand")


@dataclass(frozen=True)
class ArmModel:
    """The seven shape parameters, the shoulder position and the start pose.

    Attributes
    ----------
    L_upper_m, L_fore_m, L_hand_m : float
        Thesis L12 (shoulder-elbow), L23 (elbow-wrist), L34 (wrist-hand tip).
    r_upper_top_m, r_upper_bottom_m, r_fore_top_m, r_fore_bottom_m : float
        Thesis r12, r21, r23, r32: cone radii at the shoulder and elbow ends of
        the upper arm, at the elbow and wrist ends of the forearm.
    shoulder_m : (3,) ndarray
        Shoulder centre, world metres.
    theta0_rad : (4,) ndarray
        The known start pose (the thesis's keypress pose).
    cone_gap_m : float
        Distance from the joint centres to the cone ends.
    hand_width_m : float
        Width of the hand-tip boundary.
    """

    L_upper_m: float
    L_fore_m: float
    L_hand_m: float
    r_upper_top_m: float
    r_upper_bottom_m: float
    r_fore_top_m: float
    r_fore_bottom_m: float
    shoulder_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    theta0_rad: np.ndarray = field(default_factory=lambda: np.zeros(4))
    cone_gap_m: float = 0.05
    hand_width_m: float = 0.08

    def __post_init__(self) -> None:
        object.__setattr__(self, "shoulder_m", np.asarray(self.shoulder_m, float).reshape(3))
        object.__setattr__(self, "theta0_rad", np.asarray(self.theta0_rad, float).reshape(4))
        for k in ("L_upper_m", "L_fore_m", "L_hand_m", "r_upper_top_m", "r_upper_bottom_m",
                  "r_fore_top_m", "r_fore_bottom_m", "hand_width_m"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"arm model: {k} must be a positive length, got {v!r}")
        if not (0 <= self.cone_gap_m and 2 * self.cone_gap_m < min(self.L_upper_m, self.L_fore_m)):
            raise ValueError(f"arm model: cone_gap_m = {self.cone_gap_m} must be >= 0 and leave "
                             "a cone on each segment (2 gaps < L_upper_m and L_fore_m)")
        if not (np.isfinite(self.shoulder_m).all() and np.isfinite(self.theta0_rad).all()):
            raise ValueError("arm model: shoulder_m and theta0_rad must be finite")

    @property
    def shape(self) -> np.ndarray:
        """The seven shape parameters (L12 L23 L34 r12 r21 r23 r32), (7,)."""
        return np.array([self.L_upper_m, self.L_fore_m, self.L_hand_m, self.r_upper_top_m,
                         self.r_upper_bottom_m, self.r_fore_top_m, self.r_fore_bottom_m])

    def with_shape(self, shape7) -> "ArmModel":
        s = np.asarray(shape7, float).reshape(7)
        return replace(self, L_upper_m=float(s[0]), L_fore_m=float(s[1]), L_hand_m=float(s[2]),
                       r_upper_top_m=float(s[3]), r_upper_bottom_m=float(s[4]),
                       r_fore_top_m=float(s[5]), r_fore_bottom_m=float(s[6]))

    def to_dict(self) -> dict:
        d = {k: float(getattr(self, k)) for k in REQUIRED_KEYS[:7]}
        d["shoulder_m"] = [float(x) for x in self.shoulder_m]
        d["theta0_rad"] = [float(x) for x in self.theta0_rad]
        d["cone_gap_m"] = float(self.cone_gap_m)
        d["hand_width_m"] = float(self.hand_width_m)
        return d


# --------------------------------------------------------------------------
# ARM.toml
# --------------------------------------------------------------------------
def arm_from_dict(doc: dict, source: str = "arm model") -> ArmModel:
    """Validated :class:`ArmModel` of a parsed ARM.toml; :class:`InputError` names the key."""
    if not isinstance(doc, dict):
        raise InputError(f"{source}: expected a table of keys")
    known = set(REQUIRED_KEYS) | set(OPTIONAL_KEYS)
    for k in doc:
        if k not in known:
            raise InputError(f"{source}: unknown key {k!r} (known: {sorted(known)})")
    kw = {}
    for k in REQUIRED_KEYS + tuple(OPTIONAL_KEYS):
        if k not in doc:
            if k in OPTIONAL_KEYS:
                continue
            raise InputError(f"{source}: missing key {k!r}")
        v = doc[k]
        if k in ("shoulder_m", "theta0_rad"):
            n = 3 if k == "shoulder_m" else 4
            if (not isinstance(v, list) or len(v) != n or
                    not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
                raise InputError(f"{source}: key {k!r} must be a list of {n} numbers, got {v!r}")
            if not all(math.isfinite(x) for x in v):
                raise InputError(f"{source}: key {k!r} has non-finite values")
            kw[k] = np.asarray(v, float)
        else:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"{source}: key {k!r} must be a finite number, got {v!r}")
            if k == "cone_gap_m" and v < 0 or k != "cone_gap_m" and v <= 0:
                raise InputError(f"{source}: key {k!r} must be positive, got {v!r}")
            kw[k] = float(v)
    try:
        return ArmModel(**kw)
    except ValueError as e:
        raise InputError(f"{source}: {e}") from None


def load_arm(path) -> ArmModel:
    """Read an ARM.toml file (SPEC §4)."""
    return arm_from_dict(load_toml(path, "arm model file"), str(path))


def save_arm(arm: ArmModel, path) -> None:
    import tomli_w

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(tomli_w.dumps(arm.to_dict()))


# --------------------------------------------------------------------------
# kinematics
# --------------------------------------------------------------------------
def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def twist_exp(i: int, theta: float, L_upper_m: float) -> np.ndarray:
    """Homogeneous transform (4, 4) g_i(θ) of thesis eqs. 2.2-2.5 (i = 1..4)."""
    g = np.eye(4)
    if i == 1:
        g[:3, :3] = _rz(theta)
    elif i == 2:
        g[:3, :3] = _ry(theta)
    elif i == 3:
        g[:3, :3] = _rx(theta)
    elif i == 4:
        R = _rz(theta)
        q = np.array([L_upper_m, 0.0, 0.0])
        g[:3, :3] = R
        g[:3, 3] = q - R @ q  # (I - R) q: -L1 cos + L1, -L1 sin, 0 (eq. 2.5)
    else:
        raise ValueError(f"twist index i must be 1..4, got {i}")
    return g


def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def forward_kinematics(arm: ArmModel, theta_rad) -> tuple[np.ndarray, np.ndarray]:
    """Joint positions and their Jacobians.

    Parameters
    ----------
    theta_rad : (4,) array_like

    Returns
    -------
    joints_m : (4, 3) ndarray
        Shoulder, elbow, wrist, hand tip, world metres.
    d_joints : (4, 3, 4) ndarray
        ∂ joints_m / ∂ θ.
    """
    th = np.asarray(theta_rad, float).reshape(4)
    R1, R2, R3, R4 = _rz(th[0]), _ry(th[1]), _rx(th[2]), _rz(th[3])
    R12 = R1 @ R2
    R123 = R12 @ R3
    ex, ey, ez = np.eye(3)
    L1, L2, L3 = arm.L_upper_m, arm.L_fore_m, arm.L_hand_m
    E = R123 @ np.array([L1, 0.0, 0.0])
    fore_dir = R123 @ (R4 @ ex)
    W = E + L2 * fore_dir
    H = E + (L2 + L3) * fore_dir
    rel = np.stack([np.zeros(3), E, W, H])  # shoulder frame
    w1, w2, w3 = ez, R1 @ ey, R12 @ ex
    w4 = R123 @ ez  # through the elbow
    d = np.zeros((4, 3, 4))
    for j in range(1, 4):
        d[j, :, 0] = _cross(w1, rel[j])
        d[j, :, 1] = _cross(w2, rel[j])
        d[j, :, 2] = _cross(w3, rel[j])
    for j in (2, 3):
        d[j, :, 3] = _cross(w4, rel[j] - E)
    return rel + arm.shoulder_m, d


def joints(arm: ArmModel, theta_rad) -> np.ndarray:
    """Shoulder, elbow, wrist, hand tip (4, 3), world metres."""
    return forward_kinematics(arm, theta_rad)[0]


def forward_kinematics_matrix(arm: ArmModel, theta_rad, P0_m) -> np.ndarray:
    """Eq. 2.1 literally: ``g1 g2 g3 g4 P0`` for shoulder-frame points P0 (N, 3) → (N, 3)."""
    th = np.asarray(theta_rad, float).reshape(4)
    g = np.eye(4)
    for i in range(4):
        g = g @ twist_exp(i + 1, th[i], arm.L_upper_m)
    P = np.asarray(P0_m, float).reshape(-1, 3)
    return P @ g[:3, :3].T + g[:3, 3]


# --------------------------------------------------------------------------
# contour
# --------------------------------------------------------------------------
def _cone_points(arm: ArmModel, J: np.ndarray, dJ: np.ndarray):
    """Cone axis ends T1 B1 T2 B2 and the hand tip H (5, 3) and derivatives (5, 3, 4)."""
    S, E, W, H = J
    g = arm.cone_gap_m
    a1, a2 = g / arm.L_upper_m, g / arm.L_fore_m
    # linear combinations of the joints (the segment lengths are constant)
    M = np.array([[1 - a1, a1, 0, 0], [a1, 1 - a1, 0, 0],
                  [0, 1 - a2, a2, 0], [0, a2, 1 - a2, 0], [0, 0, 0, 1.0]])
    pts = M @ J
    dpts = np.einsum("kj,jal->kal", M, dJ)
    return pts, dpts


def _distort_jac(cam: Camera, q: np.ndarray):
    """Distorted normalized coords (N, 2) and their 2×2 Jacobians (N, 2, 2)."""
    k1, k2, p1, p2, k3 = cam.dist
    x, y = q[:, 0], q[:, 1]
    r2 = x * x + y * y
    rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d rad / d r2
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    Jd = np.empty((len(q), 2, 2))
    Jd[:, 0, 0] = rad + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
    Jd[:, 0, 1] = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
    Jd[:, 1, 0] = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
    Jd[:, 1, 1] = rad + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
    return np.stack([xd, yd], axis=1), Jd


def _rot90(v):
    """Rotate image vectors (..., 2) by +90° (x, y) → (−y, x)."""
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


@dataclass
class Contour:
    """The predicted arm boundary in pixels.

    Attributes
    ----------
    ends_px : (5, 2, 2) ndarray
        Boundary b's end points a = ends_px[b, 0], b = ends_px[b, 1] (distorted
        pixels), oriented so that the outward normal is rot90(b − a).
    d_ends : (5, 2, 2, 4) ndarray
        ∂ ends_px / ∂ θ.
    joints_m : (4, 3) ndarray
    joints_px : (4, 2) ndarray
        Shoulder, elbow, wrist, hand tip in distorted pixels.
    depth_m : (5,) ndarray
        Camera depth of T1 B1 T2 B2 H (for the validity of the projection).
    """

    ends_px: np.ndarray
    d_ends: np.ndarray
    joints_m: np.ndarray
    joints_px: np.ndarray
    depth_m: np.ndarray


def _stretch(rho, drho, q, dq, n, dn, exact: bool):
    """Half-width of a sphere's image in direction n: ρ·sqrt(1 + (n·q)²) (beyond the thesis).

    Off the optical axis a sphere of image radius ρ = r/z projects to an
    ellipse stretched radially by sqrt(1 + |q|²); its support in the
    direction n is ρ·sqrt(1 + (n·q)²).  The thesis uses ρ (Fig. 2.6); that
    underestimates the width by up to ~7 % at the edge of a 60° view.
    """
    if not exact:
        return rho, drho
    nq = float(n @ q)
    k = math.sqrt(1.0 + nq * nq)
    dnq = q @ dn + n @ dq  # (4,)
    return rho * k, drho * k + rho * nq / k * dnq


def arm_contour(arm: ArmModel, cam: Camera, theta_rad, exact_width: bool = True) -> Contour:
    """The five predicted boundaries and their exact θ-derivatives (thesis Figs 2.5-2.7).

    ``exact_width=False`` is the thesis's scaled radius r/z; True (default)
    adds the off-axis stretch of :func:`_stretch`.
    """
    J, dJ = forward_kinematics(arm, theta_rad)
    pts, dpts = _cone_points(arm, J, dJ)
    R = cam.R
    Xc = pts @ R.T + cam.tvec  # (5, 3)
    dXc = np.einsum("ab,kbl->kal", R, dpts)  # (5, 3, 4)
    z = Xc[:, 2]
    if not (z > 1e-3).all():
        raise ValueError("arm behind the camera")
    q = Xc[:, :2] / z[:, None]
    dq = (dXc[:, :2, :] - q[:, :, None] * dXc[:, 2:3, :]) / z[:, None, None]
    radii = np.array([arm.r_upper_top_m, arm.r_upper_bottom_m, arm.r_fore_top_m,
                      arm.r_fore_bottom_m, 0.5 * arm.hand_width_m])
    rho = radii / z
    drho = -(radii / z ** 2)[:, None] * dXc[:, 2, :]  # (5, 4)
    ends = []  # normalized end points (10, 2) and derivatives (10, 2, 4)
    dends = []
    normals = []
    for c, (i, j) in enumerate(((0, 1), (2, 3))):
        dv = q[j] - q[i]
        ddv = dq[j] - dq[i]
        nrm = np.linalg.norm(dv)
        if nrm < 1e-9:
            nrm = 1e-9
        u = dv / nrm
        du = (ddv - np.outer(u, u @ ddv)) / nrm
        n, dn = _rot90(u), np.stack([-du[1], du[0]])
        normals.append((u, du, n, dn))
        ri, dri = _stretch(rho[i], drho[i], q[i], dq[i], n, dn, exact_width)
        rj, drj = _stretch(rho[j], drho[j], q[j], dq[j], n, dn, exact_width)
        # side +: T + ρT n → B + ρB n (outward normal rot90(B − T) = +n)
        ends += [q[i] + ri * n, q[j] + rj * n]
        dends += [dq[i] + np.outer(n, dri) + ri * dn, dq[j] + np.outer(n, drj) + rj * dn]
        # side −: B − ρB n → T − ρT n (outward normal −n)
        ends += [q[j] - rj * n, q[i] - ri * n]
        dends += [dq[j] - np.outer(n, drj) - rj * dn, dq[i] - np.outer(n, dri) - ri * dn]
    u, du, n, dn = normals[1]
    # hand tip: H + ρ n → H − ρ n (outward normal rot90(−n) = +u, beyond the tip)
    rh, drh = _stretch(rho[4], drho[4], q[4], dq[4], n, dn, exact_width)
    ends += [q[4] + rh * n, q[4] - rh * n]
    dends += [dq[4] + np.outer(n, drh) + rh * dn, dq[4] - np.outer(n, drh) - rh * dn]
    en = np.array(ends)
    den = np.array(dends)
    qd, Jd = _distort_jac(cam, en)
    f = np.array([cam.fx, cam.fy])
    px = qd * f + np.array([cam.cx, cam.cy])
    dpx = f[None, :, None] * np.einsum("nab,nbl->nal", Jd, den)
    jpx = cam.project(J)
    return Contour(px.reshape(5, 2, 2), dpx.reshape(5, 2, 2, 4), J, jpx, z)


def contour_ends(arm: ArmModel, cam: Camera, theta_rad, exact_width: bool = True):
    """Boundary end points (5, 2, 2) and ∂/∂θ (5, 2, 2, 4) by the numba kernel.

    The same numbers as :func:`arm_contour` (the numpy reference, pinned in the
    tests), without the Python overhead; raises ValueError behind the camera.
    """
    from . import _kernels

    ends = np.empty((5, 2, 2))
    d_ends = np.empty((5, 2, 2, 4))
    radii = np.array([arm.r_upper_top_m, arm.r_upper_bottom_m, arm.r_fore_top_m,
                      arm.r_fore_bottom_m, 0.5 * arm.hand_width_m])
    ok = _kernels.arm_contour(np.asarray(theta_rad, float).reshape(4),
                              np.array([arm.L_upper_m, arm.L_fore_m, arm.L_hand_m]), radii,
                              float(arm.cone_gap_m), arm.shoulder_m, cam.R, cam.tvec,
                              np.array([cam.fx, cam.fy]), np.array([cam.cx, cam.cy]), cam.dist,
                              bool(exact_width), ends, d_ends)
    if not ok:
        raise ValueError("arm behind the camera")
    return ends, d_ends


# --------------------------------------------------------------------------
# sample layout (implicit measurements, §2.2.3)
# --------------------------------------------------------------------------
#: fractions along each boundary and signed offsets across (pixels, + outward)
ALONG = np.array([0.1, 0.3, 0.5, 0.7, 0.9])
ACROSS_PX = np.array([-7.5, -2.5, 2.5, 7.5])


def sample_points(contour: Contour, along=ALONG, across_px=ACROSS_PX):
    """Sample locations of the implicit measurements and their θ-derivatives.

    Returns
    -------
    uv_px : (S, 2) ndarray
        S = 5 boundaries × len(along) × len(across) locations, boundary-major.
    d_uv : (S, 2, 4) ndarray
    offset_px : (S,) ndarray
        Signed distance of each sample from its boundary (+ outside the arm).
    """
    return sample_points_ends(contour.ends_px, contour.d_ends, along, across_px)


def sample_points_ends(ends_px, d_ends, along=ALONG, across_px=ACROSS_PX):
    """:func:`sample_points` from boundary ends (5, 2, 2) and their derivatives (5, 2, 2, 4)."""
    along = np.asarray(along, float)
    across = np.asarray(across_px, float)
    a = ends_px[:, 0]  # (5, 2)
    b = ends_px[:, 1]
    da = d_ends[:, 0]  # (5, 2, 4)
    db = d_ends[:, 1]
    e = b - a
    de = db - da
    ln = np.linalg.norm(e, axis=1)
    ln = np.maximum(ln, 1e-9)
    eh = e / ln[:, None]
    deh = (de - eh[:, :, None] * np.einsum("ba,bal->bl", eh, de)[:, None, :]) / ln[:, None, None]
    nu = _rot90(eh)
    dnu = np.stack([-deh[:, 1], deh[:, 0]], axis=1)
    s = along[None, :, None, None]  # (1, A, 1, 1)
    d = across[None, None, :, None]  # (1, 1, C, 1)
    uv = (a[:, None, None, :] + s * e[:, None, None, :] + d * nu[:, None, None, :])
    duv = (da[:, None, None] + s[..., None] * de[:, None, None]
           + d[..., None] * dnu[:, None, None])
    nb, na, nc = 5, len(along), len(across)
    off = np.broadcast_to(across[None, None, :], (nb, na, nc))
    return uv.reshape(-1, 2), duv.reshape(-1, 2, 4), off.reshape(-1).copy()


def check_shoulder_in_view(arm: ArmModel, cam: Camera, margin_px: float = 0.0) -> None:
    """Raise :class:`InputError` when the shoulder is behind the camera or outside the image."""
    uv = cam.project(arm.shoulder_m[None])[0]
    if not np.isfinite(uv).all() or not cam.in_image(uv[None], margin_px)[0]:
        raise InputError(f"arm model: shoulder_m {arm.shoulder_m.tolist()} projects to "
                         f"{np.round(uv, 1).tolist()} px, outside the {cam.width}x{cam.height} "
                         f"image of camera {cam.id!r}")
