"""numba kernels of the dot detector (thesis B.2.2); the public wrapper is :mod:`capture_node.detect`.

One fused pass over the frame, by strips of STRIP_ROWS rows.  A blurred value
``B = ([1 2 1]^T [1 2 1] / 16) * I`` above ``bg + threshold`` needs a raw pixel of its 3x3 block
above the *raw* threshold ``raw_thr = floor(min(background) + threshold)``.  For uint8 frames of a
width divisible by 8 (the word path) the column maxima of a strip's rows are taken row after row by
a vectorised byte maximum (the one read of the frame, in address order: the memory floor) and its
8-pixel groups holding a hot byte found with a SWAR test on uint64 words.  A strip's candidates
are then found in 2-D tiles: runs of adjacent hot words (of the strip, and of its two neighbours
hot in their boundary row), each cut to the bounding box of its hot pixels dilated by one pixel;
the box and a one-pixel ring are blurred once (row by row, each column's vertical sum slid along
the row in registers; unsigned indices, so no negative-index wraparound code) into a strip-sized
buffer, its local maxima above the threshold listed without a branch per pixel (against the two row
neighbours, then the rows above and below), and the strip's maxima taken in raster order; a strip
without a hot pixel in it or its boundary rows costs nothing more.  Other frames take the row path
(each row's maximum, then a per-pixel scan of the hot rows into runs of hot columns; the runs of a
row and its two neighbours, dilated by one pixel, are blurred as spans and their candidates' other
neighbours blurred on demand).  With a scalar background the threshold test is one exact integer
comparison.  The rest of the frame is read once
and never blurred.  The per-dot helpers index their scratch arrays in 2-D instead of taking row
views (numba reference-counts every view with atomics: they were most of the per-dot time); the scan
helpers are inlined, and so are the per-dot helpers that take arrays (shape test, refinement, gauss
fits) into ``_finish``, each at one call site: a called numba function increfs and decrefs its array
arguments with atomics on every call (an inlined one too, once per dot, when its body branches: the
3x3 block goes to the shape test and the estimators as a tuple).  The shape test's eight walks run
at one site from their second steps, blurred first; the ``gauss`` column and row fits of a full
block are interleaved (their divisions overlap), with the same operations as one by one, in a
called leaf (``_joint_fit``: float arguments and the scratch array, so it is compiled once, not
once per frame dtype).  The ``precise`` fit works in the frame's scratch array ``scr`` (no
allocation per dot), each pixel edge's erf and Gaussian computed once.

Blurred values are int32 in units of 1/16 DN (exact), so ties are exact and the tie-breaking
deterministic: a pixel is a dot when its blurred value is greater than all 8 neighbours; a
connected set of equal values (8-connected plateau) with no greater neighbour is one dot, placed
tested (region, mask, threshold) at its first pixel in raster order and placed by the estimator
there when it has at most PLATEAU_REFINE_MAX pixels, else at its centroid (saturated spots).

Estimator codes: 0 paraboloid (thesis: least-squares quadratic on the 3x3 block), 1 logparabola
(log-parabola through the centre row and column of the 3x3 block), 2 gauss2d (least-squares
log-quadratic on the 3x3 block), 3 precise (weighted Gauss-Newton fit of a pixel-integrated 2-D
Gaussian to the raw 7x7 block), 4 gauss (weighted Gauss-Newton fits of 1-D pixel-integrated
Gaussians to the row and column sums of the raw 7x7 block); 3 and 4 start from 1.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numba.extending import overload

EST_PARABOLOID, EST_LOGPARABOLA, EST_GAUSS2D, EST_PRECISE, EST_GAUSS = 0, 1, 2, 3, 4
MARGINAL_RADIUS = 3
MARGINAL_ITERS = 1
LOG_FLOOR = 0.05  # DN; background-subtracted values below it are clamped before the logarithm
PRECISE_RADIUS = 3
PRECISE_ITERS = 6
MAX_PLATEAU = 1024
#: plateaus of at most this many pixels (accidental ties of the integer blur) are refined like
#: a strict maximum, at their first pixel; bigger ones (saturated spots) give their centroid
PLATEAU_REFINE_MAX = 4

#: index of the lowest / highest set bit of a byte (0 for 0)
_FIRST_BIT = np.array([((b & -b).bit_length() - 1) if b else 0 for b in range(256)], np.int64)
_LAST_BIT = np.array([(b.bit_length() - 1) if b else 0 for b in range(256)], np.int64)
_M7 = np.uint64(0x7F7F7F7F7F7F7F7F)
_M8 = np.uint64(0x8080808080808080)
_GATHER = np.uint64(0x0102040810204080)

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
def _bg_at(bg, y, x):
    if bg.shape[0] == 1:
        return bg[0, 0]
    return bg[y, x]


@njit(cache=True, inline="always")
def _blur_in(img, y, x):
    """16 B at (y, x), not on the border (no edge clamping)."""
    r0 = np.int32(img[y - 1, x - 1]) + 2 * np.int32(img[y - 1, x]) + np.int32(img[y - 1, x + 1])
    r1 = np.int32(img[y, x - 1]) + 2 * np.int32(img[y, x]) + np.int32(img[y, x + 1])
    r2 = np.int32(img[y + 1, x - 1]) + 2 * np.int32(img[y + 1, x]) + np.int32(img[y + 1, x + 1])
    return r0 + 2 * r1 + r2


@njit(cache=True, inline="always")
def _shape_ok(img, yc, xc, bg16, peak16, max_width, max_elong, blk, H, W):
    """Shape test of the blob whose maximum is (yc, xc); ``blk[3 j + i]`` (a tuple: no reference
    counting) the blurred values (16 B) of its 3x3 block.

    Each of the eight walks (the directions in pairs, the diagonals' steps sqrt(2) px) gives the
    distance in steps from the centre to the half-maximum crossing, linearly interpolated; a walk
    that reaches the image border gives the step it stops at.  Its first step is ``blk``; away
    from the border (3 px) the eight second steps are blurred first, without edge clamping and
    independently of each other, and a walk that goes on continues from them.  Inlined into
    :func:`_finish` (its one caller), the walks at one site: no call per dot.
    """
    half16 = bg16 + 0.5 * peak16
    max_r = int(math.ceil(max_width)) + 1
    c16 = blk[4]
    inner = 3 <= yc < H - 3 and 3 <= xc < W - 3 and max_r >= 2
    f2 = (-1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0)
    if inner:
        f2 = (float(_blur_in(img, yc, xc + 2)), float(_blur_in(img, yc, xc - 2)),
              float(_blur_in(img, yc + 2, xc)), float(_blur_in(img, yc - 2, xc)),
              float(_blur_in(img, yc + 2, xc + 2)), float(_blur_in(img, yc - 2, xc - 2)),
              float(_blur_in(img, yc + 2, xc - 2)), float(_blur_in(img, yc - 2, xc + 2)))
    wmin = 1e30
    wmax = 0.0
    ha = 0.0
    for k8 in range(8):
        d = k8 >> 1
        if d == 0:
            dy, dx, step = 0, 1, 1.0
        elif d == 1:
            dy, dx, step = 1, 0, 1.0
        elif d == 2:
            dy, dx, step = 1, 1, math.sqrt(2.0)
        else:
            dy, dx, step = 1, -1, math.sqrt(2.0)
        if k8 & 1:
            dy = -dy
            dx = -dx
        n16 = blk[4 + 3 * dy + dx]
        if n16 < half16:
            h = (c16 - half16) / (c16 - n16)
        else:
            k = 2
            prev = n16
            if inner:
                f = f2[k8]
                if f < half16:
                    h = 1 + (n16 - half16) / (n16 - f)
                    k = -1
                else:
                    k = 3
                    prev = f
            if k > 0:
                h = float(max_r + 1)
                while k <= max_r:
                    y = yc + k * dy
                    x = xc + k * dx
                    if y < 0 or y >= H or x < 0 or x >= W:
                        h = float(k)  # the blob reaches the image border
                        break
                    f = float(_blur_at(img, y, x, H, W))
                    if f < half16:
                        h = (k - 1) + (prev - half16) / (prev - f)
                        break
                    prev = f
                    k += 1
        if k8 & 1 == 0:
            ha = h
            continue
        w = step * (ha + h)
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


@njit(cache=True, inline="always")
def _int_gauss(z0, n, u, s, sc, r):
    """Pixel integrals of a unit-area Gaussian (centre u, sigma s) over the pixels
    [z - 0.5, z + 0.5], z = z0 .. z0 + n - 1, and their derivatives with respect to u and s, into
    ``sc[r, :n]``, ``sc[r + 1, :n]`` and ``sc[r + 2, :n]``.

    Each pixel edge's erf and Gaussian are computed once and shared by the two pixels it bounds:
    ``(z + 0.5) - u`` and ``((z + 1) - 0.5) - u`` are the same double (the integers and halves
    are exact), so the values are those of the pixel-by-pixel formula, bit for bit, with n + 1
    instead of 2 n erf and exp.
    """
    r2s = 1.0 / (math.sqrt(2.0) * s)
    c = 1.0 / math.sqrt(2.0 * math.pi) / s
    eb = float(z0) - 0.5 - u  # the lower edge's offset from the centre
    b = eb * r2s
    erb = math.erf(b)
    gb = c * math.exp(-b * b)
    for i in range(n):
        ea = float(z0 + i) + 0.5 - u  # the upper edge
        a = ea * r2s
        era = math.erf(a)
        ga = c * math.exp(-a * a)
        sc[r, i] = 0.5 * (era - erb)
        sc[r + 1, i] = -(ga - gb)
        sc[r + 2, i] = -(ga * ea - gb * eb) / s
        eb = ea
        erb = era
        gb = ga


@njit(cache=True, inline="always")
def _solve_small(a, r0, n):
    """Solve the n x n system in ``a[r0:r0 + n, :n]`` with right-hand side ``a[r0:r0 + n, n]``
    into ``a[r0:r0 + n, n + 1]`` by Gaussian elimination with partial pivoting (the matrix and
    right-hand side are overwritten), as LAPACK's gesv does; False when the matrix is singular.
    (``np.linalg.solve`` would cost seconds of numba compilation for one 4x4 system; 2-D indexing
    of one scratch array, not views: numba reference-counts every view.)"""
    for c in range(n):
        piv = c
        for r in range(c + 1, n):
            if abs(a[r0 + r, c]) > abs(a[r0 + piv, c]):
                piv = r
        if not abs(a[r0 + piv, c]) > 0.0:
            return False
        if piv != c:
            for q in range(n + 1):
                t = a[r0 + c, q]
                a[r0 + c, q] = a[r0 + piv, q]
                a[r0 + piv, q] = t
        for r in range(c + 1, n):
            m = a[r0 + r, c] / a[r0 + c, c]
            for q in range(c + 1, n + 1):  # (column c itself is not read again)
                a[r0 + r, q] -= m * a[r0 + c, q]
    for c in range(n - 1, -1, -1):
        t = a[r0 + c, n]
        for q in range(c + 1, n):
            t -= a[r0 + c, q] * a[r0 + q, n + 1]
        a[r0 + c, n + 1] = t / a[r0 + c, c]
    return True


@njit(cache=True)
def _precise_fit(img, bg, yc, xc, u0, v0, amp0, read_var, gain, sc, H, W):
    """Gauss-Newton fit of bg + A * Ix(u; s) * Iy(v; s) to the raw block around (yc, xc).

    Returns (u, v) in pixels; falls back to (u0, v0) when the fit diverges.  ``sc`` is scratch
    of at least 20 rows of (2 PRECISE_RADIUS + 1)^2 columns (the frame's ``scr``, which the
    ``gauss`` estimator uses otherwise): no allocation per dot.  Rows 0-2 hold Ix and its
    derivatives with respect to u and s, rows 3-5 Iy and its derivatives with respect to v and s,
    rows 6-7 A Ix and A dIx/du (the products the model and the Jacobian share, taken once a
    column), rows 8-11 the normal equations and their solution, rows 12-19 the weighted Jacobian
    w J_p and the Jacobian J_q of each pixel of the block.  The normal equations are summed in
    scalars, the right-hand side while the Jacobian is computed and JTJ from rows 12-19 in two
    more passes of eight sums each (0.88 x the time of twenty sums in one loop, which need more
    than the 16 vector registers: presumably their spills cost more than rows 12-19's stores).
    All 16 entries are summed ((w J_p) J_q and (w J_q) J_p round differently), with the
    operations and the summation order of the array version, so the result is the same to the
    bit.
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
    for it in range(PRECISE_ITERS):
        for ax in range(2):  # one call site: inlined once
            if ax == 0:
                z0, nz, c, r = x0, nx, u, 0
            else:
                z0, nz, c, r = y0, ny, v, 3
            _int_gauss(z0, nz, c, s, sc, r)
        for i in range(nx):
            sc[6, i] = A * sc[0, i]
            sc[7, i] = A * sc[1, i]
        t0 = t1 = t2 = t3 = 0.0
        a00 = a01 = a02 = a03 = a10 = a11 = a12 = a13 = 0.0
        a20 = a21 = a22 = a23 = a30 = a31 = a32 = a33 = 0.0
        k = 0
        for j in range(ny):
            y = y0 + j
            gy = sc[3, j]
            gyv = sc[4, j]
            gys = sc[5, j]
            for i in range(nx):
                x = x0 + i
                b = _bg_at(bg, y, x)
                agx = sc[6, i]
                gx = sc[0, i]
                m = agx * gy
                rr = float(img[y, x]) - b - m
                mv = m + b
                w = 1.0 / (read_var + (mv if mv > 0.0 else 0.0) / gain)
                J0 = sc[7, i] * gy
                J1 = agx * gyv
                J2 = gx * gy
                J3 = A * (sc[2, i] * gy + gx * gys)
                w0 = w * J0
                w1 = w * J1
                w2 = w * J2
                w3 = w * J3
                t0 += w0 * rr
                t1 += w1 * rr
                t2 += w2 * rr
                t3 += w3 * rr
                sc[12, k] = w0
                sc[13, k] = w1
                sc[14, k] = w2
                sc[15, k] = w3
                sc[16, k] = J0
                sc[17, k] = J1
                sc[18, k] = J2
                sc[19, k] = J3
                k += 1
        for k in range(nx * ny):
            w0 = sc[12, k]
            w1 = sc[13, k]
            J0 = sc[16, k]
            J1 = sc[17, k]
            J2 = sc[18, k]
            J3 = sc[19, k]
            a00 += w0 * J0
            a01 += w0 * J1
            a02 += w0 * J2
            a03 += w0 * J3
            a10 += w1 * J0
            a11 += w1 * J1
            a12 += w1 * J2
            a13 += w1 * J3
        for k in range(nx * ny):
            w2 = sc[14, k]
            w3 = sc[15, k]
            J0 = sc[16, k]
            J1 = sc[17, k]
            J2 = sc[18, k]
            J3 = sc[19, k]
            a20 += w2 * J0
            a21 += w2 * J1
            a22 += w2 * J2
            a23 += w2 * J3
            a30 += w3 * J0
            a31 += w3 * J1
            a32 += w3 * J2
            a33 += w3 * J3
        # small Levenberg damping for robustness
        dmp = 1.0 + 1e-6
        sc[8, 0], sc[8, 1], sc[8, 2], sc[8, 3], sc[8, 4] = a00 * dmp, a01, a02, a03, t0
        sc[9, 0], sc[9, 1], sc[9, 2], sc[9, 3], sc[9, 4] = a10, a11 * dmp, a12, a13, t1
        sc[10, 0], sc[10, 1], sc[10, 2], sc[10, 3], sc[10, 4] = a20, a21, a22 * dmp, a23, t2
        sc[11, 0], sc[11, 1], sc[11, 2], sc[11, 3], sc[11, 4] = a30, a31, a32, a33 * dmp, t3
        if not _solve_small(sc, 8, 4):
            return u0, v0
        u += sc[8, 5]
        v += sc[9, 5]
        A += sc[10, 5]
        s += sc[11, 5]
        if not (abs(u - u0) < 1.5 and abs(v - v0) < 1.5 and A > 0.0 and 0.3 < s < 5.0):
            return u0, v0
    return u, v


# Abramowitz & Stegun 7.1.26: erf(x) = 1 - t P(t) exp(-x^2), t = 1 / (1 + p x), x >= 0,
# |error| <= 1.5e-7; with exp(-x^2) already known it costs one division and a polynomial
_AS_P = 0.3275911
_AS_A1, _AS_A2, _AS_A3, _AS_A4, _AS_A5 = (0.254829592, -0.284496736, 1.421413741, -1.453152027,
                                          1.061405429)


@njit(cache=True)
def _erf_from_exp(a, e):
    """erf(a) given e = exp(-a^2) (Abramowitz & Stegun 7.1.26, |error| <= 1.5e-7)."""
    t = 1.0 / (1.0 + _AS_P * abs(a))
    y = 1.0 - t * (_AS_A1 + t * (_AS_A2 + t * (_AS_A3 + t * (_AS_A4 + t * _AS_A5)))) * e
    return math.copysign(y, a)  # branch-free: the sign changes inside every profile


@njit(cache=True)
def _profile_model_fast(x0, n, u, s, scr):
    """erf, Gaussian and offset at the n+1 pixel edges x0-0.5 .. x0+n-0.5 of a profile, with two
    exponentials instead of n+1 exponentials and n+1 erf.

    The edges are equally spaced, ``a_k = a_0 + k h`` (h = 1 / (sqrt(2) s)), so
    ``exp(-a_{k+1}^2) = exp(-a_k^2) E_k`` with ``E_k = exp(-2 a_k h - h^2)`` and
    ``E_{k+1} = E_k exp(-2 h^2)``; erf from the same exponential (:func:`_erf_from_exp`).
    Rows 5, 6, 7 of ``scr`` get erf, Gaussian and offset (2-D indexing: no array views, hence
    no reference counting, in the per-dot code).  Agrees with ``math.erf`` / ``math.exp`` to
    ~2e-7 (erf) and ~1e-14 relative (Gaussian).
    """
    h = 1.0 / (math.sqrt(2.0) * s)
    c = 1.0 / math.sqrt(2.0 * math.pi) / s
    t0 = x0 - 0.5 - u
    a = t0 * h
    e = math.exp(-a * a)
    step = math.exp(-2.0 * a * h - h * h)
    q = math.exp(-2.0 * h * h)
    for k in range(n + 1):
        scr[5, k] = _erf_from_exp(a, e)
        scr[6, k] = c * e
        scr[7, k] = t0 + k
        e *= step
        step *= q
        a += h


#: the first Gauss-Newton step of a profile fit starts at the width PROFILE_S0 and, for a full
#: 7-pixel profile, at u0 - x0 in [R - 1, R + 1] (the 3x3 start is clamped to +-1 px): the
#: pixel-integrated Gaussian and its derivatives there are tabulated at PROFILE_TAB_STEPS
#: phases per pixel and interpolated linearly (error < 1e-6, far below the noise)
PROFILE_S0 = 1.2
PROFILE_TAB_STEPS = 256


def _make_profile_table():
    n = 2 * MARGINAL_RADIUS + 1
    s = PROFILE_S0
    r2s = 1.0 / (math.sqrt(2.0) * s)
    c = 1.0 / math.sqrt(2.0 * math.pi) / s
    m = 2 * PROFILE_TAB_STEPS
    tab = np.empty((m + 1, 3, n))
    for k in range(m + 1):
        phi = MARGINAL_RADIUS - 1.0 + k / PROFILE_TAB_STEPS
        for i in range(n):
            ta = i + 0.5 - phi
            tb = i - 0.5 - phi
            a = ta * r2s
            b = tb * r2s
            ga = c * math.exp(-a * a)
            gb = c * math.exp(-b * b)
            tab[k, 0, i] = 0.5 * (math.erf(a) - math.erf(b))
            tab[k, 1, i] = -(ga - gb)
            tab[k, 2, i] = -(ga * ta - gb * tb) / s
    return tab


_PROFILE_TAB = _make_profile_table()


@njit(cache=True, inline="always")
def _profile_jac(x0, n, u, s, scr):
    """Pixel-integrated unit Gaussian g, dg/du, dg/ds at pixels x0 .. x0+n-1 into rows 2, 3, 4 of scr."""
    phi = u - x0
    if s == PROFILE_S0 and n == 2 * MARGINAL_RADIUS + 1 and (
            MARGINAL_RADIUS - 1.0 <= phi <= MARGINAL_RADIUS + 1.0):
        tab = _PROFILE_TAB
        q = (phi - (MARGINAL_RADIUS - 1.0)) * PROFILE_TAB_STEPS
        k = int(q)
        if k >= 2 * PROFILE_TAB_STEPS:
            k = 2 * PROFILE_TAB_STEPS - 1
        f = q - k
        f0 = 1.0 - f
        for i in range(n):
            scr[2, i] = f0 * tab[k, 0, i] + f * tab[k + 1, 0, i]
            scr[3, i] = f0 * tab[k, 1, i] + f * tab[k + 1, 1, i]
            scr[4, i] = f0 * tab[k, 2, i] + f * tab[k + 1, 2, i]
        return
    _profile_model_fast(x0, n, u, s, scr)
    rs = 1.0 / s
    for i in range(n):
        scr[2, i] = 0.5 * (scr[5, i + 1] - scr[5, i])
        scr[3, i] = -(scr[6, i + 1] - scr[6, i])
        scr[4, i] = -(scr[6, i + 1] * scr[7, i + 1] - scr[6, i] * scr[7, i]) * rs


@njit(cache=True, inline="always")
def _fit_profile(pr, x0, n, u0, var0, gain, scr):
    """Weighted Gauss-Newton fit of A * pixel-integrated Gaussian(u, s) to a 1-D profile.

    ``scr[pr, :n]`` are background-subtracted marginal sums at pixels ``x0 .. x0+n-1``; ``var0`` the
    variance of an element without signal; ``scr`` (>= 8, >= n+1) scratch rows 2..7.
    Returns u (``u0`` when the fit fails).
    """
    u = u0
    s = PROFILE_S0
    A = 0.0
    rg = 1.0 / gain
    for it in range(MARGINAL_ITERS):
        _profile_jac(x0, n, u, s, scr)  # one call site: inlined once
        if it == 0:
            num = 0.0
            den = 0.0
            for i in range(n):
                g = scr[2, i]
                num += g * scr[pr, i]
                den += g * g
            if not num > 0.0:
                return u0
            A = num / den
        # normal equations in scalars (no scratch-array traffic)
        a00 = a01 = a02 = a11 = a12 = a22 = 0.0
        b0 = b1 = b2 = 0.0
        for i in range(n):
            g = scr[2, i]
            m = A * g
            w = 1.0 / (var0 + (m if m > 0.0 else 0.0) * rg)
            r = scr[pr, i] - m
            j0 = A * scr[3, i]
            j1 = g
            j2 = A * scr[4, i]
            wj0 = w * j0
            wj1 = w * j1
            wj2 = w * j2
            a00 += wj0 * j0
            a01 += wj0 * j1
            a02 += wj0 * j2
            a11 += wj1 * j1
            a12 += wj1 * j2
            a22 += wj2 * j2
            b0 += wj0 * r
            b1 += wj1 * r
            b2 += wj2 * r
        # Cramer's rule for the symmetric 3x3 system
        c00 = a11 * a22 - a12 * a12
        c01 = a01 * a22 - a12 * a02
        c02 = a01 * a12 - a11 * a02
        det = a00 * c00 - a01 * c01 + a02 * c02
        if not abs(det) > 1e-300:
            return u0
        d0 = (b0 * c00 - a01 * (b1 * a22 - a12 * b2) + a02 * (b1 * a12 - a11 * b2)) / det
        d1 = (a00 * (b1 * a22 - a12 * b2) - b0 * c01 + a02 * (a01 * b2 - b1 * a02)) / det
        d2 = (a00 * (a11 * b2 - b1 * a12) - a01 * (a01 * b2 - b1 * a02) + b0 * c02) / det
        u += d0
        A += d1
        s += d2
        if not (abs(u - u0) < 1.0 and A > 0.0 and 0.3 < s < 5.0):
            return u0
    return u


@njit(cache=True)
def _joint_fit(scr, u0, v0, phu, phv, var0u, var0v, gain):
    """The column and row fits of :func:`_marginal_fit` for a full block whose starts are in the
    profile table (``phu``, ``phv`` from the block's first pixel), interleaved (their chains of
    divisions overlap), each with the operations of :func:`_fit_profile` in its order (the same
    bits); a leaf of float arguments and one scratch array, so it is compiled once, not once per
    frame dtype.  Returns (ok, u, v); ok False when an amplitude start is not positive (then the
    fits are made one by one).
    """
    R1 = MARGINAL_RADIUS - 1.0
    tab = _PROFILE_TAB
    qu = (phu - R1) * PROFILE_TAB_STEPS
    ku = min(int(qu), 2 * PROFILE_TAB_STEPS - 1)
    fu = qu - ku
    fu0 = 1.0 - fu
    qv = (phv - R1) * PROFILE_TAB_STEPS
    kv = min(int(qv), 2 * PROFILE_TAB_STEPS - 1)
    fv = qv - kv
    fv0 = 1.0 - fv
    numu = denu = numv = denv = 0.0
    for i in range(7):  # g, dg/du, dg/ds into rows 2-4 (u) and 5-7 (v)
        g = fu0 * tab[ku, 0, i] + fu * tab[ku + 1, 0, i]
        scr[2, i] = g
        scr[3, i] = fu0 * tab[ku, 1, i] + fu * tab[ku + 1, 1, i]
        scr[4, i] = fu0 * tab[ku, 2, i] + fu * tab[ku + 1, 2, i]
        numu += g * scr[0, i]
        denu += g * g
        g = fv0 * tab[kv, 0, i] + fv * tab[kv + 1, 0, i]
        scr[5, i] = g
        scr[6, i] = fv0 * tab[kv, 1, i] + fv * tab[kv + 1, 1, i]
        scr[7, i] = fv0 * tab[kv, 2, i] + fv * tab[kv + 1, 2, i]
        numv += g * scr[1, i]
        denv += g * g
    if numu > 0.0 and numv > 0.0:  # else the fits one by one (rare)
        Au = numu / denu
        Av = numv / denv
        rg = 1.0 / gain
        a00 = a01 = a02 = a11 = a12 = a22 = b0 = b1 = b2 = 0.0
        e00 = e01 = e02 = e11 = e12 = e22 = h0 = h1 = h2 = 0.0
        for i in range(7):
            g = scr[2, i]
            m = Au * g
            w = 1.0 / (var0u + (m if m > 0.0 else 0.0) * rg)
            r = scr[0, i] - m
            j0 = Au * scr[3, i]
            j2 = Au * scr[4, i]
            wj0 = w * j0
            wj1 = w * g
            wj2 = w * j2
            a00 += wj0 * j0
            a01 += wj0 * g
            a02 += wj0 * j2
            a11 += wj1 * g
            a12 += wj1 * j2
            a22 += wj2 * j2
            b0 += wj0 * r
            b1 += wj1 * r
            b2 += wj2 * r
            g = scr[5, i]
            m = Av * g
            w = 1.0 / (var0v + (m if m > 0.0 else 0.0) * rg)
            r = scr[1, i] - m
            j0 = Av * scr[6, i]
            j2 = Av * scr[7, i]
            wj0 = w * j0
            wj1 = w * g
            wj2 = w * j2
            e00 += wj0 * j0
            e01 += wj0 * g
            e02 += wj0 * j2
            e11 += wj1 * g
            e12 += wj1 * j2
            e22 += wj2 * j2
            h0 += wj0 * r
            h1 += wj1 * r
            h2 += wj2 * r
        # Cramer's rule, as in _fit_profile
        u = u0
        c00 = a11 * a22 - a12 * a12
        c01 = a01 * a22 - a12 * a02
        c02 = a01 * a12 - a11 * a02
        det = a00 * c00 - a01 * c01 + a02 * c02
        if abs(det) > 1e-300:
            d0 = (b0 * c00 - a01 * (b1 * a22 - a12 * b2) + a02 * (b1 * a12 - a11 * b2)) / det
            d1 = (a00 * (b1 * a22 - a12 * b2) - b0 * c01 + a02 * (a01 * b2 - b1 * a02)) / det
            d2 = (a00 * (a11 * b2 - b1 * a12) - a01 * (a01 * b2 - b1 * a02) + b0 * c02) / det
            u = u0 + d0
            A = Au + d1
            s = PROFILE_S0 + d2
            if not (abs(u - u0) < 1.0 and A > 0.0 and 0.3 < s < 5.0):
                u = u0
        v = v0
        c00 = e11 * e22 - e12 * e12
        c01 = e01 * e22 - e12 * e02
        c02 = e01 * e12 - e11 * e02
        det = e00 * c00 - e01 * c01 + e02 * c02
        if abs(det) > 1e-300:
            d0 = (h0 * c00 - e01 * (h1 * e22 - e12 * h2) + e02 * (h1 * e12 - e11 * h2)) / det
            d1 = (e00 * (h1 * e22 - e12 * h2) - h0 * c01 + e02 * (e01 * h2 - h1 * e02)) / det
            d2 = (e00 * (e11 * h2 - h1 * e12) - e01 * (e01 * h2 - h1 * e02) + h0 * c02) / det
            v = v0 + d0
            A = Av + d1
            s = PROFILE_S0 + d2
            if not (abs(v - v0) < 1.0 and A > 0.0 and 0.3 < s < 5.0):
                v = v0
        return True, u, v
    return False, u0, v0


@njit(cache=True, inline="always")
def _marginal_fit(img, bg, yc, xc, u0, v0, read_var, gain, scr, H, W):
    """Position from Gauss-Newton fits to the row and column sums of the raw 7x7 block.

    The marginal sums of a separable spot are 1-D pixel-integrated Gaussians and carry almost
    all the information on its position, at a fraction of the cost of a 2-D fit.
    """
    R = MARGINAL_RADIUS
    y0 = max(yc - R, 0)
    y1 = min(yc + R, H - 1)
    x0 = max(xc - R, 0)
    x1 = min(xc + R, W - 1)
    nx = x1 - x0 + 1
    ny = y1 - y0 + 1
    # scratch rows (no allocation per dot): profiles, then erf / Gaussian / offset at the edges
    if bg.shape[0] == 1 and nx == 7 and ny == 7:
        # scalar background, full block (the common case): integer sums in registers
        b0 = bg[0, 0]
        c0 = c1 = c2 = c3 = c4 = c5 = c6 = np.int64(0)
        for j in range(7):
            y = y0 + j
            q0 = np.int64(img[y, x0])
            q1 = np.int64(img[y, x0 + 1])
            q2 = np.int64(img[y, x0 + 2])
            q3 = np.int64(img[y, x0 + 3])
            q4 = np.int64(img[y, x0 + 4])
            q5 = np.int64(img[y, x0 + 5])
            q6 = np.int64(img[y, x0 + 6])
            c0 += q0
            c1 += q1
            c2 += q2
            c3 += q3
            c4 += q4
            c5 += q5
            c6 += q6
            scr[1, j] = (q0 + q1 + q2 + q3 + q4 + q5 + q6) - 7 * b0
        scr[0, 0] = c0 - 7 * b0
        scr[0, 1] = c1 - 7 * b0
        scr[0, 2] = c2 - 7 * b0
        scr[0, 3] = c3 - 7 * b0
        scr[0, 4] = c4 - 7 * b0
        scr[0, 5] = c5 - 7 * b0
        scr[0, 6] = c6 - 7 * b0
        bmean = b0
    elif bg.shape[0] == 1:
        # scalar background: integer sums of the raw block, background subtracted once
        b0 = bg[0, 0]
        for i in range(nx):
            scr[0, i] = 0.0
        for j in range(ny):
            rsum = 0
            for i in range(nx):
                q = np.int64(img[y0 + j, x0 + i])
                rsum += q
                scr[0, i] += q
            scr[1, j] = rsum - nx * b0
        for i in range(nx):
            scr[0, i] -= ny * b0
        bmean = b0
    else:
        for i in range(nx):
            scr[0, i] = 0.0
        for j in range(ny):
            scr[1, j] = 0.0
        bsum = 0.0
        for j in range(ny):
            for i in range(nx):
                val = float(img[y0 + j, x0 + i]) - _bg_at(bg, y0 + j, x0 + i)
                scr[0, i] += val
                scr[1, j] += val
                bsum += _bg_at(bg, y0 + j, x0 + i)
        bmean = bsum / (nx * ny)
    # the common case (a full block, both starts in the profile table, one step): the two fits
    # interleaved by _joint_fit
    R1 = MARGINAL_RADIUS - 1.0
    phu = u0 - x0
    phv = v0 - y0
    if (MARGINAL_ITERS == 1 and nx == 7 and ny == 7 and R1 <= phu <= R1 + 2.0
            and R1 <= phv <= R1 + 2.0):
        ok, u, v = _joint_fit(scr, u0, v0, phu, phv, ny * (read_var + bmean / gain),
                              nx * (read_var + bmean / gain), gain)
        if ok:
            return u, v
    # the column sums (u), then the row sums (v), through one call site (inlined once)
    u = u0
    v = v0
    for ax in range(2):
        if ax == 0:
            z0, nz, c0, var0 = x0, nx, u0, ny * (read_var + bmean / gain)
        else:
            z0, nz, c0, var0 = y0, ny, v0, nx * (read_var + bmean / gain)
        c = _fit_profile(ax, z0, nz, c0, var0, gain, scr)
        if ax == 0:
            u = c
        else:
            v = c
    return u, v


@njit(cache=True, inline="always")
def _refine(img, bg, yc, xc, bgc, estimator, read_var, gain, blk, f, scr, H, W):
    """Subpixel position of the maximum (yc, xc); ``blk`` its 3x3 block of 16 B (a tuple, row by
    row)."""
    for j in range(3):
        for i in range(3):
            f[j, i] = blk[3 * j + i] / 16.0 - bgc
    if estimator == EST_PARABOLOID or estimator == EST_GAUSS2D:
        if estimator == EST_GAUSS2D:
            for j in range(3):
                for i in range(3):
                    f[j, i] = math.log(f[j, i] if f[j, i] > LOG_FLOOR else LOG_FLOOR)
        dx, dy = _paraboloid(f)  # one call site
    else:  # only the centre row and column are used: 5 logarithms
        for j, i in ((1, 0), (1, 1), (1, 2), (0, 1), (2, 1)):
            f[j, i] = math.log(f[j, i] if f[j, i] > LOG_FLOOR else LOG_FLOOR)
        dx = _logpar(f[1, 0], f[1, 1], f[1, 2])
        dy = _logpar(f[0, 1], f[1, 1], f[2, 1])
    dx = _clampoff(dx)
    dy = _clampoff(dy)
    u = xc + dx
    v = yc + dy
    if estimator == EST_PRECISE:
        peak = blk[4] / 16.0 - bgc
        u, v = _precise_fit(img, bg, yc, xc, u, v, peak, read_var, gain, scr, H, W)
    elif estimator == EST_GAUSS:
        u, v = _marginal_fit(img, bg, yc, xc, u, v, read_var, gain, scr, H, W)
    return u, v


@njit(cache=True)
def _plateau(img, y0, x0, v16, stack, visit, vid, H, W):
    """Flood-fill the 8-connected plateau of blurred value v16 containing (y0, x0).

    Members are stamped ``visit = vid``.  Returns (is_max, n, first_y, first_x, mean_y, mean_x);
    n > stack capacity means the plateau was too big (is_max False).  Plateaus are rare
    (saturated or flat spots), so their blurred values are recomputed.
    """
    cap = stack.shape[0]
    stack[0, 0] = y0
    stack[0, 1] = x0
    visit[y0, x0] = vid
    top = 1
    n = 0
    is_max = True
    fy = y0
    fx = x0
    sy = 0.0
    sx = 0.0
    while top > 0:
        top -= 1
        y = stack[top, 0]
        x = stack[top, 1]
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
                b = _blur_at(img, yy, xx, H, W)
                if b > v16:
                    is_max = False
                elif b == v16 and visit[yy, xx] != vid:
                    if n + top >= cap:
                        return False, cap + 1, fy, fx, sy / n, sx / n
                    visit[yy, xx] = vid
                    stack[top, 0] = yy
                    stack[top, 1] = xx
                    top += 1
    return is_max, n, fy, fx, sy / n, sx / n


@njit(cache=True, inline="always")
def _plateau_dot(img, y, x, v16, stack, visit, vid, vid0, H, W):
    """A maximum (y, x) with a neighbour of equal blurred value ``v16``: flood its plateau once
    per frame (``visit`` stamps above ``vid0`` are this frame's) and keep one dot, at its first
    pixel in raster order, which is the first of its pixels tested (when it is tested).

    Returns (ok, n, my, mx, vid): ok 1 a dot of n pixels with centroid (my, mx), 0 not a dot
    here, 2 a plateau too big (more than MAX_PLATEAU pixels); vid the last flood id used.
    """
    if visit[y, x] > vid0:
        return 0, 0, 0.0, 0.0, vid
    vid += 1
    is_max, n, fy, fx, my, mx = _plateau(img, y, x, v16, stack, visit, vid, H, W)
    if n > MAX_PLATEAU:
        return 2, n, my, mx, vid
    if not is_max or fy != y or fx != x:
        return 0, n, my, mx, vid
    return 1, n, my, mx, vid


@njit(cache=True, inline="always")
def _pend_head(pend, i, y, x, v16, n, my, mx):
    """Columns 0-5 of pending dot i: y, x, v16, plateau size, centroid y and x."""
    pend[i, 0] = y
    pend[i, 1] = x
    pend[i, 2] = v16
    pend[i, 3] = n
    pend[i, 4] = my
    pend[i, 5] = mx


@njit(cache=True, inline="always")
def _B_span(img, brow, sl, r, xa, xb, H, W):
    """Blurred row r, columns [xa, xb] (edges replicated), into row ``sl`` of ``brow``; returns
    their maximum.

    Separable: the vertical [1 2 1] sums of the columns are made once each and slid along the
    row in registers (3 loads a pixel instead of 9); unsigned indices (numba adds no
    negative-index wraparound) and no edge branch inside the loop.
    """
    one = np.uint64(1)
    rm = np.uint64(r - 1 if r > 0 else 0)
    ur = np.uint64(r)
    rp = np.uint64(r + 1 if r < H - 1 else H - 1)
    usl = np.uint64(sl)
    ul = np.uint64(xa - 1 if xa > 0 else 0)
    ua = np.uint64(xa)
    ub = np.uint64(xb)
    vp = np.int32(img[rm, ul]) + 2 * np.int32(img[ur, ul]) + np.int32(img[rp, ul])
    vc = np.int32(img[rm, ua]) + 2 * np.int32(img[ur, ua]) + np.int32(img[rp, ua])
    m = np.int32(0)
    for x in range(ua, ub):
        xn = x + one
        vn = np.int32(img[rm, xn]) + 2 * np.int32(img[ur, xn]) + np.int32(img[rp, xn])
        b = vp + 2 * vc + vn
        brow[usl, x] = b
        m = max(m, b)
        vp = vc
        vc = vn
    ue = np.uint64(xb + 1 if xb < W - 1 else W - 1)
    vn = np.int32(img[rm, ue]) + 2 * np.int32(img[ur, ue]) + np.int32(img[rp, ue])
    b = vp + 2 * vc + vn
    brow[usl, ub] = b
    return max(m, b)


@njit(cache=True)
def _scan_row(row, rt, runs, slot, W):
    """Runs [xa, xb] of hot columns (> rt) of row y into runs[slot]; returns their number (the
    row path).

    Hot pixels closer than 3 columns share a run (their dilated candidate spans touch anyway).
    """
    m = row[0]
    for x in range(W):  # from 0, not 1: an aligned, vectorised reduction
        m = max(m, row[x])
    if m <= rt:
        return 0
    n = 0
    for x in range(W):
        if row[x] > rt:
            if n > 0 and x <= runs[slot, n - 1, 1] + 3:
                runs[slot, n - 1, 1] = x
            else:
                runs[slot, n, 0] = x
                runs[slot, n, 1] = x
                n += 1
    return n


@njit(cache=True, inline="always")
def _hot_flags(w, KW):
    """SWAR test of the 8 bytes of the uint64 ``w``: the high bit of each byte above ``rt`` set,
    the rest 0 (``KW`` = 127 - rt in every byte, 0 <= rt < 127).  A byte b exceeds rt iff its
    high bit is set or (b & 0x7f) + 127 - rt carries into it; no carry crosses a byte (both
    terms are <= 127)."""
    return (w | ((w & _M7) + KW)) & _M8


@njit(cache=True, inline="always")
def _flag_byte(h):
    """The 8 high-bit flags of ``h`` gathered into one byte (bit i = byte i), for the
    first / last hot byte tables."""
    return ((h >> np.uint64(7)) * _GATHER) >> np.uint64(56)


#: rows per strip of the word path's first pass
STRIP_ROWS = 8


@njit(cache=True, inline="always")
def _strip_hot_words(img, y0, y1, rt, KW, acc8, accw, hotw, slot):
    """Indices of the uint64 words (8-pixel groups) holding a hot byte in rows [y0, y1), in
    increasing order, into ``hotw[slot]``.

    The column maxima of the strip's rows go into ``acc8`` (a vectorised byte maximum, row
    after row: this is the one read of the frame), ``accw`` being its uint64 view; the last row's
    loop also takes their maximum (most strips of a mocap frame are cold: nothing more to do),
    and the words of a hot strip are SWAR-tested and the hot ones listed.  Returns their number.
    """
    W = acc8.shape[0]
    # row after row (a vectorised byte maximum into acc8, which stays in the L1 cache): the
    # frame is read in address order, one stream the hardware prefetcher follows; a fused
    # 8-row loop (8 loads and 1 store per vector, 8 short streams at once) was 2-10 % slower
    # per frame in an interleaved comparison
    row = img[y0]
    for x in range(W):
        acc8[x] = row[x]
    for y in range(y0 + 1, y1 - 1):
        row = img[y]
        for x in range(W):
            acc8[x] = max(acc8[x], row[x])
    # the last row (the first again in a one-row strip: the same maxima) with the maximum of the
    # column maxima fused in: a separate OR-reduction of the SWAR flags cost more (1280x720 from
    # DRAM, the strip pass alone: 54.8 -> 52.7 us, and 58.1 -> 54.8 us in a second run)
    row = img[y1 - 1]
    m = acc8[0]
    for x in range(W):
        v = max(acc8[x], row[x])
        acc8[x] = v
        m = max(m, v)
    n = 0
    if m <= rt:
        return n
    nw = accw.shape[0]
    for iw in range(nw):  # a well-predicted branch (hot words are few)
        w = accw[iw]
        if _hot_flags(w, KW) != 0:
            hotw[slot, n] = iw
            n += 1
    return n


@njit(cache=True, inline="always")
def _merge_hot(la, sa, na, lb, sb, nb, lc, sc, nc, uw):
    """Sorted union of the word lists ``la[sa, :na]``, ``lb[sb, :nb]`` and ``lc[sc, :nc]``
    (each increasing) into ``uw``; returns its length."""
    big = 1 << 62
    i = 0
    j = 0
    k = 0
    n = 0
    while i < na or j < nb or k < nc:
        a = la[sa, i] if i < na else big
        b = lb[sb, j] if j < nb else big
        c = lc[sc, k] if k < nc else big
        m = min(a, min(b, c))
        uw[n] = m
        n += 1
        i += a == m
        j += b == m
        k += c == m
    return n


@njit(cache=True, inline="always")
def _row_hot_words(words, y, KW, hotw, sl, n, ew):
    """The words of ``hotw[sl, :n]`` with a hot byte in row y, into ``ew[sl]``; returns their
    number."""
    m = 0
    for k in range(n):
        iw = hotw[sl, k]
        w = words[y, iw]
        ew[sl, m] = iw
        m += _hot_flags(w, KW) != 0
    return m


@njit(cache=True, inline="always")
def _tile_box(words, KW, wa, wb, yl, yh, rowacc):
    """Bounding box (ymin, ymax, xmin, xmax) of the hot pixels of words [wa, wb] in rows
    [yl, yh] (SWAR flags OR-ed down each word's column and across the words of each row);
    ymin = -1 when there are none."""
    nr = yh - yl + 1
    for q in range(nr):
        rowacc[q] = 0
    iw1 = -1
    iw2 = -1
    m1 = np.uint64(0)
    m2 = np.uint64(0)
    for iw in range(wa, wb + 1):
        ca = np.uint64(0)
        for q in range(nr):
            w = words[yl + q, iw]
            h = _hot_flags(w, KW)
            ca |= h
            rowacc[q] |= h
        if ca != 0:
            if iw1 < 0:
                iw1 = iw
                m1 = ca
            iw2 = iw
            m2 = ca
    if iw1 < 0:
        return -1, 0, 0, 0
    q0 = 0
    while rowacc[q0] == 0:
        q0 += 1
    q1 = nr - 1
    while rowacc[q1] == 0:
        q1 -= 1
    xmin = iw1 * 8 + _FIRST_BIT[_flag_byte(m1)]
    xmax = iw2 * 8 + _LAST_BIT[_flag_byte(m2)]
    return yl + q0, yl + q1, xmin, xmax


@njit(cache=True, inline="always")
def _tile_maxima(tb, rmax, r0, ya, yb, xa, xb, thr16, cand, sv, nsv, W):
    """Keys ``y W + x`` of the pixels of rows [ya, yb], columns [xa, xb] (blurred in ``tb`` with
    a one-pixel ring) above ``thr16`` and not below any of their 8 neighbours, appended to
    ``sv[nsv:]`` in raster order; returns the new count.  Listed without a branch a pixel: a
    row's pixels against their two row neighbours first, the few left against the rows above
    and below; a row whose maximum ``rmax[y - r0 + 1]`` is not above thr16 is skipped."""
    one = np.uint64(1)
    for y in range(ya, yb + 1):
        if rmax[y - r0 + 1] <= thr16:
            continue
        j = np.uint64(y - r0 + 1)
        jm = j - one
        jp = j + one
        nc = 0
        for x in range(np.uint64(xa), np.uint64(xb + 1)):
            c = tb[j, x]
            ok = (c > thr16) & (c >= tb[j, x - one]) & (c >= tb[j, x + one])
            cand[nc] = x
            nc += ok
        base = y * W
        for k in range(nc):
            x = np.uint64(cand[k])
            c = tb[j, x]
            ok = ((c >= tb[jm, x - one]) & (c >= tb[jm, x]) & (c >= tb[jm, x + one])
                  & (c >= tb[jp, x - one]) & (c >= tb[jp, x]) & (c >= tb[jp, x + one]))
            sv[nsv] = base + cand[k]
            nsv += ok
    return nsv


@njit(cache=True)
def _finish(img, bg, pend, npend, out, n_found, n_rej, estimator, max_width, max_elong,
            read_var, gain, f, scr, H, W):
    """Shape test and subpixel refinement of the pending maxima (rows y, x, v16, n, my, mx and
    the 3x3 block of 16 B, row by row, from the local-maximum test; the block goes to the
    helpers as a tuple)."""
    K = out.shape[0]
    for i in range(npend):
        y = int(pend[i, 0])
        x = int(pend[i, 1])
        v16 = pend[i, 2]
        n = int(pend[i, 3])
        # the 3x3 block as a tuple and the background inline: no array passed to an inlined
        # helper that need not be (numba reference-counts each one with atomics)
        b9 = (pend[i, 6], pend[i, 7], pend[i, 8], pend[i, 9], pend[i, 10], pend[i, 11],
              pend[i, 12], pend[i, 13], pend[i, 14])
        bgc = bg[0, 0] if bg.shape[0] == 1 else bg[y, x]
        peak = v16 / 16.0 - bgc
        if not _shape_ok(img, y, x, bgc * 16.0, peak * 16.0, max_width, max_elong, b9, H, W):
            n_rej += 1
            continue
        if n <= PLATEAU_REFINE_MAX:
            u, v = _refine(img, bg, y, x, bgc, estimator, read_var, gain, b9, f, scr, H, W)
        else:
            u, v = pend[i, 5], pend[i, 4]
        if n_found < K:
            out[n_found, 0] = u
            out[n_found, 1] = v
            out[n_found, 2] = peak
            out[n_found, 3] = y * W + x
        n_found += 1
    return n_found, n_rej


@njit(cache=True)
def detect_frame(img, words, use_words, bg, mask, use_mask, params, visit, out):
    """Detect dots in one frame (one fused pass, rolling row buffers).

    Parameters
    ----------
    img : (H, W) uint8 or uint16, C-contiguous
    words : (H, W // 8) uint64 view of a uint8 ``img`` (used when ``use_words``), or None (other
        dtypes: the word path is then left out of the compiled code)
    bg : (H, W) or (1, 1) float64 background in DN
    mask : (H, W) uint8, 0 = ignore; used when ``use_mask``
    params : float64 [thr, raw_thr, estimator, max_width, max_elong, read_var, gain, max_dots,
        vid, min_bg, vid_limit]; ``min_bg`` the lowest background level; ``vid`` the last
        plateau flood id used (``visit`` stamps above it are this call's; updated here);
        ``visit`` is cleared (and ``vid`` restarts at 0) when ``vid`` reaches ``vid_limit``
    visit : (H, W) int32 plateau flood stamps, owned by the caller
    out : (K, 4) float64 rows u, v, peak, key (storage; more maxima are counted, not stored)

    Returns
    -------
    n_found, n_rejected, vid : accepted maxima (stored up to K), blobs rejected by shape, the
    last flood id used.
    """
    H, W = img.shape
    thr = params[0]
    rt = int(params[1])
    estimator = int(params[2])
    max_width = params[3]
    max_elong = params[4]
    read_var = params[5]
    gain = params[6]
    vid0 = int(params[8])
    if vid0 >= params[10]:  # before the stamps could overflow int32
        visit[:, :] = 0
        vid0 = 0
    # 16 * (lowest background + threshold), floored: an exact integer pre-test of B16
    thr16min = int(math.floor(16.0 * (params[9] + thr)))
    # candidates need B16 > thr16; with a scalar background that is the whole threshold test
    # (thr16 is the exact integer bound of the float test ``B16 / 16 - bg > thr``)
    scalar_bg = bg.shape[0] == 1
    thr16 = thr16min
    if scalar_bg:
        b0 = bg[0, 0]
        t = thr16min
        while t / 16.0 - b0 > thr:
            t -= 1
        while not t / 16.0 - b0 > thr:
            t += 1
        thr16 = t - 1
    one = np.uint64(1)
    vid = vid0
    KW = np.uint64(((127 - rt) if 0 <= rt < 127 else 0) * 0x0101010101010101)
    use_words = use_words and 0 <= rt < 127
    # the word path's tiles hold every pixel with a hot raw pixel (> rt) in its 3x3 block; a
    # pixel outside them has B16 <= 16 rt, so it cannot be above thr16 when thr16 >= 16 rt (true
    # for thr16min = floor(16 (min_bg + thr)) with rt = floor(min_bg + thr), 16 x being exact in
    # floating point; a scalar background's thr16 is within one of thr16min: the rounding cases
    # where it is below thr16min or 16 rt take the row path, which skips spans not above
    # thr16min exactly as before)
    use_words = use_words and thr16 >= thr16min and thr16 >= 16 * rt
    cand = np.empty(W, np.int64)
    stack = np.empty((MAX_PLATEAU, 2), np.int32)
    f = np.empty((3, 3))
    pend = np.empty((64, 15))  # flushed through _finish when full
    npend = 0
    # the gauss fits' scratch, or the precise fit's (20 rows of one value a pixel of its block):
    # one estimator a frame, and the precise one's 7.8 KB only when it runs
    if estimator == EST_PRECISE:
        scr = np.empty((20, (2 * PRECISE_RADIUS + 1) ** 2))
    else:
        scr = np.empty((8, 2 * MARGINAL_RADIUS + 2))
    n_found = 0
    n_rej = 0
    nw = W // 8 if use_words else 1
    acc8 = np.empty(8 * nw, np.uint8)
    accw = acc8.view(np.uint64)
    done = False
    if words is not None:  # (None for frames other than uint8: then not even compiled)
        if use_words:
            # Strip t's candidates (rows [r0, r1)) are found once strip t + 1's hot words are
            # known: a candidate needs a hot pixel in rows [r0 - 1, r1], so in a hot word of
            # strip t, of strip t - 1 hot in its last row or of strip t + 1 hot in its first
            # row.  Runs of adjacent words of their union are the tiles; a tile's box is its hot
            # pixels' bounding box in rows [r0 - 1, r1] dilated by one pixel (so it holds every
            # pixel with a hot pixel in its 3x3 block; two tiles' boxes are at least 6 columns
            # apart).  The box and a one-pixel ring are blurred into tb (absolute columns, rows
            # y - r0 + 1: the strip's tiles side by side), its local maxima above thr16 listed
            # (the ring is blurred exactly, so no neighbour is assumed), and the strip's maxima
            # then taken in raster order: the background test, plateau floods and pending dots
            # come in the order of the row-by-row scan, with the same results.
            nstrips = (H + STRIP_ROWS - 1) // STRIP_ROWS
            hotw = np.empty((3, nw), np.int64)
            nh = np.zeros(3, np.int64)
            uw = np.empty(nw, np.int64)
            rowacc = np.empty(STRIP_ROWS + 2, np.uint64)
            tb = np.empty((STRIP_ROWS + 2, W), np.int32)
            rmax = np.empty(STRIP_ROWS + 2, np.int32)
            fl = np.empty((3, nw), np.int64)  # a strip's hot words hot in its first row
            ll = np.empty((3, nw), np.int64)  # ... in its last row
            nfl = np.zeros(3, np.int64)
            nll = np.zeros(3, np.int64)
            sv = np.empty(STRIP_ROWS * W, np.int64)
            for s in range(nstrips + 1):
                if s < nstrips:
                    y0 = s * STRIP_ROWS
                    y1 = min(y0 + STRIP_ROWS, H)
                    ns3 = _strip_hot_words(img, y0, y1, rt, KW, acc8, accw, hotw, s % 3)
                    nh[s % 3] = ns3
                    nfl[s % 3] = _row_hot_words(words, y0, KW, hotw, s % 3, ns3, fl)
                    nll[s % 3] = _row_hot_words(words, y1 - 1, KW, hotw, s % 3, ns3, ll)
                else:
                    nh[s % 3] = 0
                    nfl[s % 3] = 0
                    nll[s % 3] = 0
                t = s - 1
                if t < 0:
                    continue
                sa = (t + 2) % 3  # strip t - 1 (none before strip 0: the counts start at 0)
                sb = t % 3
                sc = s % 3  # strip t + 1
                if nll[sa] + nh[sb] + nfl[sc] == 0:
                    continue  # no hot pixel in rows r0 - 1 .. r1
                r0 = t * STRIP_ROWS
                r1 = min(r0 + STRIP_ROWS, H)
                nu = _merge_hot(ll, sa, nll[sa], hotw, sb, nh[sb], fl, sc, nfl[sc], uw)
                yl = max(r0 - 1, 0)
                yh = min(r1, H - 1)
                nsv = 0
                g = 0
                while g < nu:
                    wa = uw[g]
                    g += 1
                    while g < nu and uw[g] == uw[g - 1] + 1:
                        g += 1
                    ymin, ymax, xmin, xmax = _tile_box(words, KW, wa, uw[g - 1], yl, yh, rowacc)
                    if ymin < 0:
                        continue
                    ya = max(max(ymin - 1, r0), 1)
                    yb = min(min(ymax + 1, r1 - 1), H - 2)
                    xa = max(xmin - 1, 1)
                    xb = min(xmax + 1, W - 2)
                    if ya > yb or xa > xb:
                        continue
                    # the box and a one-pixel ring blurred, row by row
                    for yy in range(ya - 1, yb + 2):
                        rmax[yy - r0 + 1] = _B_span(img, tb, yy - r0 + 1, yy, xa - 1, xb + 1, H, W)
                    nsv = _tile_maxima(tb, rmax, r0, ya, yb, xa, xb, thr16, cand, sv, nsv, W)
                # the strip's maxima in raster order (each tile's come in raster order: an insertion
                # sort of a few keys)
                for i in range(1, nsv):
                    key = sv[i]
                    k = i
                    while k > 0 and sv[k - 1] > key:
                        sv[k] = sv[k - 1]
                        k -= 1
                    sv[k] = key
                for q in range(nsv):
                    y = sv[q] // W
                    x = sv[q] - y * W
                    j = y - r0 + 1
                    v16 = tb[j, x]
                    if not scalar_bg and not v16 / 16.0 - bg[y, x] > thr:
                        continue
                    tie = ((v16 == tb[j, x - 1]) | (v16 == tb[j, x + 1]) | (v16 == tb[j - 1, x - 1])
                           | (v16 == tb[j - 1, x]) | (v16 == tb[j - 1, x + 1])
                           | (v16 == tb[j + 1, x - 1]) | (v16 == tb[j + 1, x])
                           | (v16 == tb[j + 1, x + 1]))
                    if tie:  # a plateau: one flood per frame, one dot at its first pixel
                        ok, n, my, mx, vid = _plateau_dot(img, y, x, v16, stack, visit, vid,
                                                          vid0, H, W)
                        if ok == 2:
                            n_rej += 1  # too big (counted per MAX_PLATEAU-pixel piece)
                        if ok != 1:
                            continue
                    else:
                        n = 1
                        my = float(y)
                        mx = float(x)
                    if use_mask and mask[y, x] == 0:
                        continue
                    if npend == pend.shape[0]:
                        n_found, n_rej = _finish(img, bg, pend, npend, out, n_found, n_rej,
                                                 estimator, max_width, max_elong, read_var, gain,
                                                 f, scr, H, W)
                        npend = 0
                    _pend_head(pend, npend, y, x, v16, n, my, mx)
                    # the 3x3 block of 16 B, row by row
                    for jj in range(3):
                        for ii in range(3):
                            pend[npend, 6 + 3 * jj + ii] = tb[j - 1 + jj, x - 1 + ii]
                    npend += 1
            done = True
    if not done:
        maxruns = W // 2 + 2
        runs = np.empty((3, maxruns, 2), np.int32)
        nruns = np.zeros(3, np.int32)
        spans = np.empty((3 * maxruns, 2), np.int32)
        brow = np.empty((3, W), np.int32)
        nbv = np.empty(6, np.int64)
        r = -1
        while r < H:
            r += 1
            # scan row r (hot runs), then test the candidates of row y = r - 1
            if r < H:
                nruns[r % 3] = _scan_row(img[r], rt, runs, r % 3, W)
            y = r - 1
            if y < 1 or y > H - 2:
                continue
            s0 = (y - 1) % 3
            s1 = y % 3
            s2 = (y + 1) % 3
            n0 = nruns[s0]
            n1 = nruns[s1]
            n2 = nruns[s2]
            if n0 + n1 + n2 == 0:
                continue
            # candidate spans: the union of the three rows' runs, dilated by one column
            ns = 0
            i0 = 0
            i1 = 0
            i2 = 0
            while i0 < n0 or i1 < n1 or i2 < n2:
                best = W + 10
                which = 0
                if i0 < n0 and runs[s0, i0, 0] < best:
                    best = runs[s0, i0, 0]
                    which = 0
                if i1 < n1 and runs[s1, i1, 0] < best:
                    best = runs[s1, i1, 0]
                    which = 1
                if i2 < n2 and runs[s2, i2, 0] < best:
                    best = runs[s2, i2, 0]
                    which = 2
                if which == 0:
                    xa = runs[s0, i0, 0] - 1
                    xb = runs[s0, i0, 1] + 1
                    i0 += 1
                elif which == 1:
                    xa = runs[s1, i1, 0] - 1
                    xb = runs[s1, i1, 1] + 1
                    i1 += 1
                else:
                    xa = runs[s2, i2, 0] - 1
                    xb = runs[s2, i2, 1] + 1
                    i2 += 1
                if ns > 0 and xa <= spans[ns - 1, 1] + 1:
                    if xb > spans[ns - 1, 1]:
                        spans[ns - 1, 1] = xb
                else:
                    spans[ns, 0] = xa
                    spans[ns, 1] = xb
                    ns += 1
            for k in range(ns):
                xa = max(spans[k, 0], 1)
                xb = min(spans[k, 1], W - 2)
                if xa > xb:
                    continue
                # blurred span (one column more each side for the row-neighbour test); nothing above
                # the lowest threshold -> no dot in it
                if _B_span(img, brow, 1, y, xa - 1, xb + 1, H, W) <= thr16min:
                    continue
                # candidates (above the threshold, not below their row neighbours), listed without
                # a branch per pixel (those were mispredicted about half the time)
                nc = 0
                for ux in range(np.uint64(xa), np.uint64(xb + 1)):
                    c16 = brow[1, ux]
                    ok = (c16 > thr16) & (c16 >= brow[1, ux - one]) & (c16 >= brow[1, ux + one])
                    cand[nc] = ux
                    nc += ok
                for kc in range(nc):
                    x = cand[kc]
                    v16 = brow[1, x]
                    if not scalar_bg and not v16 / 16.0 - bg[y, x] > thr:
                        continue
                    # the other rows on demand, vertical neighbours first: on a spot's flank the
                    # neighbour towards the centre is greater, so most rows stop after one blur
                    tie = v16 == brow[1, x - 1] or v16 == brow[1, x + 1]
                    greater = False
                    for k2 in range(6):
                        if k2 == 0:
                            b = _blur_at(img, y - 1, x, H, W)
                        elif k2 == 1:
                            b = _blur_at(img, y + 1, x, H, W)
                        elif k2 == 2:
                            b = _blur_at(img, y - 1, x - 1, H, W)
                        elif k2 == 3:
                            b = _blur_at(img, y - 1, x + 1, H, W)
                        elif k2 == 4:
                            b = _blur_at(img, y + 1, x - 1, H, W)
                        else:
                            b = _blur_at(img, y + 1, x + 1, H, W)
                        if b > v16:
                            greater = True
                            break
                        nbv[k2] = b
                        if b == v16:
                            tie = True
                    if greater:
                        continue
                    if tie:  # a plateau: one flood per frame, one dot at its first pixel
                        ok, n, my, mx, vid = _plateau_dot(img, y, x, v16, stack, visit, vid,
                                                          vid0, H, W)
                        if ok == 2:
                            n_rej += 1  # too big (counted per MAX_PLATEAU-pixel piece)
                        if ok != 1:
                            continue
                    else:
                        n = 1
                        my = float(y)
                        mx = float(x)
                    if use_mask and mask[y, x] == 0:
                        continue
                    # finish the dot after the scan (the frame is then in the L2 cache: the shape
                    # walks and the fit reach rows the scan has not read yet)
                    if npend == pend.shape[0]:
                        n_found, n_rej = _finish(img, bg, pend, npend, out, n_found, n_rej,
                                                 estimator, max_width, max_elong, read_var, gain,
                                                 f, scr, H, W)
                        npend = 0
                    _pend_head(pend, npend, y, x, v16, n, my, mx)
                    # the 3x3 block of 16 B, row by row (the shape test and the estimators start
                    # from it)
                    pend[npend, 6] = nbv[2]
                    pend[npend, 7] = nbv[0]
                    pend[npend, 8] = nbv[3]
                    pend[npend, 9] = brow[1, x - 1]
                    pend[npend, 10] = v16
                    pend[npend, 11] = brow[1, x + 1]
                    pend[npend, 12] = nbv[4]
                    pend[npend, 13] = nbv[1]
                    pend[npend, 14] = nbv[5]
                    npend += 1
    n_found, n_rej = _finish(img, bg, pend, npend, out, n_found, n_rej, estimator, max_width,
                             max_elong, read_var, gain, f, scr, H, W)
    params[8] = vid
    return n_found, n_rej, vid


@njit(cache=True)
def _sort_by_key(out, n):
    """Rows out[:n] in increasing key (column 3); they come in raster order already, so this is
    a check (an insertion sort would repair any row out of place)."""
    for i in range(1, n):
        if out[i, 3] < out[i - 1, 3]:
            j = i
            while j > 0 and out[j, 3] < out[j - 1, 3]:
                for c in range(OUT_COLS):
                    t = out[j, c]
                    out[j, c] = out[j - 1, c]
                    out[j - 1, c] = t
                j -= 1


@njit(cache=True)
def _brightest(out, n, k):
    """Mask of the k rows of out[:n] with the largest peak (column 2), ties to the lower row
    (a stable bottom-up merge sort of the row indices by decreasing peak)."""
    idx = np.arange(n)
    tmp = np.empty(n, np.int64)
    width = 1
    while width < n:
        for lo in range(0, n, 2 * width):
            mid = min(lo + width, n)
            hi = min(lo + 2 * width, n)
            i = lo
            j = mid
            t = lo
            while i < mid and j < hi:
                if out[idx[j], 2] > out[idx[i], 2]:
                    tmp[t] = idx[j]
                    j += 1
                else:
                    tmp[t] = idx[i]
                    i += 1
                t += 1
            while i < mid:
                tmp[t] = idx[i]
                i += 1
                t += 1
            while j < hi:
                tmp[t] = idx[j]
                j += 1
                t += 1
        idx, tmp = tmp, idx
        width *= 2
    keep = np.zeros(n, np.bool_)
    for q in range(k):
        keep[idx[q]] = True
    return keep


def _frame_words(img, use_words):
    """The (H, W // 8) uint64 view of a uint8 frame when ``use_words``, else 8 of its bytes as a
    (1, 1) word array (not read); None for other frame dtypes."""
    if img.dtype != np.uint8:
        return None
    if use_words:
        return img.view(np.uint64)
    return img.reshape(-1)[:8].view(np.uint64).reshape(1, 1)


@overload(_frame_words)
def _frame_words_nb(img, use_words):
    """:func:`_frame_words` chosen by the frame's type when numba compiles its caller: for a
    uint16 frame ``words`` is None, so :func:`detect_frame`'s word path is pruned, not compiled."""
    if img.dtype != types.uint8:
        return lambda img, use_words: None

    def impl(img, use_words):
        if use_words:
            return img.view(np.uint64)
        return img.reshape(-1)[:8].view(np.uint64).reshape(1, 1)

    return impl


@njit(cache=True)
def detect_select(img, bg, mask, params, visit, out, dots):
    """:func:`detect_frame`, then the ``max_dots`` brightest in raster order into ``dots``
    ((>= max_dots, 3) float32, owned by the caller: no allocation per call for the result).

    ``params[11]`` is 1 when the frame width is a multiple of 8 (then a uint8 frame takes the
    word path, its uint64 view made here rather than by the caller: one array less to make in
    Python and to unbox), ``params[12]`` the flag ``use_mask`` (packed with the other
    parameters: fewer arguments for numba to unbox).  Returns (N, overflow, rejected, found):
    the dots are ``dots[:N]``; ``params[8]`` gets the last flood id used.  A frame that is not
    C-contiguous (its strides: the typed entry point does not check the layout) returns N = -1
    and touches nothing.
    """
    H, W = img.shape
    if img.strides[1] != img.itemsize or img.strides[0] != W * img.itemsize:
        return -1, 0, 0, 0  # not C-contiguous (the caller's fast path does not check it)
    max_dots = int(params[7])
    use_words = params[11] != 0.0 and img.itemsize == 1
    use_mask = params[12] != 0.0
    words = _frame_words(img, use_words)
    n, rej, _ = detect_frame(img, words, use_words, bg, mask, use_mask, params, visit, out)
    stored = min(n, out.shape[0])
    # rows are found in raster order; (hand-written sorts here: numba's np.sort / np.argsort
    # were about a third of the cold compilation time)
    _sort_by_key(out, stored)
    keep_n = min(stored, max_dots)
    if stored > max_dots:
        # the brightest max_dots, ties broken by raster order, kept in raster order
        keep = _brightest(out, stored, max_dots)
        q = 0
        for i in range(stored):
            if keep[i]:
                dots[q, 0] = out[i, 0]
                dots[q, 1] = out[i, 1]
                dots[q, 2] = out[i, 2]
                q += 1
    else:
        for i in range(keep_n):
            dots[i, 0] = out[i, 0]
            dots[i, 1] = out[i, 1]
            dots[i, 2] = out[i, 2]
    return keep_n, n - keep_n, rej, n


@njit(cache=True)
def frame_max(img):
    """Maximum of a frame: one read of every pixel (the memory floor of the benchmark)."""
    H, W = img.shape
    m = img[0, 0]
    for y in range(H):
        row = img[y]
        for x in range(W):
            m = max(m, row[x])
    return m
