"""Calibration files (SPEC §4): load, validate, merge and save.

A calibration is a world name and a list of :class:`common.camera.Camera`.
Unknown keys outside ``[camera.quality]`` are errors naming the key.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tomli_w

from .camera import Camera
from .errors import InputError
from .tomlio import load_toml

_CAMERA_KEYS = {"id", "width", "height", "fx", "fy", "cx", "cy", "dist", "rvec", "tvec", "quality"}
_TOP_KEYS = {"units", "world", "camera"}


@dataclass
class Calibration:
    """A set of cameras in one world frame.

    Attributes
    ----------
    cameras : list of Camera
    world : str
        ``"floor"``, ``"camera:<id>"`` or any label.
    """

    cameras: list[Camera]
    world: str = "floor"
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        ids = [c.id for c in self.cameras]
        dup = {i for i in ids if ids.count(i) > 1}
        if dup:
            raise InputError(f"calibration: camera id(s) {sorted(dup)} appear more than once")

    def camera(self, cam_id: str) -> Camera:
        for c in self.cameras:
            if c.id == cam_id:
                return c
        raise KeyError(f"calibration has no camera {cam_id!r} (it has {self.ids})")

    @property
    def ids(self) -> list[str]:
        return [c.id for c in self.cameras]

    def merged(self, other: "Calibration") -> "Calibration":
        """This calibration with ``other``'s cameras replacing or adding by id."""
        by_id = {c.id: c for c in self.cameras}
        for c in other.cameras:
            by_id[c.id] = c
        return Calibration(list(by_id.values()), other.world if other.cameras else self.world)


def _num(tbl: dict, key: str, where: str, integer: bool = False) -> float:
    if key not in tbl:
        raise InputError(f"{where}: missing key {key!r}")
    v = tbl[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
        raise InputError(f"{where}: key {key!r} must be {'an integer' if integer else 'a number'}, "
                         f"got {v!r}")
    if not math.isfinite(v):
        raise InputError(f"{where}: key {key!r} is not finite")
    return v


def _vec(tbl: dict, key: str, where: str, n: int) -> np.ndarray:
    v = tbl[key]
    if (not isinstance(v, list) or len(v) != n
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
        raise InputError(f"{where}: key {key!r} must be a list of {n} numbers, got {v!r}")
    a = np.asarray(v, float)
    if not np.isfinite(a).all():
        raise InputError(f"{where}: key {key!r} has non-finite values")
    return a


def calibration_from_dict(doc: dict, source: str = "calibration") -> Calibration:
    """Validated :class:`Calibration` of a parsed TOML document."""
    for k in doc:
        if k not in _TOP_KEYS:
            raise InputError(f"{source}: unknown key {k!r} (expected {sorted(_TOP_KEYS)})")
    if doc.get("units", "m") != "m":
        raise InputError(f"{source}: units = {doc['units']!r}, only 'm' is supported")
    world = doc.get("world", "floor")
    if not isinstance(world, str):
        raise InputError(f"{source}: key 'world' must be a string")
    tables = doc.get("camera", [])
    if not isinstance(tables, list):
        raise InputError(f"{source}: 'camera' must be an array of tables ([[camera]])")
    cams = []
    for i, t in enumerate(tables):
        where = f"{source}: [[camera]] #{i + 1}"
        if not isinstance(t, dict):
            raise InputError(f"{where}: not a table")
        for k in t:
            if k not in _CAMERA_KEYS:
                raise InputError(f"{where}: unknown key {k!r}")
        if not isinstance(t.get("id"), str):
            raise InputError(f"{where}: key 'id' must be a string")
        where = f"{source}: camera {t['id']!r}"
        w, h = int(_num(t, "width", where, True)), int(_num(t, "height", where, True))
        if w <= 0 or h <= 0:
            raise InputError(f"{where}: width/height must be positive")
        fx, fy = _num(t, "fx", where), _num(t, "fy", where)
        if fx <= 0 or fy <= 0:
            raise InputError(f"{where}: fx/fy must be positive")
        cx, cy = _num(t, "cx", where), _num(t, "cy", where)
        dist = _vec(t, "dist", where, len(t["dist"]) if isinstance(t.get("dist"), list)
                    and len(t["dist"]) in (1, 2, 4, 5) else 5) if "dist" in t else np.zeros(5)
        has_r, has_t = "rvec" in t, "tvec" in t
        if has_r != has_t:
            raise InputError(f"{where}: rvec and tvec must be given together")
        rvec = _vec(t, "rvec", where, 3) if has_r else None
        tvec = _vec(t, "tvec", where, 3) if has_t else None
        quality = t.get("quality", {})
        if not isinstance(quality, dict):
            raise InputError(f"{where}: 'quality' must be a table")
        cams.append(Camera(t["id"], w, h, fx, fy, cx, cy, dist, rvec, tvec, dict(quality)))
    return Calibration(cams, world)


def load_calibration(path: str | Path) -> Calibration:
    """Read a calibration TOML file; :class:`InputError` names the file and key at fault."""
    return calibration_from_dict(load_toml(path, "calibration file"), str(path))


def _clean(obj):
    """TOML-safe copy of quality tables (numpy scalars/arrays → Python)."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [_clean(v) for v in list(obj)]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    return obj


def calibration_to_dict(cal: Calibration) -> dict:
    cams = []
    for c in cal.cameras:
        t = {"id": c.id, "width": int(c.width), "height": int(c.height), "fx": float(c.fx),
             "fy": float(c.fy), "cx": float(c.cx), "cy": float(c.cy),
             "dist": [float(x) for x in c.dist]}
        if c.rvec is not None:
            t["rvec"] = [float(x) for x in c.rvec]
            t["tvec"] = [float(x) for x in c.tvec]
        if c.quality:
            t["quality"] = _clean(c.quality)
        cams.append(t)
    return {"units": "m", "world": cal.world, "camera": cams}


def save_calibration(cal: Calibration, path: str | Path) -> None:
    """Write a calibration TOML file atomically (write, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(tomli_w.dumps(calibration_to_dict(cal)))
    tmp.replace(path)
