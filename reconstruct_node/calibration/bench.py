"""Calibration benchmark rows for ``lumocap bench`` (``run(quick)``, see :mod:`common.bench`).

One row per method on the same synthetic wand recording (default rig, 0.1 px
noise): time per calibration, and accuracy fields (rod-length std and ray
residual against the noise floor, worst camera centre/orientation error).
The baseline is OpenCV's USAC_MAGSAC route (``cv2.findEssentialMat`` +
``cv2.recoverPose`` chained and scaled by the rod).  Not registered in
``common.bench.BENCHES`` by this package (the registry is the lead's): add
``"calibrate": "reconstruct_node.calibration.bench"`` to use it from the CLI.
"""
from __future__ import annotations


def run(quick: bool = False) -> list[dict]:
    from common.bench import with_speedup

    from .compare import _rows
    from . import synthetic as S

    n = 900 if quick else 3600
    truth = S.default_rig()
    uv = S.shuffle_ends(S.observe(truth, S.wand_motion(n), 0.1))
    rows = _rows(truth, uv, 1.5, skip_aniposelib=quick)
    floor = rows[0]
    base = next((r for r in rows if r["method"] == "opencv USAC_MAGSAC" and "seconds" in r), None)
    out = []
    for r in rows[1:]:
        if "seconds" not in r:
            continue
        row = {"bench": "calibrate", "case": f"wand 4 cams x {n} frames", "impl": r["method"],
               "ms": r["seconds"] * 1e3, "rod_std_mm": r["rod_std_mm"],
               "rod_std_floor_mm": floor["rod_std_mm"], "ray_rms_mm": r["ray_rms_mm"],
               "ray_rms_floor_mm": floor["ray_rms_mm"], "centre_err_max_mm": r["centre_err_max_mm"],
               "angle_err_max_deg": r["angle_err_max_deg"]}
        if base is not None:
            with_speedup(row, base["method"], base["seconds"] * 1e3)
        out.append(row)
    return out
