"""Ground-truth spot frames for the detector's tests and benchmark (independent of the simulator).

Spots are pixel-integrated isotropic Gaussians (the integral over each pixel's square, computed
with erf) on a flat dark background, with Poisson shot noise (``gain_dn_per_e`` DN per electron)
and Gaussian read noise, quantised and clipped to the dtype.  :func:`cramer_rao_px` gives the
Cramér-Rao bound on the position of such a spot.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.special import erf

BACKGROUND_DN = 8.0
READ_NOISE_DN = 2.0
SIGMA_PX = 3.0 / 2.3548  # FWHM 3 px
PEAK_RANGE_DN = (120.0, 220.0)


def _pixel_integral(x: np.ndarray, c: float, s: float) -> np.ndarray:
    r = 1.0 / (math.sqrt(2.0) * s)
    return 0.5 * (erf((x + 0.5 - c) * r) - erf((x - 0.5 - c) * r))


def spot_expectation(shape, uv_px, peak_dn, sigma_px=SIGMA_PX, background_dn=BACKGROUND_DN,
                     radius_px=None) -> np.ndarray:
    """Noise-free expected frame (float64, DN) of spots at ``uv_px`` (N, 2) with ``peak_dn`` (N,).

    ``peak_dn`` is the Gaussian's amplitude (its value at the centre before pixel integration).
    """
    H, W = shape
    img = np.full((H, W), float(background_dn))
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    peaks = np.broadcast_to(np.asarray(peak_dn, dtype=np.float64), (uv.shape[0],))
    sig = np.broadcast_to(np.asarray(sigma_px, dtype=np.float64), (uv.shape[0],))
    for (u, v), a, s in zip(uv, peaks, sig):
        r = int(math.ceil(5 * s)) if radius_px is None else radius_px
        x0, x1 = max(int(math.floor(u)) - r, 0), min(int(math.floor(u)) + r + 1, W - 1)
        y0, y1 = max(int(math.floor(v)) - r, 0), min(int(math.floor(v)) + r + 1, H - 1)
        if x1 < x0 or y1 < y0:
            continue
        gx = _pixel_integral(np.arange(x0, x1 + 1, dtype=np.float64), u, s)
        gy = _pixel_integral(np.arange(y0, y1 + 1, dtype=np.float64), v, s)
        img[y0:y1 + 1, x0:x1 + 1] += a * 2.0 * math.pi * s * s * gy[:, None] * gx[None, :]
    return img


def add_noise(expect_dn: np.ndarray, rng: np.random.Generator, read_noise_dn=READ_NOISE_DN,
              gain_dn_per_e=1.0, dtype=np.uint8) -> np.ndarray:
    """Shot + read noise, rounding and clipping to ``dtype``."""
    e = rng.poisson(np.maximum(expect_dn, 0.0) / gain_dn_per_e) * gain_dn_per_e
    img = e + rng.normal(0.0, read_noise_dn, expect_dn.shape)
    info = np.iinfo(dtype)
    return np.clip(np.rint(img), info.min, info.max).astype(dtype)


def random_positions(n: int, shape, rng: np.random.Generator, margin_px=8.0,
                     min_sep_px=12.0) -> np.ndarray:
    """``n`` (u, v) positions at least ``min_sep_px`` apart, ``margin_px`` from the edges."""
    H, W = shape
    out = []
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 200 * n + 1000:
            raise ValueError(f"cannot place {n} spots {min_sep_px} px apart in {W}x{H}")
        p = rng.uniform([margin_px, margin_px], [W - 1 - margin_px, H - 1 - margin_px])
        if all((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 >= min_sep_px ** 2 for q in out):
            out.append(p)
    return np.array(out).reshape(-1, 2)


def render(shape, n, rng, peak_range=PEAK_RANGE_DN, sigma_px=SIGMA_PX,
           background_dn=BACKGROUND_DN, read_noise_dn=READ_NOISE_DN, dtype=np.uint8,
           min_sep_px=12.0):
    """A noisy frame with ``n`` random spots.

    Returns
    -------
    img : (H, W) dtype
    uv_px : (n, 2) float64 true centres
    peak_dn : (n,) float64 amplitudes
    """
    uv = random_positions(n, shape, rng, min_sep_px=min_sep_px)
    peaks = rng.uniform(*peak_range, size=n)
    exp = spot_expectation(shape, uv, peaks, sigma_px, background_dn)
    return add_noise(exp, rng, read_noise_dn, dtype=dtype), uv, peaks


def cramer_rao_px(peak_dn, sigma_px=SIGMA_PX, background_dn=BACKGROUND_DN,
                  read_noise_dn=READ_NOISE_DN, gain_dn_per_e=1.0, n_phase=16) -> float:
    """Cramér-Rao bound (px, one axis) on a spot's position, averaged over subpixel phases.

    Fisher information for the centre ``u`` with the amplitude, width and background known
    (the bound with them unknown is slightly larger; for a symmetric spot the position is
    nearly decoupled from them): ``I = sum_i (d mu_i / d u)^2 / var_i``, with
    ``var_i = read^2 + gain * mu_i``.
    """
    r = int(math.ceil(6 * sigma_px))
    var_sum = 0.0
    for ph in (np.arange(n_phase) + 0.5) / n_phase - 0.5:
        x = np.arange(-r, r + 1, dtype=np.float64)
        gx = _pixel_integral(x, ph, sigma_px)
        gy = _pixel_integral(x, 0.0, sigma_px)
        s = sigma_px
        c = 1.0 / math.sqrt(2.0 * math.pi) / s
        a, b = (x + 0.5 - ph) / (math.sqrt(2) * s), (x - 0.5 - ph) / (math.sqrt(2) * s)
        dgx = -(c * np.exp(-a * a) - c * np.exp(-b * b))
        A = peak_dn * 2.0 * math.pi * s * s
        mu = background_dn + A * gy[:, None] * gx[None, :]
        dmu = A * gy[:, None] * dgx[None, :]
        var = read_noise_dn ** 2 + gain_dn_per_e * mu
        info = float((dmu ** 2 / var).sum())
        var_sum += 1.0 / info
    return math.sqrt(var_sum / n_phase)
