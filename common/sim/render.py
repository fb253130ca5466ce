"""Camera frames of the simulated studio: bulbs as pixel-integrated Gaussian spots.

Image model (8-bit gray, one electron per DN)
--------------------------------------------
* Background: ``background_dn`` (8 DN) with shot noise and read noise
  (``read_noise_dn``, 2 DN), drawn as one Gaussian of variance
  ``background_dn + read_noise_dn²`` (the Poisson law of 8 electrons is close to it).  The full-frame noise comes from a bank of
  pregenerated noise frames (``noise_bank`` frames, each a little larger than
  the image) of which every frame takes a randomly placed window: the noise of
  two frames is independent unless they draw the same frame *and* offset.
* A bulb of diameter ``bulb_m`` at distance ``d`` from the camera is an
  isotropic Gaussian of width ``sigma² = psf_sigma_px² + (f·bulb_m / (4 d))²``
  (the optics' blur plus the disc of the translucent bulb, a disc of radius R
  having sigma R/2: about 3 px FWHM, smaller far away).  Its flux falls as
  ``1/d²``; the gain is set so that a bulb at the camera's distance to the
  volume centre peaks at ``peak_dn`` (190 DN); nearer bulbs get brighter until
  their disc is resolved, farther ones dimmer.  The spot is integrated over
  each pixel's square (erf), gets shot noise, and saturates at 255.
* ``noise_px``: the spot centre is displaced by N(0, noise_px²) per axis before
  rendering, independently for every camera, frame and bulb — a position noise
  *in addition to* the photometric noise (vibration, bulb asymmetry, what the
  detector's own noise floor does not model).
* Occlusion: bulbs behind the actor's capsules (:mod:`~common.sim.occlusion`),
  behind the camera or outside the image are not drawn.
* Motion blur (``exposure_s`` > 0): the spot is smeared along its image motion
  during the exposure, centred on the frame time.
* Stray spots (``stray`` > 0): that many fixed bright blobs per camera — round
  lamps (some as small as a bulb, which the detector cannot tell from one) and
  elongated reflections — with a slight flicker.

Only patches around the spots are computed; the rest of the frame is the noise
window (a 640x480 frame of the walk: ~0.15 ms, the numpy twins ~1.2 ms).  Two numba kernels do the per-frame work: :func:`visible_kernel` (the
occlusion test of :func:`~common.sim.occlusion.visible_from`, its numpy twin)
and :func:`draw_kernel` (the pixel-integrated spots, their shot noise, rounding
and saturation written straight into the uint8 frame; its numpy twin is
``Renderer(..., impl="numpy")``).  Both take the same random draws in the same
order as their twins, so the frames are the same (up to the last bit of
``math.erf`` against ``scipy.special.erf``: at most 1 DN at a pixel whose value
falls on a rounding boundary; tested).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.special import erf

from ..camera import Camera
from .occlusion import visible_from
from .rig import TARGET_M

BACKGROUND_DN = 8.0
READ_NOISE_DN = 2.0
PEAK_DN = 190.0
PSF_SIGMA_PX = 1.1
BULB_M = 0.01
NOISE_BANK = 4
BANK_PAD = 32
PATCH_SIGMAS = 4.0
MAX_SUBSPOTS = 12

# visibility codes in RenderInfo.state
VISIBLE, OUTSIDE, OCCLUDED, ABSENT = 0, 1, 2, 3
IMPLS = ("numba", "numpy")
_NO_STREAK = np.zeros((0, 2))
_NO_CAPS = np.zeros((0, 3))
_NO_RADII = np.zeros(0)


# -- numba kernels (numpy twins: occlusion.visible_from, Renderer._draw_numpy) -----------------
@njit(cache=True)
def _clip01(x):
    return 0.0 if x < 0.0 else (1.0 if x > 1.0 else x)


@njit(cache=True)
def _hidden(center, px, py, pz, cap_a, cap_b, cap_r, margin):
    """The bulb at (px, py, pz) (finite) is hidden from ``center`` by a capsule: the test of
    :func:`common.sim.occlusion.visible_from` for one bulb, in the same operations and order.
    Capsules with a non-finite end or radius hide nothing (NaN distances in the twin)."""
    eps = 1e-18
    for k in range(cap_r.shape[0]):
        ax, ay, az = cap_a[k, 0], cap_a[k, 1], cap_a[k, 2]
        bx, by, bz = cap_b[k, 0], cap_b[k, 1], cap_b[k, 2]
        r = cap_r[k] + margin
        if not (np.isfinite(ax) and np.isfinite(ay) and np.isfinite(az)
                and np.isfinite(bx) and np.isfinite(by) and np.isfinite(bz)
                and np.isfinite(r)):
            continue
        # bulb inside the capsule (point_segment_distance < r): this capsule is ignored
        abx, aby, abz = bx - ax, by - ay, bz - az
        L2 = abx * abx + aby * aby + abz * abz
        if L2 > 1e-18:
            t = _clip01(((px - ax) * abx + (py - ay) * aby + (pz - az) * abz) / L2)
        else:
            t = 0.0
        dx = px - (ax + t * abx)
        dy = py - (ay + t * aby)
        dz = pz - (az + t * abz)
        if math.sqrt(dx * dx + dy * dy + dz * dz) < r:
            continue
        # segment camera -> bulb against the axis (occlusion.segment_distance)
        d1x, d1y, d1z = px - center[0], py - center[1], pz - center[2]
        rx, ry, rz = center[0] - ax, center[1] - ay, center[2] - az
        a = d1x * d1x + d1y * d1y + d1z * d1z
        e = abx * abx + aby * aby + abz * abz
        f = abx * rx + aby * ry + abz * rz
        c = d1x * rx + d1y * ry + d1z * rz
        b = d1x * abx + d1y * aby + d1z * abz
        a_ok = a > eps
        e_ok = e > eps
        denom = a * e - b * b
        s = (b * f - c * e) / denom if denom > eps * max(a * e, eps) else 0.0
        s = _clip01(s)
        t = (b * s + f) / e if e_ok else 0.0
        t_c = _clip01(t)
        if t != t_c:
            s = _clip01((b * t_c - c) / (a if a_ok else 1.0))
        t = t_c
        if (not e_ok) and a_ok:
            s = _clip01(-c / a)
        if not a_ok:
            s = 0.0
            t = _clip01(f / e) if e_ok else 0.0
        qx = (center[0] + s * d1x) - (ax + t * abx)
        qy = (center[1] + s * d1y) - (ay + t * aby)
        qz = (center[2] + s * d1z) - (az + t * abz)
        if math.sqrt(qx * qx + qy * qy + qz * qz) < r:
            return True
    return False


@njit(cache=True)
def visible_kernel(center, xyz, cap_a, cap_b, cap_r, margin, out):
    """``out[m]``: bulb ``xyz[m]`` not hidden by a capsule from ``center`` (numpy twin:
    :func:`common.sim.occlusion.visible_from`); non-finite rows are not visible."""
    for m in range(xyz.shape[0]):
        px, py, pz = xyz[m, 0], xyz[m, 1], xyz[m, 2]
        if not (np.isfinite(px) and np.isfinite(py) and np.isfinite(pz)):
            out[m] = False
        else:
            out[m] = not _hidden(center, px, py, pz, cap_a, cap_b, cap_r, margin)


@njit(cache=True)
def project_kernel(xyz, Rm, tv, intr, dist5, width, height, margin, center, cap_a, cap_b,
                   cap_r, uv, state, dist):
    """Pixels, visibility state and camera distance of bulbs ``xyz`` (M, 3) into ``uv`` (M, 2),
    ``state`` (M,) int8 and ``dist`` (M,): the numpy ``Renderer.project`` (world to camera
    ``Rm @ x + tv``, pinhole with Brown distortion ``dist5`` = k1 k2 p1 p2 k3, ``intr`` = fx fy
    cx cy, image test with ``margin``, capsule occlusion) per bulb.  NaN ``uv`` where not
    projectable (absent or behind the camera)."""
    k1, k2, p1, p2, k3 = dist5[0], dist5[1], dist5[2], dist5[3], dist5[4]
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    for m in range(xyz.shape[0]):
        X, Y, Z = xyz[m, 0], xyz[m, 1], xyz[m, 2]
        ddx, ddy, ddz = X - center[0], Y - center[1], Z - center[2]
        dist[m] = math.sqrt(ddx * ddx + ddy * ddy + ddz * ddz)
        uv[m, 0] = np.nan
        uv[m, 1] = np.nan
        if not (np.isfinite(X) and np.isfinite(Y) and np.isfinite(Z)):
            state[m] = ABSENT
            continue
        xc = X * Rm[0, 0] + Y * Rm[0, 1] + Z * Rm[0, 2] + tv[0]
        yc = X * Rm[1, 0] + Y * Rm[1, 1] + Z * Rm[1, 2] + tv[1]
        zc = X * Rm[2, 0] + Y * Rm[2, 1] + Z * Rm[2, 2] + tv[2]
        if not zc > 1e-9:
            state[m] = OUTSIDE
            continue
        x = xc / zc
        y = yc / zc
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        u = fx * xd + cx
        v = fy * yd + cy
        uv[m, 0] = u
        uv[m, 1] = v
        if not (np.isfinite(u) and u >= -0.5 + margin and u <= width - 0.5 - margin
                and v >= -0.5 + margin and v <= height - 0.5 - margin):
            state[m] = OUTSIDE
        elif _hidden(center, X, Y, Z, cap_a, cap_b, cap_r, 0.0):
            state[m] = OCCLUDED
        else:
            state[m] = VISIBLE


@njit(cache=True)
def draw_kernel(img, uv, amp, sx, sy, streak, R, normals, max_subspots):
    """Add pixel-integrated Gaussian spots with shot noise into the uint8 ``img`` in place.

    Spot ``i``: centre ``uv[i]``, amplitude ``amp[i]``, widths ``sx[i]``, ``sy[i]``; with
    ``streak`` (n, 2) (an empty array: none) smeared along ``streak[i]`` as
    ``ceil(|streak| / 0.5)`` (1..``max_subspots``) sub-spots.  Its (2R+1)² patch, origin
    ``floor(uv[i]) - R``, gets shot noise ``sqrt(value) * normals[i]``, is rounded (half to
    even) and added to the image with saturation at 0 and 255, spot after spot — the
    computation of the numpy twin ``Renderer._draw_numpy`` pixel for pixel."""
    H, W = img.shape
    n = uv.shape[0]
    P = 2 * R + 1
    has_streak = streak.shape[0] > 0
    acc = np.empty((P, P))
    ex = np.empty(P + 1)
    ey = np.empty(P + 1)
    gx = np.empty(P)
    gy = np.empty(P)
    sq2 = math.sqrt(2.0)
    for i in range(n):
        fx0 = math.floor(uv[i, 0])
        fy0 = math.floor(uv[i, 1])
        x0 = int(fx0) - R
        y0 = int(fy0) - R
        nsub = 1
        if has_streak:
            ln = math.sqrt(streak[i, 0] * streak[i, 0] + streak[i, 1] * streak[i, 1])
            q = math.ceil(ln / 0.5)
            nsub = max_subspots if q > max_subspots else (1 if q < 1 else int(q))
        a = amp[i] / nsub
        vol = a * 2 * math.pi * sx[i] * sy[i]
        rx = 1.0 / (sq2 * sx[i])
        ry = 1.0 / (sq2 * sy[i])
        acc[:, :] = 0.0
        for j in range(nsub):
            if has_streak:
                frac = (j + 0.5) / nsub - 0.5
                cx = uv[i, 0] + frac * streak[i, 0]
                cy = uv[i, 1] + frac * streak[i, 1]
            else:
                cx = uv[i, 0] + 0.0
                cy = uv[i, 1] + 0.0
            for p in range(P + 1):
                ex[p] = math.erf(((fx0 + (p - R)) - 0.5 - cx) * rx)
                ey[p] = math.erf(((fy0 + (p - R)) - 0.5 - cy) * ry)
            for p in range(P):
                gx[p] = 0.5 * (ex[p + 1] - ex[p])
                gy[p] = 0.5 * (ey[p + 1] - ey[p])
            for p in range(P):
                vg = vol * gy[p]
                for q in range(P):
                    acc[p, q] += vg * gx[q]
        ya = max(y0, 0)
        yb = min(y0 + P, H)
        xa = max(x0, 0)
        xb = min(x0 + P, W)
        for y in range(ya, yb):
            p = y - y0
            for x in range(xa, xb):
                q = x - x0
                v = acc[p, q]
                v = v + math.sqrt(v) * normals[i, p, q]
                w = img[y, x] + np.rint(v)
                img[y, x] = np.uint8(0.0 if w < 0.0 else (255.0 if w > 255.0 else w))


def _warm_up() -> None:
    """Compile (or load from numba's cache) the kernels now, on empty inputs (no random
    draws): a capture node's first simulated frame is then not late by the compilation."""
    if _WARM:
        return
    z2, z1 = np.zeros((0, 2)), np.zeros(0)
    project_kernel(np.zeros((0, 3)), np.eye(3), np.zeros(3), np.ones(4), np.zeros(5), 1, 1, 1.0,
                   np.zeros(3), _NO_CAPS, _NO_CAPS, _NO_RADII, z2.copy(), np.zeros(0, np.int8),
                   z1.copy())
    draw_kernel(np.zeros((1, 1), np.uint8), z2, z1, z1, z1, _NO_STREAK, 1, np.zeros((0, 3, 3)),
                MAX_SUBSPOTS)
    _WARM.append(True)


_WARM: list = []


@dataclass
class RenderInfo:
    """What one rendered frame shows.

    Attributes
    ----------
    uv_px : (M, 2) true distorted pixel position of every bulb (before ``noise_px``), NaN
        where not drawn.
    state : (M,) int8: VISIBLE, OUTSIDE (behind the camera or off the image), OCCLUDED,
        ABSENT (no position).
    peak_dn : (M,) Gaussian amplitude drawn (NaN where not drawn).
    sigma_px : (M,) spot width (NaN where not drawn).
    distance_m : (M,) camera-bulb distance.
    """

    uv_px: np.ndarray
    state: np.ndarray
    peak_dn: np.ndarray
    sigma_px: np.ndarray
    distance_m: np.ndarray


class Renderer:
    """Renders one camera's frames.

    Parameters
    ----------
    camera : Camera
        With extrinsics.
    rng : numpy Generator or seed
    background_dn, read_noise_dn, peak_dn, psf_sigma_px, bulb_m : float
        Image model (module docstring).
    noise_px : float
        Extra spot position noise, pixels (standard deviation per axis).
    exposure_s : float
        Exposure for motion blur (0 = none; the thesis's shutter was 1/2000 s).
    stray : int
        Stray bright spots in this camera.
    noise_bank : int
        Pregenerated full-frame noise frames.
    impl : "numba" (default) or "numpy"
        The spot and occlusion kernels, or their numpy twins (the same frames; tests).
    """

    def __init__(self, camera: Camera, rng=None, *, background_dn: float = BACKGROUND_DN,
                 read_noise_dn: float = READ_NOISE_DN, peak_dn: float = PEAK_DN,
                 psf_sigma_px: float = PSF_SIGMA_PX, bulb_m: float = BULB_M,
                 noise_px: float = 0.0, exposure_s: float = 0.0, stray: int = 0,
                 noise_bank: int = NOISE_BANK, impl: str = "numba"):
        if impl not in IMPLS:
            raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
        self.impl = impl
        if not camera.has_extrinsics:
            raise ValueError(f"camera {camera.id} has no extrinsics: cannot render")
        for name, v in (("noise_px", noise_px), ("exposure_s", exposure_s),
                        ("read_noise_dn", read_noise_dn), ("background_dn", background_dn)):
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {v!r}")
        if not (isinstance(stray, (int, np.integer)) and stray >= 0):
            raise ValueError(f"stray must be a non-negative integer, got {stray!r}")
        self.camera = camera
        self.rng = np.random.default_rng(rng)
        self.H, self.W = camera.height, camera.width
        self.background_dn = float(background_dn)
        self.read_noise_dn = float(read_noise_dn)
        self.psf_sigma_px = float(psf_sigma_px)
        self.bulb_m = float(bulb_m)
        self.noise_px = float(noise_px)
        self.exposure_s = float(exposure_s)
        self.center = camera.center_m
        # the camera model as project_kernel takes it (the extrinsics are fixed)
        self._center = np.ascontiguousarray(self.center, np.float64)
        self._Rm = np.ascontiguousarray(camera.R, np.float64)
        self._tv = np.ascontiguousarray(camera.tvec, np.float64).reshape(3)
        self._intr = np.array([camera.fx, camera.fy, camera.cx, camera.cy], np.float64)
        self._dist5 = np.ascontiguousarray(camera.dist, np.float64).reshape(5)
        f = 0.5 * (camera.fx + camera.fy)
        self._f = f
        d_ref = float(np.linalg.norm(np.asarray(TARGET_M) - self.center))
        self.flux_ref = peak_dn * 2 * math.pi * self._sigma2(d_ref)  # DN·px² at d_ref
        self.d_ref = d_ref
        bank_shape = (max(int(noise_bank), 1), self.H + BANK_PAD, self.W + BANK_PAD)
        # background shot noise (Poisson, variance = mean at 1 e-/DN) and read noise, in the
        # Gaussian approximation: one normal draw of variance bg + read^2 per pixel
        bank = self.rng.standard_normal(bank_shape, dtype=np.float32)
        bank *= math.sqrt(self.background_dn + self.read_noise_dn ** 2)
        bank += self.background_dn + 0.5
        np.clip(bank, 0, 255, out=bank)
        self._bank = bank.astype(np.uint8)  # +0.5 then truncation = rounding
        self._stray = self._make_stray(int(stray))
        if impl == "numba":
            _warm_up()


    # -- model ------------------------------------------------------------------
    def _sigma2(self, d):
        return self.psf_sigma_px ** 2 + (self._f * self.bulb_m / (4.0 * np.asarray(d))) ** 2

    def spot_model(self, distance_m):
        """Gaussian amplitude (DN) and sigma (px) of a bulb at ``distance_m``."""
        s2 = self._sigma2(distance_m)
        flux = self.flux_ref * (self.d_ref / np.asarray(distance_m)) ** 2
        return flux / (2 * math.pi * s2), np.sqrt(s2)

    def _make_stray(self, n):
        out = []
        for i in range(n):
            u = self.rng.uniform(10, self.W - 10)
            v = self.rng.uniform(10, self.H * 0.6)  # lamps and reflections sit high, mostly
            kind = i % 3
            if kind == 0:    # small lamp: bulb-like
                out.append((u, v, self.rng.uniform(140, 230), 1.2, 1.2))
            elif kind == 1:  # big lamp
                out.append((u, v, 250.0, self.rng.uniform(2.5, 4.0), self.rng.uniform(2.5, 4.0)))
            else:            # streak reflection
                out.append((u, v, self.rng.uniform(100, 200), self.rng.uniform(4.0, 7.0), 1.0))
        return out

    # -- frames ---------------------------------------------------------------------
    def noise_frame(self) -> np.ndarray:
        """A background frame (H, W) uint8: a random window of the noise bank (a copy)."""
        k = int(self.rng.integers(self._bank.shape[0]))
        dy = int(self.rng.integers(BANK_PAD + 1))
        dx = int(self.rng.integers(BANK_PAD + 1))
        return self._bank[k, dy:dy + self.H, dx:dx + self.W].copy()

    def project(self, xyz_m, cap_a_m=None, cap_b_m=None, cap_r_m=None):
        """Pixels (M, 2), state (M,), distance (M,) of bulbs (M, 3) with occlusion."""
        if self.impl == "numpy":
            return self._project_numpy(xyz_m, cap_a_m, cap_b_m, cap_r_m)
        # small inputs copied (C order, writable): one compiled signature of the kernel
        xyz = np.array(xyz_m, np.float64).reshape(-1, 3)
        M = len(xyz)
        uv = np.empty((M, 2))
        state = np.empty(M, np.int8)
        dist = np.empty(M)
        if cap_r_m is not None and len(cap_r_m):
            A = np.array(cap_a_m, np.float64).reshape(-1, 3)
            B = np.array(cap_b_m, np.float64).reshape(-1, 3)
            r = np.array(cap_r_m, np.float64).reshape(-1)
        else:
            A = B = _NO_CAPS
            r = _NO_RADII
        project_kernel(xyz, self._Rm, self._tv, self._intr, self._dist5, self.W, self.H, 1.0,
                       self._center, A, B, r, uv, state, dist)
        return uv, state, dist

    def _project_numpy(self, xyz_m, cap_a_m=None, cap_b_m=None, cap_r_m=None):
        """Numpy twin of :func:`project_kernel` (through ``Camera.project`` and
        :func:`~common.sim.occlusion.visible_from`)."""
        xyz = np.asarray(xyz_m, float).reshape(-1, 3)
        M = len(xyz)
        state = np.full(M, VISIBLE, np.int8)
        finite = np.all(np.isfinite(xyz), axis=1)
        state[~finite] = ABSENT
        uv = np.full((M, 2), np.nan)
        if finite.any():
            uv[finite] = self.camera.project(xyz[finite])
        inside = np.isfinite(uv[:, 0]) & self.camera.in_image(np.nan_to_num(uv, nan=-1e9),
                                                              margin=1.0)
        state[finite & ~inside] = OUTSIDE
        dist = np.linalg.norm(xyz - self.center, axis=1)
        if cap_r_m is not None and len(cap_r_m):
            vis = visible_from(self.center, xyz, cap_a_m, cap_b_m, cap_r_m)
            state[(state == VISIBLE) & ~vis] = OCCLUDED
        return uv, state, dist

    def render(self, xyz_m, cap_a_m=None, cap_b_m=None, cap_r_m=None, xyz_motion_m=None):
        """One frame.

        Parameters
        ----------
        xyz_m : (M, 3) bulb positions at the frame time.
        cap_a_m, cap_b_m, cap_r_m : capsules (K, 3), (K, 3), (K,) or None.
        xyz_motion_m : (M, 3) or None
            Bulb displacement over the exposure (end minus start), for motion blur.

        Returns
        -------
        image : (H, W) uint8
        info : RenderInfo
        """
        uv, state, dist = self.project(xyz_m, cap_a_m, cap_b_m, cap_r_m)
        img = self.noise_frame()
        vis = state == VISIBLE
        M = len(state)
        peak = np.full(M, np.nan)
        sig = np.full(M, np.nan)
        if vis.any():
            a, s = self.spot_model(dist[vis])
            peak[vis], sig[vis] = a, s
            centres = uv[vis].copy()
            if self.noise_px > 0:
                centres += self.rng.normal(0.0, self.noise_px, centres.shape)
            streak = None
            if self.exposure_s > 0 and xyz_motion_m is not None:
                xyz = np.asarray(xyz_m, float)[vis]
                dmov = np.asarray(xyz_motion_m, float)[vis]
                p0 = self.camera.project(xyz - 0.5 * dmov)
                p1 = self.camera.project(xyz + 0.5 * dmov)
                streak = np.nan_to_num(p1 - p0)
            self._draw(img, centres, a, s, s, streak)
        if self._stray:
            st = np.array(self._stray)
            flick = 1.0 + 0.03 * self.rng.standard_normal(len(st))
            self._draw(img, st[:, :2], st[:, 2] * flick, st[:, 3], st[:, 4], None)
        info = RenderInfo(np.where(vis[:, None], uv, np.nan), state, peak, sig, dist)
        return img, info

    def _draw(self, img, uv, amp, sx, sy, streak):
        """Add pixel-integrated Gaussian spots (with shot noise) into ``img`` in place."""
        if self.impl == "numpy":
            return self._draw_numpy(img, uv, amp, sx, sy, streak)
        # small inputs copied (C order, writable): one compiled signature of the kernel
        uv = np.array(uv, np.float64).reshape(-1, 2)
        n = len(uv)
        amp = np.array(np.broadcast_to(np.asarray(amp, np.float64), (n,)))
        sx = np.array(np.broadcast_to(np.asarray(sx, np.float64), (n,)))
        sy = np.array(np.broadcast_to(np.asarray(sy, np.float64), (n,)))
        R = int(math.ceil(PATCH_SIGMAS * max(float(sx.max()), float(sy.max()))))
        if streak is not None:
            streak = np.array(streak, np.float64).reshape(-1, 2)
            R += int(math.ceil(0.5 * float(np.abs(streak).max(initial=0.0))))
        else:
            streak = _NO_STREAK
        P = 2 * R + 1
        normals = self.rng.standard_normal((n, P, P))  # the twin's shot-noise draws
        draw_kernel(img, uv, amp, sx, sy, streak, R, normals, MAX_SUBSPOTS)

    def _draw_numpy(self, img, uv, amp, sx, sy, streak):
        """Numpy twin of :func:`draw_kernel` (the same random draws, the same frame)."""
        uv = np.asarray(uv, float).reshape(-1, 2)
        n = len(uv)
        amp = np.broadcast_to(np.asarray(amp, float), (n,))
        sx = np.broadcast_to(np.asarray(sx, float), (n,))
        sy = np.broadcast_to(np.asarray(sy, float), (n,))
        if streak is not None:
            ln = np.linalg.norm(streak, axis=1)
            nsub = np.clip(np.ceil(ln / 0.5).astype(int), 1, MAX_SUBSPOTS)
        else:
            nsub = np.ones(n, int)
        # sub-spots of every spot, all at once
        idx = np.repeat(np.arange(n), nsub)
        frac = np.concatenate([(np.arange(k) + 0.5) / k - 0.5 for k in nsub])
        c = uv[idx] + (0.0 if streak is None else frac[:, None] * streak[idx])
        a = amp[idx] / nsub[idx]
        R = int(math.ceil(PATCH_SIGMAS * max(float(sx.max()), float(sy.max()))))
        if streak is not None:
            R += int(math.ceil(0.5 * float(np.abs(streak).max(initial=0.0))))
        offs = np.arange(-R, R + 1, dtype=np.float64)
        # every spot of one parent shares the parent's patch origin
        x0 = np.floor(uv[:, 0]).astype(int) - R
        y0 = np.floor(uv[:, 1]).astype(int) - R
        xs = x0[idx, None] + R + offs[None]          # pixel columns (S, P)
        ys = y0[idx, None] + R + offs[None]
        rx = 1.0 / (math.sqrt(2.0) * sx[idx])[:, None]
        ry = 1.0 / (math.sqrt(2.0) * sy[idx])[:, None]
        cx, cy = c[:, :1], c[:, 1:]
        gx = 0.5 * (erf((xs + 0.5 - cx) * rx) - erf((xs - 0.5 - cx) * rx))
        gy = 0.5 * (erf((ys + 0.5 - cy) * ry) - erf((ys - 0.5 - cy) * ry))
        vol = (a * 2 * math.pi * sx[idx] * sy[idx])[:, None, None]
        sub = vol * gy[:, :, None] * gx[:, None, :]  # (S, P, P)
        P = 2 * R + 1
        patches = np.zeros((n, P, P))
        np.add.at(patches, idx, sub)
        patches += np.sqrt(patches) * self.rng.standard_normal(patches.shape)  # shot noise
        H, W = self.H, self.W
        for i in range(n):
            xa, ya = x0[i], y0[i]
            xb, yb = xa + P, ya + P
            cxa, cya = max(xa, 0), max(ya, 0)
            cxb, cyb = min(xb, W), min(yb, H)
            if cxa >= cxb or cya >= cyb:
                continue
            region = img[cya:cyb, cxa:cxb]
            add = patches[i, cya - ya:cyb - ya, cxa - xa:cxb - xa]
            region[...] = np.clip(region + np.rint(add), 0, 255).astype(np.uint8)


def render_rate(quick: bool = True, n_frames: int | None = None) -> list[dict]:
    """Rows for ``lumocap bench``: frames/s per camera at 640x480 rendering builtin:walk.

    Measures the simulator's frame path (projection, occlusion, spots, noise) against a
    full-frame baseline that evaluates the same pixel-integrated spots over the whole image
    (:func:`capture_node.spots.spot_expectation` + shot/read noise).
    """
    import time

    from .actors import make_actor
    from .rig import default_rig

    n = n_frames or (60 if quick else 300)
    cal = default_rig(4)
    cam = cal.cameras[0]
    actor = make_actor("builtin:walk", seconds=max(n / 60.0, 1.0), rng=0)
    r = Renderer(cam, rng=0)
    T = actor.n_frames
    r.render(actor.xyz_m[0], actor.cap_a_m[0], actor.cap_b_m[0], actor.cap_r_m)  # warm up
    t0 = time.perf_counter()
    n_spots = 0
    for i in range(n):
        k = i % T
        img, info = r.render(actor.xyz_m[k], actor.cap_a_m[k], actor.cap_b_m[k], actor.cap_r_m)
        n_spots += int((info.state == VISIBLE).sum())
    ms = (time.perf_counter() - t0) / n * 1e3
    # the numpy twins of the kernels, same frames
    rn = Renderer(cam, rng=0, impl="numpy")
    t0 = time.perf_counter()
    for i in range(n):
        k = i % T
        rn.render(actor.xyz_m[k], actor.cap_a_m[k], actor.cap_b_m[k], actor.cap_r_m)
    numpy_ms = (time.perf_counter() - t0) / n * 1e3
    row = {"bench": "spine", "case": "render 640x480",
           "impl": "sim patches + noise bank, numba kernels", "ms": ms, "per_s": 1e3 / ms,
           "spots_per_frame": n_spots / n, "numpy_twin_ms": numpy_ms}
    try:
        from capture_node.spots import add_noise, spot_expectation
    except ImportError:
        return [row]
    nb = 3 if quick else 10
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for i in range(nb):
        k = i % T
        uv, state, dist = r.project(actor.xyz_m[k], actor.cap_a_m[k], actor.cap_b_m[k],
                                    actor.cap_r_m)
        vis = state == VISIBLE
        a, s = r.spot_model(dist[vis])
        exp = spot_expectation((cam.height, cam.width), uv[vis], a, s, BACKGROUND_DN)
        add_noise(exp, rng, READ_NOISE_DN)
    base_ms = (time.perf_counter() - t0) / nb * 1e3
    row["baseline_impl"] = "full-frame erf + Poisson (capture_node.spots)"
    row["baseline_ms"] = base_ms
    row["speedup"] = base_ms / ms
    return [row]
