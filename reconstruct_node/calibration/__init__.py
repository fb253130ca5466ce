"""Studio calibration: camera intrinsics (boards), wand extrinsics, floor frame.

Modules
-------
wand
    Extrinsics of all cameras from a two-bulb rod waved through the volume
    (thesis B.2.1: Longuet-Higgins + 5-DOF refinement per pair, consistent
    scales, then a joint sparse bundle adjustment with the rod length).
floor
    World frame from a three-bulb right-angle triangle on the floor (SPEC §4).
intrinsics
    Chessboard / ChArUco intrinsics (thesis model f, c, k1 or OpenCV's full model).
report
    Quality figures and PNG plots shared by the commands.
cli
    ``lumocap calibrate intrinsics|wand|floor``.
"""
