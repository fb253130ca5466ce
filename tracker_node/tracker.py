"""The monocular arm tracker: segmentation, implicit measurements, implicit EKF, track state.

One call of :meth:`ArmTracker.step` per frame:

1. predict the state with the constant-velocity model;
2. segment the frame and blur the silhouette (:class:`~tracker_node.segment.Segmenter`);
3. project the predicted arm contour and lay out the implicit measurements:
   4 samples across each boundary (5 px apart) × 5 along × 5 boundaries =
   100, read by bilinear interpolation; the residual of sample i is
   ``h_i = I(p_i(θ)) − Φ(−δ_i / σ)`` (the blurred silhouette minus the
   expected blurred step at the sample's signed offset δ_i), and its exact
   Jacobian ``∂h_i/∂θ = ∇I(p_i) · ∂p_i/∂θ``;
4. update the implicit EKF (:mod:`tracker_node.ekf`), twice (iterated), with
   robust sample variances ``R_i = r·max(1, (h_i/c)²)`` (beyond the thesis:
   samples far off their expected value see the torso, the other arm or an
   occluder, not this arm's edge);
5. judge the fit: the mean of the smallest 80 % of the posterior ``h²``
   (to first order from the last linearisation), over samples inside the image.

Track state (SPEC §3 ``state``): ``init`` until the fit has been good for
``GOOD_FRAMES`` frames after a (re-)initialisation, ``tracking``, and
``lost`` after ``LOST_FRAMES`` consecutive frames with ``fit > lost_fit``.
While lost, the output holds the last good estimate (SPEC §7); internally
the filter keeps trying from its own estimate with the velocities zeroed,
from the last good estimate and from the known start pose ``theta0_rad``
(the thesis's keypress pose), coarse to fine; whichever fits best is kept,
and the track is back once the fit is good again.  :meth:`ArmTracker.init` (the control message / CLI flag)
restarts from the known pose.

Multi-scale measurements (thesis §4.1): at scale 3 the samples lie 3× further
across and read a silhouette blurred 3× more, which widens the capture range
from about ±10 px to ±30 px.  They run coarse-to-fine while lost, and, with
``adaptive=True``, whenever the predicted boundaries move more than
``ADAPTIVE_PX`` per frame (velocity-adaptive measurements).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common.camera import Camera

from .arm import (ACROSS_PX, ALONG, ArmModel, arm_contour, check_shoulder_in_view, contour_ends,
                  sample_points_ends)
from .ekf import constant_velocity, predict, update_implicit
from .segment import BackgroundModel, Segmenter, bilinear_grad

#: tunables (documented in docs/tracker.md)
Q_ACCEL = 30.0  # (rad/s²)²/Hz, white-noise angular acceleration per joint
R_SAMPLE = 0.15 ** 2  # variance of one silhouette sample
P0_ANGLE = 0.05 ** 2
P0_VEL = 0.5 ** 2
LOST_FIT = 0.03
RECOVER_FIT = 0.006
LOST_FRAMES = 4
GOOD_FRAMES = 3
THETA_DOT_MAX = 20.0  # rad/s clamp against divergence
COARSE = 3  # scale of the coarse measurements (offsets and blur × 3)
ADAPTIVE_PX = 6.0  # predicted boundary motion per frame above which coarse ones are added


def _phi(x):
    return 0.5 * (1.0 + np.vectorize(math.erf)(x / math.sqrt(2.0)))


@dataclass
class TrackerConfig:
    """Q, R and the track-state thresholds (see module docstring)."""

    q_accel: float = Q_ACCEL
    r_sample: float = R_SAMPLE
    p0_angle: float = P0_ANGLE
    p0_vel: float = P0_VEL
    lost_fit: float = LOST_FIT
    recover_fit: float = RECOVER_FIT
    lost_frames: int = LOST_FRAMES
    good_frames: int = GOOD_FRAMES
    iterations: int = 2  # iterated EKF: re-linearise once at the updated estimate
    sigma_px: float = 3.0
    k_sigma: float = 3.0
    alpha: float = 0.02
    across_px: tuple = tuple(ACROSS_PX)
    along: tuple = tuple(ALONG)
    adaptive: bool = False  # velocity-adaptive multi-scale measurements (§4.1)
    #: outward shift of the expected edge: the 3σ test fires on pixels the arm barely
    #: covers, which dilates the binary silhouette by up to half a pixel
    edge_bias_px: float = 0.5
    roi: bool = True  # segment only around the predicted arm while tracking
    #: residual scale above which a sample's variance grows as (h / c)² (0: off, as the thesis)
    robust_c: float = 0.2
    #: beyond the thesis (§4.1 future work): estimate the 7 shape parameters online as
    #: random-walk states of the filter (their Jacobian columns by central differences)
    refine_shape: bool = False
    shape_sd0_m: float = 0.02  # prior std of the supplied lengths and radii
    shape_q: float = 0.0  # random-walk variance per second (m²/s); 0: constant
    shape_params: tuple = (0, 1)  # which of L12 L23 L34 r12 r21 r23 r32 (indices)
    impl: str = "numba"


@dataclass
class TrackResult:
    frame: int
    theta_rad: np.ndarray
    theta_dot_rad_s: np.ndarray
    joints_m: np.ndarray
    cov_diag: np.ndarray
    state: str
    fit: float
    n_valid: int
    estimate_rad: np.ndarray = field(default=None)  # the filter's own (also while lost)
    shape: np.ndarray = field(default=None)  # the 7 shape parameters in use


class ArmTracker:
    """Track one arm in a sequence of YCrCb frames.

    Parameters
    ----------
    arm : ArmModel
    camera : Camera
        With extrinsics (world → camera).
    background : BackgroundModel
    rate_hz : float
        Frame rate of the input (the filter's time step is 1/rate_hz).
    config : TrackerConfig, optional

    Raises
    ------
    ValueError
        Missing background model, a camera without extrinsics, or a background
        model whose size differs from the camera's.
    common.errors.InputError
        The shoulder projects outside the image.
    """

    def __init__(self, arm: ArmModel, camera: Camera, background: BackgroundModel | None,
                 rate_hz: float = 30.0, config: TrackerConfig | None = None):
        if background is None:
            raise ValueError("background model is missing: the tracker needs frames of the "
                             "empty scene (--background)")
        if not camera.has_extrinsics:
            raise ValueError(f"camera {camera.id!r} has no extrinsics (rvec/tvec): the tracker "
                             "needs the camera pose in the world frame of the arm")
        if background.shape != (camera.height, camera.width):
            raise ValueError(f"background model is {background.shape[1]}x{background.shape[0]}, "
                             f"camera {camera.id!r} is {camera.width}x{camera.height}")
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        check_shoulder_in_view(arm, camera)
        self.arm, self.cam = arm, camera
        self.cfg = config or TrackerConfig()
        self.dt = 1.0 / rate_hz
        self.seg = Segmenter(background, k_sigma=self.cfg.k_sigma, alpha=self.cfg.alpha,
                             sigma_px=self.cfg.sigma_px, impl=self.cfg.impl)
        F, Q = constant_velocity(4, self.dt, self.cfg.q_accel)
        self.ns = len(self.cfg.shape_params) if self.cfg.refine_shape else 0
        self._sidx = np.asarray(self.cfg.shape_params, int)
        n = 8 + self.ns
        self.F, self.Q = np.eye(n), np.zeros((n, n))
        self.F[:8, :8], self.Q[:8, :8] = F, Q
        self.Q[8:, 8:] = np.eye(self.ns) * self.cfg.shape_q * self.dt
        self._shape0 = arm.shape
        self.frame_index = -1
        self.last_silhouette = None
        self.init()

    # -- state ----------------------------------------------------------
    def init(self, theta_rad=None) -> None:
        """(Re)start from the known pose (the thesis's keypress)."""
        th = self.arm.theta0_rad if theta_rad is None else np.asarray(theta_rad, float)
        self.x = np.concatenate([th, np.zeros(4), np.zeros(self.ns)])
        self.P = np.diag([self.cfg.p0_angle] * 4 + [self.cfg.p0_vel] * 4
                         + [self.cfg.shape_sd0_m ** 2] * self.ns)
        self.state = "init"
        self._good = 0
        self._bad = 0
        self.last_good = self.x.copy()
        self.last_good_P = self.P.copy()

    # -- measurements ---------------------------------------------------
    def arm_at(self, x) -> ArmModel:
        """The arm model with the shape of state x (the supplied one unless refining)."""
        if not self.ns:
            return self.arm
        shape = self._shape0.copy()
        shape[self._sidx] += x[8:]
        return self.arm.with_shape(np.maximum(shape, 0.5 * self._shape0))

    def _hyp(self, theta, widen: float = 4.0):
        """A restart hypothesis (x, P) at θ that keeps the current shape estimate."""
        x = np.concatenate([theta, np.zeros(4), self.x[8:]])
        P = np.zeros((len(x), len(x)))
        P[:8, :8] = np.diag([self.cfg.p0_angle * widen] * 4 + [self.cfg.p0_vel] * 4)
        P[8:, 8:] = self.P[8:, 8:]
        return x, P

    def measure(self, sil: np.ndarray, theta: np.ndarray, scale: int = 1, x=None):
        """Residuals h (S,), Jacobian C (S, 8) and the valid mask of the samples at θ.

        ``scale`` > 1 is the coarse measurement of thesis §4.1: offsets across
        × scale on the silhouette blurred with σ × scale (see :meth:`silhouette`).
        """
        across = np.asarray(self.cfg.across_px, float) * scale
        arm = self.arm if x is None else self.arm_at(x)
        ends, d_ends = self._contour(arm, theta)
        uv, duv, off = sample_points_ends(ends, d_ends, self.cfg.along, across)
        self._uv = uv
        val, grad = bilinear_grad(sil, uv, self.cfg.impl)
        ok = np.isfinite(val)
        expected = self._expected(off, scale)
        h = np.where(ok, val - expected, 0.0)
        C = np.zeros((len(h), 8 + self.ns))
        C[:, :4] = np.einsum("sa,sal->sl", grad, duv)
        if self.ns and x is not None:
            step = 1e-4
            for k in range(self.ns):
                xs = x.copy()
                xs[8 + k] += step
                up = sample_points_ends(*self._contour(self.arm_at(xs), theta),
                                        self.cfg.along, across)[0]
                xs[8 + k] -= 2 * step
                dn = sample_points_ends(*self._contour(self.arm_at(xs), theta),
                                        self.cfg.along, across)[0]
                C[:, 8 + k] = np.einsum("sa,sa->s", grad, (up - dn) / (2 * step))
        C[~ok] = 0
        return h, C, ok

    def _expected(self, off, scale=1):
        key = (scale, self.cfg.sigma_px, self.cfg.edge_bias_px, len(off))
        cache = self.__dict__.setdefault("_exp_cache", {})
        if key not in cache:
            cache[key] = _phi(-(np.asarray(off) - self.cfg.edge_bias_px)
                              / (self.cfg.sigma_px * scale))
        return cache[key]

    def silhouette(self, scale: int):
        """The current silhouette at a measurement scale (1: the blurred one of this frame)."""
        if scale == 1:
            return self.last_silhouette
        if scale not in self._coarse:
            from .segment import blur_cv2, blur_numpy

            blur = blur_numpy if self.cfg.impl == "numpy" else blur_cv2
            self._coarse[scale] = blur(self.seg.fg, self.cfg.sigma_px * scale)
        return self._coarse[scale]

    def _image_speed_px(self, x) -> float:
        _, d_ends = self._contour(self.arm_at(x), x[:4])
        return float(np.abs(np.einsum("bekl,l->bek", d_ends, x[4:8])).max() * self.dt)

    def _contour(self, arm, theta):
        """Boundary ends and derivatives: numba kernel, or the numpy reference."""
        if self.cfg.impl == "numba":
            return contour_ends(arm, self.cam, theta)
        c = arm_contour(arm, self.cam, theta)
        return c.ends_px, c.d_ends

    def _fit(self, sil, x):
        h, _, ok = self.measure(sil, x[:4], 1, x)
        return fit_quality(h[ok])

    def _update(self, x0, P0, scales=None):
        """Implicit update(s) of the prior (x0, P0), one per entry of ``scales``.

        Returns x, P, fit (at scale 1), n_valid.
        """
        if scales is None:
            scales = [1] * max(1, self.cfg.iterations)
        xi, Pi = x0, P0
        ok = None
        for it, sc in enumerate(scales):
            x_lin = xi
            h, C, ok = self.measure(self.silhouette(sc), xi[:4], sc, xi)
            if not ok.any():
                return x0, P0, 1.0, 0
            R = np.full(len(h), self.cfg.r_sample)
            if self.cfg.robust_c > 0:
                # robust weights (beyond the thesis): a sample far off its expected value
                # sees an occluder, the torso or the other arm, not this arm's edge
                R *= np.maximum(1.0, (h / self.cfg.robust_c) ** 2)
            xi, Pi, _ = update_implicit(x0, P0, h, C, R, None if it == 0 else xi)
        xi[4:8] = np.clip(xi[4:8], -THETA_DOT_MAX, THETA_DOT_MAX)
        # the fit at the posterior, to first order from the last linearisation (scale 1):
        # saves a contour evaluation per frame
        h_post = h + C @ (xi - x_lin)
        self._last_uv = self._uv
        return xi, Pi, fit_quality(h_post[ok]), int(ok.sum())

    def _roi(self, margin_px: float = 48.0):
        """Box around the last frame's samples (the arm moves little in a frame)."""
        uv = getattr(self, "_last_uv", None)
        if uv is None or not np.isfinite(uv).any():
            return None
        lo = np.nanmin(uv, axis=0) - margin_px
        hi = np.nanmax(uv, axis=0) + margin_px
        return (lo[0], lo[1], hi[0] + 1, hi[1] + 1)

    # -- one frame ------------------------------------------------------
    def step(self, frame: np.ndarray) -> TrackResult:
        """Track one YCrCb frame (H, W, 3) uint8; never raises on a bad fit.

        Raises ValueError only for a frame of the wrong size or type.
        """
        self.frame_index += 1
        cfg = self.cfg
        xp, Pp = predict(self.x, self.P, self.F, self.Q)
        roi = None
        fast = False
        if self.state == "tracking":
            try:
                if cfg.roi:
                    roi = self._roi()
                fast = cfg.adaptive and self._image_speed_px(xp) > ADAPTIVE_PX
            except ValueError:
                roi = None
        sil = self.seg(frame, None if fast else roi)
        self.last_silhouette = sil
        self._coarse = {}
        its = max(1, cfg.iterations)
        if self.state == "lost":
            scales = [COARSE] * 2 + [1] * its  # coarse to fine, to re-acquire (§4.1)
        elif fast:
            scales = [COARSE] + [1] * its  # velocity-adaptive measurements (§4.1)
        else:
            scales = [1] * its
        try:
            x, P, fit, nv = self._update(xp, Pp, scales)
        except (ValueError, np.linalg.LinAlgError):  # arm behind the camera, singular P
            x, P, fit, nv = xp, Pp, 1.0, 0
        if self.state == "lost":
            # try again from the last good estimate (the arm is usually still near it
            # after an occlusion) and from the known pose; keep the best fitting hypothesis
            for start in (self.last_good[:4], self.arm.theta0_rad):
                xr, Pr = self._hyp(start)
                fr = 1.0
                try:
                    for _ in range(2):
                        xr, Pr = predict(xr, Pr, self.F, self.Q)
                        xr, Pr, fr, nr = self._update(xr, Pr, scales)
                except (ValueError, np.linalg.LinAlgError):
                    fr = 1.0
                if fr < fit:
                    x, P, fit, nv = xr, Pr, fr, nr
            x = x.copy()
            x[4:8] = 0.0  # do not coast on velocities while lost
        if not np.isfinite(x).all() or not np.isfinite(P).all():
            x, P, fit = self.last_good.copy(), self.last_good_P.copy(), 1.0
        self.x, self.P = x, P
        good = fit <= cfg.recover_fit
        bad = fit > cfg.lost_fit
        self._bad = self._bad + 1 if bad else 0
        self._good = self._good + 1 if good else 0
        if self.state in ("init", "lost"):
            if self._good >= cfg.good_frames:
                self.state = "tracking"
        elif self._bad >= cfg.lost_frames:
            self.state = "lost"
            # entering lost: widen the covariance so that the filter can re-acquire
            self.x, self.P = self._hyp(self.x[:4])
        if self.state != "lost" and not bad:
            self.last_good, self.last_good_P = self.x.copy(), self.P.copy()
        out = self.last_good if self.state == "lost" else self.x
        Pout = self.last_good_P if self.state == "lost" else self.P
        arm = self.arm_at(out)
        J = arm_joints(arm, out[:4])
        return TrackResult(self.frame_index, out[:4].copy(), out[4:8].copy(), J,
                           np.diag(Pout)[:8].copy(), self.state, fit, nv, self.x[:4].copy(),
                           arm.shape)


FIT_KEEP = 0.8


def fit_quality(h: np.ndarray) -> float:
    """Mean of the smallest ``FIT_KEEP`` of the squared residuals (1.0 when none).

    Trimmed, because a correct fit still has saturated samples where the arm
    touches the torso or crosses the other arm.
    """
    if len(h) == 0:
        return 1.0
    e = np.sort(h * h)
    return float(e[: max(1, int(len(e) * FIT_KEEP))].mean())


def arm_joints(arm: ArmModel, theta) -> np.ndarray:
    from .arm import forward_kinematics

    return forward_kinematics(arm, theta)[0]
