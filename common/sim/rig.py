"""Default camera rigs of the simulated studio (thesis B.1.1).

World = the floor frame of SPEC §5: Z up, origin at the floor triangle's
right-angle bulb, which sits at the centre of a 3 m (X) × 5 m (Y) capture floor
(x in [-1.5, 1.5], y in [-2.5, 2.5]).

``default_rig(4)``: four 640×480 cameras on a 180° arc on the +X side of the
floor (azimuths -80°, -27°, 27°, 80° about the floor centre), 2.2-2.5 m high,
aimed at (0, 0, 0.9).  Three have 6 mm-like lenses (f = 800 px, k1 = -0.12,
k2 = 0.05); camera ``cam2`` has a 4.2 mm-like lens (f = 560 px, k1 = -0.22,
k2 = 0.08) and stands nearer (3.9 m instead of 5.5 m), as in the thesis's room.
``default_rig(8)``: a ring of eight 6 mm-like cameras every 45° at 5.5 m.
Any other count: ``n <= 6`` on the arc, more on the ring.  The rigs are
deterministic (no randomness), so every process that builds one gets the same
cameras.
"""
from __future__ import annotations

import math

import numpy as np

from ..calibration import Calibration
from ..camera import Camera

WIDTH, HEIGHT = 640, 480
#: capture floor half-extents (m): 3 m along X, 5 m along Y
FLOOR_HALF_X_M, FLOOR_HALF_Y_M = 1.5, 2.5
TARGET_M = (0.0, 0.0, 0.9)
F_6MM_PX, DIST_6MM = 800.0, (-0.12, 0.05, 0.0, 0.0, 0.0)
F_42MM_PX, DIST_42MM = 560.0, (-0.22, 0.08, 0.0, 0.0, 0.0)
RADIUS_M = 5.5
NEAR_RADIUS_M = 3.9


def _cam(i: int, az_deg: float, radius: float, height: float, f: float, dist) -> Camera:
    az = math.radians(az_deg)
    eye = (radius * math.cos(az), radius * math.sin(az), height)
    c = Camera.look_at(f"cam{i + 1}", WIDTH, HEIGHT, f, eye, TARGET_M, dist=np.array(dist))
    # a real principal point is never exactly central
    c.cx += 3.0 * math.sin(1.7 * i + 0.3)
    c.cy += 2.0 * math.cos(2.3 * i + 0.1)
    c.quality = {"source": "lumocap simulated studio (true rig)"}
    return c


def default_rig(n_cameras: int = 4, layout: str | None = None) -> Calibration:
    """The simulated studio's cameras, world = floor.

    Parameters
    ----------
    n_cameras : int
        Number of cameras, 1 to 16.
    layout : {"arc", "ring"} or None
        None picks the 180° arc for up to 6 cameras, the ring beyond.

    Returns
    -------
    Calibration
        Cameras ``cam1`` ... ``camN`` with intrinsics, distortion and extrinsics.
    """
    if not (isinstance(n_cameras, (int, np.integer)) and 1 <= n_cameras <= 16):
        raise ValueError(f"n_cameras must be an integer in 1..16, got {n_cameras!r}")
    layout = layout or ("arc" if n_cameras <= 6 else "ring")
    cams = []
    if layout == "arc":
        az = np.linspace(-80.0, 80.0, n_cameras) if n_cameras > 1 else np.array([0.0])
        for i, a in enumerate(az):
            wide = n_cameras >= 3 and i == 1
            cams.append(_cam(i, float(a), NEAR_RADIUS_M if wide else RADIUS_M,
                             2.2 + 0.3 * (i % 2), F_42MM_PX if wide else F_6MM_PX,
                             DIST_42MM if wide else DIST_6MM))
    elif layout == "ring":
        for i in range(n_cameras):
            a = -180.0 + 360.0 * (i + 0.5) / n_cameras
            cams.append(_cam(i, a, RADIUS_M, 2.2 + 0.4 * (i % 2), F_6MM_PX, DIST_6MM))
    else:
        raise ValueError(f"layout must be 'arc' or 'ring', got {layout!r}")
    return Calibration(cams, "floor")
