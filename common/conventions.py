"""Conventions used everywhere in lumocap, written down once.

Units
    Metres, seconds, radians in every API and file, unless a name says
    otherwise (``_px`` pixels, ``_ns`` nanoseconds, ``_mm`` millimetres in C3D
    files, ``_deg`` degrees).  Times on the wire are CLOCK_REALTIME
    nanoseconds (``t_ns``).

World frame
    Right-handed, Z up, origin and X/Y axes from the floor triangle
    (SPEC §4-§5): origin at the right-angle bulb, X along leg A, Y along leg B.

Camera frame and pixels
    OpenCV: x right, y down, z forward.  Pixel (0, 0) is the *centre* of the
    top-left pixel, so an image spans [-0.5, W-0.5] x [-0.5, H-0.5].  Points
    are (u, v) = (column, row); image arrays are indexed ``img[row, col]``.
    ``x_cam = R(rvec) @ x_world + tvec`` (world→camera).

Quaternions
    w-first ``(w, x, y, z)``, unit norm.

Missing data
    NaN in fixed-shape arrays (never ragged lists): a marker not seen is a row
    of NaN in ``xyz_m (M, 3)``.

Shape letters
    C cameras, N points/dots, M labelled markers, K unlabelled points,
    J joints, T frames.

Arm (SPEC §5)
    Shoulder frame parallel to the world axes, origin at the shoulder; the
    straight arm in the zero pose points along +X; P = g1 g2 g3 g4 P0
    (thesis eq. 2.1).
"""

#: The thesis's 18 markers, in file and message order (SPEC §6).
MARKERS = ("FHEAD", "LHEAD", "RHEAD", "NECK", "LSHO", "RSHO", "LELB", "RELB", "LWRI", "RWRI",
           "LHIP", "RHIP", "LKNE", "RKNE", "LANK", "RANK", "LTOE", "RTOE")
MARKER_INDEX = {name: i for i, name in enumerate(MARKERS)}
DEFAULT_RATE_HZ = 60.0
