"""numba kernels of the live node's glue around the grouper and the labeller, each beside its
plain-numpy reference twin (``*_ref``) that the tests compare it with, element for element.

On the 2-core live machine a numpy call on these few-element arrays costs 1.5-13 us (the
caches are cold between frames); what these replace was a dozen such calls per camera and
per frame.

* :func:`uv_pairs` — a camera's dots ``(N, >=2)`` (the ``dots`` message's ``(N, 3)`` ``<f4``
  view, or any float array) as contiguous float64 pixel pairs ``(N, 2)`` and whether all are
  finite (``np.asarray(uv, float)[:, :2]`` and ``np.isfinite(...).all()``);
* :func:`markers_arrays` — the ``markers`` message's arrays in their wire dtypes (``<f4``,
  the support clipped to ``<u2``) and whether the unlabelled points are all finite
  (:func:`reconstruct_node.live.markers_payload`).

Letters: N dots, M labelled markers, K unlabelled points.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def uv_pairs(dots):
    """``(uv (N, 2) float64, all finite)`` of ``dots (N, >=2)`` (float32 or float64)."""
    n = dots.shape[0]
    uv = np.empty((n, 2))
    ok = True
    for i in range(n):
        x = np.float64(dots[i, 0])
        y = np.float64(dots[i, 1])
        uv[i, 0] = x
        uv[i, 1] = y
        if not (np.isfinite(x) and np.isfinite(y)):
            ok = False
    return uv, ok


def uv_pairs_ref(dots: np.ndarray) -> tuple[np.ndarray, bool]:
    """numpy reference of :func:`uv_pairs`."""
    uv = np.ascontiguousarray(np.asarray(dots, float)[:, :2])
    return uv, bool(np.isfinite(uv).all())


@njit(cache=True, error_model="numpy")
def markers_arrays(xyz, res, sup, unl):
    """``(xyz <f4, residual <f4, support <u2 (clipped to 0..65535), unlabeled <f4, all of
    unlabeled finite)``, the same shapes."""
    M = xyz.shape[0]
    K = unl.shape[0]
    x4 = np.empty((M, 3), np.float32)
    r4 = np.empty(M, np.float32)
    s2 = np.empty(M, np.uint16)
    u4 = np.empty((K, 3), np.float32)
    for i in range(M):
        for j in range(3):
            x4[i, j] = np.float32(xyz[i, j])
        r4[i] = np.float32(res[i])
        s = sup[i]
        s2[i] = np.uint16(0 if s < 0 else (65535 if s > 65535 else s))
    fin = True
    for i in range(K):
        for j in range(3):
            v = np.float32(unl[i, j])
            u4[i, j] = v
            if not np.isfinite(v):
                fin = False
    return x4, r4, s2, u4, fin


def markers_arrays_ref(xyz, res, sup, unl):
    """numpy reference of :func:`markers_arrays`."""
    u4 = unl.astype("<f4")
    return (xyz.astype("<f4"), res.astype("<f4"), np.clip(sup, 0, 65535).astype("<u2"), u4,
            not u4.size or bool(np.isfinite(u4).all()))


def warm_up() -> None:
    """Compile (or load from the cache) the kernels for the types the live node passes: the
    dots as the message's read-only ``<f4`` view and as writable float32/float64 arrays."""
    d = np.zeros((2, 3), np.float32)
    ro = np.frombuffer(d.tobytes(), np.float32).reshape(2, 3)
    for a in (ro, d, d.astype(np.float64), np.zeros((2, 2))):
        uv_pairs(a)
    markers_arrays(np.zeros((18, 3)), np.zeros(18), np.zeros(18, np.int64), np.zeros((2, 3)))
