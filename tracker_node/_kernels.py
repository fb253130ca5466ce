"""numba kernels of the arm tracker; :mod:`tracker_node.segment` holds the numpy references.

All kernels take C-contiguous arrays of pinned dtypes (the public wrappers
coerce): frames ``uint8 (H, W, 3)`` YCrCb, statistics ``float32 (H, W, 3)``,
images ``float32 (H, W)``, sample positions ``float64 (S, 2)``.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, fastmath=True)
def segment_update(frame, mean, var, k_sigma, alpha, var_floor, fg, i0, i1, j0, j1, istep,
                   ioff, ex0, ex1, ey0, ey1):
    """Thesis §2.2.3 foreground test, then the adaptive background update, on part of a frame.

    A pixel is foreground (``fg = 1``) when |Cr − μ| or |Cb − μ| exceeds
    ``k_sigma`` σ, or when Y − μ exceeds ``k_sigma`` σ (one-sided: a shadow only
    darkens).  Background pixels move their mean and variance towards the
    frame by ``alpha`` (exponential forgetting; 0 disables the update);
    variances are kept >= ``var_floor``.

    Visits rows ``i0 <= i < i1`` with ``(i - ioff) % istep == 0`` and columns
    ``j0 <= j < j1``, skipping the box ``ex0 <= j < ex1, ey0 <= i < ey1``
    (an empty box skips nothing).  Returns the foreground count.
    """
    k2 = np.float32(k_sigma * k_sigma)
    a = np.float32(alpha)
    b = np.float32(1.0) - a
    vf = np.float32(var_floor)
    n = 0
    for i in range(i0, i1):
        if (i - ioff) % istep != 0:
            continue
        in_rows = ey0 <= i < ey1
        for j in range(j0, j1):
            if in_rows and ex0 <= j < ex1:
                continue
            dy = np.float32(frame[i, j, 0]) - mean[i, j, 0]
            dcr = np.float32(frame[i, j, 1]) - mean[i, j, 1]
            dcb = np.float32(frame[i, j, 2]) - mean[i, j, 2]
            is_fg = ((dcr * dcr > k2 * var[i, j, 1]) | (dcb * dcb > k2 * var[i, j, 2])
                     | ((dy > 0) & (dy * dy > k2 * var[i, j, 0])))
            if is_fg:
                fg[i, j] = 1.0
                n += 1
            else:
                fg[i, j] = 0.0
                if a > 0:
                    mean[i, j, 0] += a * dy
                    mean[i, j, 1] += a * dcr
                    mean[i, j, 2] += a * dcb
                    var[i, j, 0] = max(b * var[i, j, 0] + a * dy * dy, vf)
                    var[i, j, 1] = max(b * var[i, j, 1] + a * dcr * dcr, vf)
                    var[i, j, 2] = max(b * var[i, j, 2] + a * dcb * dcb, vf)
    return n


@njit(cache=True)
def bilinear_grad(img, uv, out_val, out_grad):
    """Bilinear values (S,) and their exact gradients (S, 2) of ``img`` at pixel positions uv (S, 2).

    Positions outside ``[0, W-1] × [0, H-1]`` get NaN.  The gradient is the
    derivative of the bilinear interpolant (∂/∂u, ∂/∂v).
    """
    h, w = img.shape
    for s in range(uv.shape[0]):
        u = uv[s, 0]
        v = uv[s, 1]
        if not (u >= 0.0 and v >= 0.0 and u <= w - 1 and v <= h - 1):
            out_val[s] = np.nan
            out_grad[s, 0] = 0.0
            out_grad[s, 1] = 0.0
            continue
        j = min(int(u), w - 2)
        i = min(int(v), h - 2)
        fu = u - j
        fv = v - i
        a = img[i, j]
        b = img[i, j + 1]
        c = img[i + 1, j]
        d = img[i + 1, j + 1]
        out_val[s] = (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv
        out_grad[s, 0] = (b - a) * (1 - fv) + (d - c) * fv
        out_grad[s, 1] = (c - a) * (1 - fu) + (d - b) * fu


@njit(cache=True)
def accumulate_stats(frame, s1, s2):
    """Add a frame (H, W, 3) uint8 to running sums s1, s2 (float64) of values and squares."""
    h, w, c = frame.shape
    for i in range(h):
        for j in range(w):
            for k in range(c):
                x = np.float64(frame[i, j, k])
                s1[i, j, k] += x
                s2[i, j, k] += x * x


@njit(cache=True)
def _rot(axis, a):
    c = np.cos(a)
    s = np.sin(a)
    R = np.eye(3)
    if axis == 2:  # about Z
        R[0, 0] = c
        R[0, 1] = -s
        R[1, 0] = s
        R[1, 1] = c
    elif axis == 1:  # about Y
        R[0, 0] = c
        R[0, 2] = s
        R[2, 0] = -s
        R[2, 2] = c
    else:  # about X
        R[1, 1] = c
        R[1, 2] = -s
        R[2, 1] = s
        R[2, 2] = c
    return R


@njit(cache=True)
def _cross3(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


@njit(cache=True)
def arm_contour(theta, lengths, radii, gap, shoulder, R, t, fxy, cxy, dist, exact,
                ends, d_ends):
    """numba twin of :func:`tracker_node.arm.arm_contour` (same maths, scalar loops).

    lengths (3,) L12 L23 L34; radii (5,) r12 r21 r23 r32 and half the hand width;
    ends (5, 2, 2) and d_ends (5, 2, 2, 4) are filled.  Returns False when a cone
    end is behind the camera.
    """
    L1, L2, L3 = lengths[0], lengths[1], lengths[2]
    R1 = _rot(2, theta[0])
    R2 = _rot(1, theta[1])
    R3 = _rot(0, theta[2])
    R4 = _rot(2, theta[3])
    R12 = R1 @ R2
    R123 = R12 @ R3
    E = R123[:, 0] * L1
    fd = R123 @ np.array([R4[0, 0], R4[1, 0], 0.0])
    W = E + L2 * fd
    H = E + (L2 + L3) * fd
    w = np.empty((4, 3))
    w[0] = np.array([0.0, 0.0, 1.0])
    w[1] = R1[:, 1]
    w[2] = R12[:, 0]
    w[3] = R123[:, 2]
    J = np.zeros((4, 3))
    J[1] = E
    J[2] = W
    J[3] = H
    dJ = np.zeros((4, 3, 4))
    for j in range(1, 4):
        for i in range(3):
            dJ[j, :, i] = _cross3(w[i], J[j])
    for j in (2, 3):
        dJ[j, :, 3] = _cross3(w[3], J[j] - E)
    a1 = gap / L1
    a2 = gap / L2
    M = np.zeros((5, 4))
    M[0, 0] = 1 - a1
    M[0, 1] = a1
    M[1, 0] = a1
    M[1, 1] = 1 - a1
    M[2, 1] = 1 - a2
    M[2, 2] = a2
    M[3, 1] = a2
    M[3, 2] = 1 - a2
    M[4, 3] = 1.0
    q = np.empty((5, 2))
    dq = np.empty((5, 2, 4))
    rho = np.empty(5)
    drho = np.empty((5, 4))
    for k in range(5):
        P = np.zeros(3)
        dP = np.zeros((3, 4))
        for j in range(4):
            P += M[k, j] * J[j]
            dP += M[k, j] * dJ[j]
        Xc = R @ (P + shoulder) + t
        dXc = R @ dP
        z = Xc[2]
        if z <= 1e-3:
            return False
        q[k, 0] = Xc[0] / z
        q[k, 1] = Xc[1] / z
        for l in range(4):
            dq[k, 0, l] = (dXc[0, l] - q[k, 0] * dXc[2, l]) / z
            dq[k, 1, l] = (dXc[1, l] - q[k, 1] * dXc[2, l]) / z
            drho[k, l] = -radii[k] / (z * z) * dXc[2, l]
        rho[k] = radii[k] / z
    en = np.empty((10, 2))
    den = np.empty((10, 2, 4))
    n = np.empty(2)
    dn = np.empty((2, 4))
    for c in range(2):
        i = 2 * c
        j = 2 * c + 1
        dvx = q[j, 0] - q[i, 0]
        dvy = q[j, 1] - q[i, 1]
        nrm = max(np.sqrt(dvx * dvx + dvy * dvy), 1e-9)
        ux = dvx / nrm
        uy = dvy / nrm
        du = np.empty((2, 4))
        for l in range(4):
            ddx = dq[j, 0, l] - dq[i, 0, l]
            ddy = dq[j, 1, l] - dq[i, 1, l]
            ud = ux * ddx + uy * ddy
            du[0, l] = (ddx - ux * ud) / nrm
            du[1, l] = (ddy - uy * ud) / nrm
        n[0] = -uy
        n[1] = ux
        for l in range(4):
            dn[0, l] = -du[1, l]
            dn[1, l] = du[0, l]
        ks = (i, j)
        rr = np.empty(2)
        drr = np.empty((2, 4))
        for m in range(2):
            k = ks[m]
            if exact:
                nq = n[0] * q[k, 0] + n[1] * q[k, 1]
                kk = np.sqrt(1.0 + nq * nq)
                rr[m] = rho[k] * kk
                for l in range(4):
                    dnq = (q[k, 0] * dn[0, l] + q[k, 1] * dn[1, l] + n[0] * dq[k, 0, l]
                           + n[1] * dq[k, 1, l])
                    drr[m, l] = drho[k, l] * kk + rho[k] * nq / kk * dnq
            else:
                rr[m] = rho[k]
                drr[m] = drho[k]
        base = 4 * c
        # side +: T + rT n -> B + rB n ; side -: B - rB n -> T - rT n
        for e in range(4):
            m = 0 if e == 0 or e == 3 else 1
            sgn = 1.0 if e < 2 else -1.0
            k = ks[m]
            for a in range(2):
                en[base + e, a] = q[k, a] + sgn * rr[m] * n[a]
                for l in range(4):
                    den[base + e, a, l] = (dq[k, a, l] + sgn * (n[a] * drr[m, l]
                                                                + rr[m] * dn[a, l]))
    # hand tip, with the forearm's n (still in n, dn)
    k = 4
    if exact:
        nq = n[0] * q[k, 0] + n[1] * q[k, 1]
        kk = np.sqrt(1.0 + nq * nq)
        rh = rho[k] * kk
        drh = np.empty(4)
        for l in range(4):
            dnq = (q[k, 0] * dn[0, l] + q[k, 1] * dn[1, l] + n[0] * dq[k, 0, l]
                   + n[1] * dq[k, 1, l])
            drh[l] = drho[k, l] * kk + rho[k] * nq / kk * dnq
    else:
        rh = rho[k]
        drh = drho[k].copy()
    for e in (8, 9):
        sgn = 1.0 if e == 8 else -1.0
        for a in range(2):
            en[e, a] = q[k, a] + sgn * rh * n[a]
            for l in range(4):
                den[e, a, l] = dq[k, a, l] + sgn * (n[a] * drh[l] + rh * dn[a, l])
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    for e in range(10):
        x = en[e, 0]
        y = en[e, 1]
        r2 = x * x + y * y
        rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        j00 = rad + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
        j01 = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
        j11 = rad + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
        b = e // 2
        s = e % 2
        ends[b, s, 0] = fxy[0] * xd + cxy[0]
        ends[b, s, 1] = fxy[1] * yd + cxy[1]
        for l in range(4):
            d_ends[b, s, 0, l] = fxy[0] * (j00 * den[e, 0, l] + j01 * den[e, 1, l])
            d_ends[b, s, 1, l] = fxy[1] * (j01 * den[e, 0, l] + j11 * den[e, 1, l])
    return True
