"""numba kernels of the dot detector (thesis B.2.2); the public wrapper is :mod:`capture_node.detect`.

One fused pass over the frame: every row is scanned in chunks of :data:`CHUNK` pixels whose
maximum (a vectorised reduction, the memory floor) is compared with a *raw* threshold
``raw_thr = min(background) + threshold``.  A blurred value ``B = ([1 2 1]^T [1 2 1] / 16) * I``
above ``bg + threshold`` needs at least one raw pixel of its 3x3 block above that level, so only
the 3x3 neighbourhoods of hot raw pixels can hold a dot: they are tested, the rest of the frame is
only read once.  Blurred values are computed on demand and cached in ``bval`` (valid where
``bstamp == cid``), candidates are tested once (``cstamp``), plateau flood fills use ``visit``.
The stamp arrays are (H, W) int32 owned by the caller and never cleared: ``cid`` changes on every
call.

Blurred values are kept as int32 in units of 1/16 DN (exact), so ties are exact and the
tie-breaking deterministic: a pixel is a dot when its blurred value is greater than all 8
neighbours; a connected set of equal values (8-connected plateau) with no greater neighbour is one
dot, placed at the plateau's centroid and tested (region, mask, threshold) at its first pixel in
raster order.

Estimator codes: 0 paraboloid (thesis: least-squares quadratic on the 3x3 block), 1 gauss
(log-parabola through the centre row and column), 2 gauss2d (least-squares log-quadratic on the 3x3
block), 3 precise (Gauss-Newton fit of a pixel-integrated Gaussian to the raw 7x7 block, started
from the gauss estimate).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

CHUNK = 32
EST_PARABOLOID, EST_GAUSS, EST_GAUSS2D, EST_PRECISE = 0, 1, 2, 3
LOG_FLOOR = 0.05  # DN; background-subtracted values below it are clamped before the logarithm
PRECISE_RADIUS = 3
PRECISE_ITERS = 6
MAX_PLATEAU = 4096

# out columns: u, v, peak, key (y*W + x of the detection pixel)
OUT_COLS = 4


@njit(cache=True, inline="always")
def _blur_at(img, y, x, H, W):
    ym = y - 1 if y > 0 else 0
    yp = y + 1 if y < H - 1 else H - 1
    xm = x - 1 if x > 0 else 0
    xp = x + 1 if x < W - 1 else W - 1
    r0 = np.int32(img[ym, xm]) + 2 * np.int32(img[ym, x]) + np.int32(img[ym, xp])
    r1 = np.int32(img[y, xm]) + 2 * np.int32(img[y, x]) + np.int32(img[y, xp])
    r2 = np.int32(img[yp, xm]) + 2 * np.int32(img[yp, x]) + np.int32(img[yp, xp])
    return r0 + 2 * r1 + r2


@njit(cache=True, inline="always")
def _B(img, bval, bstamp, cid, y, x, H, W):
    if bstamp[y, x] == cid:
        return bval[y, x]
    v = _blur_at(img, y, x, H, W)
    bval[y, x] = v
    bstamp[y, x] = cid
    return v


@njit(cache=True, inline="always")
def _bg_at(bg, y, x):
    if bg.shape[0] == 1:
        return bg[0, 0]
    return bg[y, x]


@njit(cache=True)
def _half_width(img, bval, bstamp, cid, yc, xc, dy, dx, half16, max_r, H, W):
    """Distance (in steps) from the centre to the half-maximum crossing along (dy, dx)."""
    prev = float(_B(img, bval, bstamp, cid, yc, xc, H, W))
    for k in range(1, max_r + 1):
        y = yc + k * dy
        x = xc + k * dx
        if y < 0 or y >= H or x < 0 or x >= W:
            return float(k)  # the blob reaches the image border
        f = float(_B(img, bval, bstamp, cid, y, x, H, W))
        if f < half16:
            return (k - 1) + (prev - half16) / (prev - f)
        prev = f
    return float(max_r + 1)


@njit(cache=True)
def _shape_ok(img, bval, bstamp, cid, yc, xc, bg16, peak16, max_width, max_elong, H, W):
    half16 = bg16 + 0.5 * peak16
    max_r = int(math.ceil(max_width)) + 1
    wmin = 1e30
    wmax = 0.0
    for d in range(4):
        if d == 0:
            dy, dx, step = 0, 1, 1.0
        elif d == 1:
            dy, dx, step = 1, 0, 1.0
        elif d == 2:
            dy, dx, step = 1, 1, math.sqrt(2.0)
        else:
            dy, dx, step = 1, -1, math.sqrt(2.0)
        w = step * (_half_width(img, bval, bstamp, cid, yc, xc, dy, dx, half16, max_r, H, W)
                    + _half_width(img, bval, bstamp, cid, yc, xc, -dy, -dx, half16, max_r, H, W))
        if w < wmin:
            wmin = w
        if w > wmax:
            wmax = w
    if wmax > max_width:
        return False
    if wmin <= 0.0 or wmax / wmin > max_elong:
        return False
    return True


@njit(cache=True)
def _paraboloid(f):
    """Peak of the least-squares quadratic on a 3x3 block f[dy+1, dx+1]."""
    sx = 0.0
    sy = 0.0
    sxy = 0.0
    sxx = 0.0
    syy = 0.0
    for j in range(3):
        for i in range(3):
            x = i - 1.0
            y = j - 1.0
            v = f[j, i]
            sx += x * v
            sy += y * v
            sxy += x * y * v
            sxx += (x * x - 2.0 / 3.0) * v
            syy += (y * y - 2.0 / 3.0) * v
    b = sx / 6.0
    c = sy / 6.0
    e = sxy / 4.0
    a2 = sxx / 2.0  # coefficient of x^2
    c2 = syy / 2.0  # coefficient of y^2
    # gradient zero: [2a2 e; e 2c2] [x y] = -[b c]
    det = 4.0 * a2 * c2 - e * e
    if det <= 0.0 or a2 >= 0.0:
        return 0.0, 0.0
    x = (-b * 2.0 * c2 + c * e) / det
    y = (-c * 2.0 * a2 + b * e) / det
    return x, y


@njit(cache=True)
def _logpar(lm, l0, lp):
    den = lm - 2.0 * l0 + lp
    if den >= 0.0:
        return 0.0
    return 0.5 * (lm - lp) / den


@njit(cache=True)
def _clampoff(d):
    if d > 1.0:
        return 1.0
    if d < -1.0:
        return -1.0
    return d


@njit(cache=True)
def _int_gauss(x, u, s):
    """Integral over the pixel [x-0.5, x+0.5] of a unit-area Gaussian (centre u, sigma s)
    and its derivatives with respect to u and s."""
    r2s = 1.0 / (math.sqrt(2.0) * s)
    a = (x + 0.5 - u) * r2s
    b = (x - 0.5 - u) * r2s
    val = 0.5 * (math.erf(a) - math.erf(b))
    c = 1.0 / math.sqrt(2.0 * math.pi) / s
    ga = c * math.exp(-a * a)
    gb = c * math.exp(-b * b)
    du = -(ga - gb)
    ds = -(ga * (x + 0.5 - u) - gb * (x - 0.5 - u)) / s
    return val, du, ds


@njit(cache=True)
def _precise_fit(img, bg, yc, xc, u0, v0, amp0, read_var, gain, H, W):
    """Gauss-Newton fit of bg + A * Ix(u; s) * Iy(v; s) to the raw block around (yc, xc).

    Returns (u, v) in pixels; falls back to (u0, v0) when the fit diverges.
    """
    R = PRECISE_RADIUS
    u = u0
    v = v0
    s = 1.2
    A = amp0 * 2.0 * math.pi * s * s
    if A <= 0.0:
        return u0, v0
    y0 = max(yc - R, 0)
    y1 = min(yc + R, H - 1)
    x0 = max(xc - R, 0)
    x1 = min(xc + R, W - 1)
    nx = x1 - x0 + 1
    ny = y1 - y0 + 1
    gx = np.empty(nx)
    gxu = np.empty(nx)
    gxs = np.empty(nx)
    gy = np.empty(ny)
    gyv = np.empty(ny)
    gys = np.empty(ny)
    JTJ = np.empty((4, 4))
    JTr = np.empty(4)
    J = np.empty(4)
    for it in range(PRECISE_ITERS):
        for i in range(nx):
            gx[i], gxu[i], gxs[i] = _int_gauss(float(x0 + i), u, s)
        for j in range(ny):
            gy[j], gyv[j], gys[j] = _int_gauss(float(y0 + j), v, s)
        JTJ[:, :] = 0.0
        JTr[:] = 0.0
        for j in range(ny):
            for i in range(nx):
                y = y0 + j
                x = x0 + i
                b = _bg_at(bg, y, x)
                m = A * gx[i] * gy[j]
                r = float(img[y, x]) - b - m
                mv = m + b
                w = 1.0 / (read_var + (mv if mv > 0.0 else 0.0) / gain)
                J[0] = A * gxu[i] * gy[j]
                J[1] = A * gx[i] * gyv[j]
                J[2] = gx[i] * gy[j]
                J[3] = A * (gxs[i] * gy[j] + gx[i] * gys[j])
                for p in range(4):
                    JTr[p] += w * J[p] * r
                    for q in range(4):
                        JTJ[p, q] += w * J[p] * J[q]
        # small Levenberg damping for robustness
        for p in range(4):
            JTJ[p, p] *= 1.0 + 1e-6
        delta = np.linalg.solve(JTJ, JTr)
        u += delta[0]
        v += delta[1]
        A += delta[2]
        s += delta[3]
        if not (abs(u - u0) < 1.5 and abs(v - v0) < 1.5 and A > 0.0 and 0.3 < s < 5.0):
            return u0, v0
    return u, v


@njit(cache=True)
def _refine(img, bg, bval, bstamp, cid, yc, xc, bgc, estimator, read_var, gain, H, W):
    f = np.empty((3, 3))
    for j in range(3):
        for i in range(3):
            f[j, i] = _B(img, bval, bstamp, cid, yc + j - 1, xc + i - 1, H, W) / 16.0 - bgc
    if estimator == EST_PARABOLOID:
        dx, dy = _paraboloid(f)
    else:
        for j in range(3):
            for i in range(3):
                f[j, i] = math.log(f[j, i] if f[j, i] > LOG_FLOOR else LOG_FLOOR)
        if estimator == EST_GAUSS2D:
            dx, dy = _paraboloid(f)
        else:
            dx = _logpar(f[1, 0], f[1, 1], f[1, 2])
            dy = _logpar(f[0, 1], f[1, 1], f[2, 1])
    dx = _clampoff(dx)
    dy = _clampoff(dy)
    u = xc + dx
    v = yc + dy
    if estimator == EST_PRECISE:
        peak = _B(img, bval, bstamp, cid, yc, xc, H, W) / 16.0 - bgc
        u, v = _precise_fit(img, bg, yc, xc, u, v, peak, read_var, gain, H, W)
    return u, v


@njit(cache=True)
def _plateau(img, bval, bstamp, cid, cstamp, visit, vid, y0, x0, v16, stack, H, W):
    """Flood-fill the 8-connected plateau of value v16 containing (y0, x0).

    Returns (is_max, n, first_y, first_x, mean_y, mean_x); members are marked tested in cstamp.
    n > MAX_PLATEAU means the plateau was too big (is_max False).
    """
    n = 0
    top = 0
    stack[0, 0] = y0
    stack[0, 1] = x0
    top = 1
    visit[y0, x0] = vid
    is_max = True
    sy = 0.0
    sx = 0.0
    fy = y0
    fx = x0
    while top > 0:
        top -= 1
        y = stack[top, 0]
        x = stack[top, 1]
        cstamp[y, x] = cid
        n += 1
        sy += y
        sx += x
        if y * W + x < fy * W + fx:
            fy = y
            fx = x
        for dy in range(-1, 2):
            yy = y + dy
            if yy < 0 or yy >= H:
                continue
            for dx in range(-1, 2):
                xx = x + dx
                if xx < 0 or xx >= W or (dy == 0 and dx == 0):
                    continue
                b = _B(img, bval, bstamp, cid, yy, xx, H, W)
                if b > v16:
                    is_max = False
                elif b == v16 and visit[yy, xx] != vid:
                    if top >= stack.shape[0]:
                        return False, MAX_PLATEAU + 1, fy, fx, sy / n, sx / n
                    visit[yy, xx] = vid
                    stack[top, 0] = yy
                    stack[top, 1] = xx
                    top += 1
    return is_max, n, fy, fx, sy / n, sx / n


@njit(cache=True)
def detect_frame(img, bg, mask, use_mask, thr, raw_thr, estimator, max_width, max_elong, read_var, gain,
                 cstamp, bval, bstamp, visit, cid, vid0, out):
    """Detect dots in one frame.

    Parameters
    ----------
    img : (H, W) uint8 or uint16, C-contiguous
    bg : (H, W) or (1, 1) float64 background in DN
    mask : (H, W) uint8, 0 = ignore; used when ``use_mask``
    thr : float, DN above background of the blurred image
    raw_thr : int, raw level a pixel must exceed to be hot (min(bg) + thr, floored)
    out : (K, 4) float64 rows u, v, peak, key (storage; more maxima are counted, not stored)

    Returns
    -------
    n_found, n_rejected, vid : number of accepted maxima (stored up to K), blobs rejected by shape,
    the next plateau visit id.
    """
    H, W = img.shape
    K = out.shape[0]
    n_found = 0
    n_rej = 0
    vid = vid0
    stack = np.empty((MAX_PLATEAU, 2), np.int32)
    rt = raw_thr
    for y in range(H):
        row = img[y]
        for x0 in range(0, W, CHUNK):
            x1 = min(x0 + CHUNK, W)
            m = row[x0]
            for x in range(x0 + 1, x1):
                if row[x] > m:
                    m = row[x]
            if m <= rt:
                continue
            for x in range(x0, x1):
                if row[x] <= rt:
                    continue
                for qy in range(y - 1, y + 2):
                    if qy < 1 or qy > H - 2:
                        continue
                    for qx in range(x - 1, x + 2):
                        if qx < 1 or qx > W - 2:
                            continue
                        if cstamp[qy, qx] == cid:
                            continue
                        cstamp[qy, qx] = cid
                        v16 = _B(img, bval, bstamp, cid, qy, qx, H, W)
                        # local maximum test with exact integer ties
                        greater = False
                        tie = False
                        for dy in range(-1, 2):
                            for dx in range(-1, 2):
                                if dy == 0 and dx == 0:
                                    continue
                                b = _B(img, bval, bstamp, cid, qy + dy, qx + dx, H, W)
                                if b > v16:
                                    greater = True
                                    break
                                if b == v16:
                                    tie = True
                            if greater:
                                break
                        if greater:
                            continue
                        if tie:
                            vid += 1
                            is_max, n, fy, fx, my, mx = _plateau(img, bval, bstamp, cid, cstamp,
                                                                 visit, vid, qy, qx, v16, stack,
                                                                 H, W)
                            if not is_max:
                                continue
                            cy, cx = fy, fx
                        else:
                            n = 1
                            cy, cx = qy, qx
                        if cy < 1 or cy > H - 2 or cx < 1 or cx > W - 2:
                            continue
                        if use_mask and mask[cy, cx] == 0:
                            continue
                        bgc = _bg_at(bg, cy, cx)
                        peak = v16 / 16.0 - bgc
                        if not peak > thr:
                            continue
                        if n > MAX_PLATEAU or not _shape_ok(img, bval, bstamp, cid, cy, cx,
                                                            bgc * 16.0, peak * 16.0, max_width,
                                                            max_elong, H, W):
                            n_rej += 1
                            continue
                        if n == 1:
                            u, v = _refine(img, bg, bval, bstamp, cid, cy, cx, bgc, estimator,
                                           read_var, gain, H, W)
                        else:
                            u, v = mx, my
                        if n_found < K:
                            out[n_found, 0] = u
                            out[n_found, 1] = v
                            out[n_found, 2] = peak
                            out[n_found, 3] = cy * W + cx
                        n_found += 1
    return n_found, n_rej, vid


@njit(cache=True)
def frame_max(img):
    """Maximum of a frame: one read of every pixel (the memory floor of the benchmark)."""
    H, W = img.shape
    m = img[0, 0]
    for y in range(H):
        row = img[y]
        for x in range(W):
            if row[x] > m:
                m = row[x]
    return m
