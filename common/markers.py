"""Marker data (SPEC §4, §6): C3D, TRC and CSV read/write and the 18-marker set.

C3D goes through `ezc3d <https://github.com/pyomeco/ezc3d>`_: it is maintained
(releases every few months, conda-forge and PyPI wheels), reads the files of
every major vendor (Vicon, Qualisys, Motion Analysis, the CMU database) and
writes files they read back, and exposes what lumocap needs intact: labels,
units, the rate, the header's first frame and per-sample residuals.

Letters: T frames, M labelled markers, K unlabelled trajectories.

Conventions of this module
--------------------------
* Positions are metres in the world frame of SPEC §5 (Z up).  Files are read
  in their own units (C3D ``POINT:UNITS``, TRC ``Units``, CSV column suffix
  ``_mm`` or ``_m``) and converted.
* Missing samples are NaN.  A sample stored as exact zeros (all three
  coordinates 0.0) or with a negative residual is missing (SPEC §6).
* Labels lose any subject prefix (``liu:LFHD`` → ``LFHD``).  Labels ``*0``,
  ``*1``, ... (Vicon's unlabelled trajectories) go to ``unlabeled_m``.
* Vertical axis: a Y-up file (OpenSim/AddBiomechanics TRC, Y-up C3D) is rotated
  by +90° about X, ``(x, y, z) → (x, -z, y)``, so that its up axis becomes +Z.
  The rule (``up="auto"``): a C3D file whose ``POINT:Y_SCREEN`` is ``+Y`` is
  Y up, otherwise a C3D file is Z up; for TRC and CSV the up axis is the one of
  Y and Z along which the markers are spread most within a frame (median over
  frames of max - min): a person is taller than wide or deep.  Pass ``up="y"``
  or ``up="z"`` to override.
* ``first_frame`` is the studio frame index of row 0.  C3D stores it + 1 in its
  header (SPEC §4) and, because that field is 16-bit, also in
  ``TRIAL:ACTUAL_START_FIELD`` (Vicon's two-word form), which reading prefers; TRC ``Frame#`` and CSV ``frame`` columns hold the studio
  frame index + 1 and the studio frame index respectively.
"""
from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .conventions import MARKERS
from .errors import InputError

#: C3D POINT:SCALE written (negative = float storage); residual resolution 0.1 mm.
C3D_POINT_SCALE = -0.1
#: Largest residual a C3D file can hold at that scale (one byte of 0.1 mm), mm.
C3D_MAX_RESIDUAL_MM = 255 * abs(C3D_POINT_SCALE)

#: Frames one C3D file holds (16-bit header counts, as ezc3d reads and writes them).
C3D_MAX_FRAMES = 65535

_UNIT_SCALE = {"mm": 1e-3, "m": 1.0, "cm": 1e-2, "dm": 0.1, "in": 0.0254, "inch": 0.0254}
_UNLABELED_RE = re.compile(r"^\*\d+$")

# A rotation of +90 degrees about X: a Y-up file's +Y becomes +Z.
_Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass
class MarkerData:
    """Marker trajectories of one take.

    Attributes
    ----------
    labels : list of str
        Marker names, one per column of ``xyz_m``.
    xyz_m : (T, M, 3) float64 ndarray
        World positions in metres, NaN where missing.
    rate_hz : float
        Sample rate.
    first_frame : int
        Studio frame index of row 0.
    residual_m : (T, M) float64 ndarray or None
        Reconstruction residual in metres, NaN where missing.
    unlabeled_m : list of (T, 3) float64 ndarray, or None
        Continuous unlabelled trajectories (``*0``, ``*1``, ... in files).
    meta : dict
        Free-form facts about the source (path, original units and labels).
    """

    labels: list[str]
    xyz_m: np.ndarray
    rate_hz: float
    first_frame: int = 0
    residual_m: np.ndarray | None = None
    unlabeled_m: list[np.ndarray] | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.labels = [str(s) for s in self.labels]
        self.xyz_m = np.asarray(self.xyz_m, dtype=np.float64)
        if self.xyz_m.ndim != 3 or self.xyz_m.shape[2] != 3:
            raise ValueError(f"xyz_m must have shape (T, M, 3), got {self.xyz_m.shape}")
        if self.xyz_m.shape[1] != len(self.labels):
            raise ValueError(f"xyz_m has {self.xyz_m.shape[1]} markers but labels has "
                             f"{len(self.labels)}")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz}")
        self.rate_hz = float(self.rate_hz)
        self.first_frame = int(self.first_frame)
        if self.residual_m is not None:
            self.residual_m = np.asarray(self.residual_m, dtype=np.float64)
            if self.residual_m.shape != self.xyz_m.shape[:2]:
                raise ValueError(f"residual_m must have shape {self.xyz_m.shape[:2]}, "
                                 f"got {self.residual_m.shape}")
        if self.unlabeled_m is not None:
            u = []
            for i, tr in enumerate(self.unlabeled_m):
                tr = np.asarray(tr, dtype=np.float64)
                if tr.shape != (self.n_frames, 3):
                    raise ValueError(f"unlabeled_m[{i}] must have shape ({self.n_frames}, 3), "
                                     f"got {tr.shape}")
                u.append(tr)
            self.unlabeled_m = u

    @property
    def n_frames(self) -> int:
        return int(self.xyz_m.shape[0])

    @property
    def t_s(self) -> np.ndarray:
        """Time of each row (T,), seconds from the studio's frame 0."""
        return (self.first_frame + np.arange(self.n_frames)) / self.rate_hz

    def marker(self, label: str) -> np.ndarray:
        """Trajectory (T, 3) of one marker."""
        try:
            return self.xyz_m[:, self.labels.index(label)]
        except ValueError:
            raise KeyError(f"no marker {label!r} (have {self.labels})") from None


# --------------------------------------------------------------------------
# label helpers
# --------------------------------------------------------------------------
def strip_prefix(label: str) -> str:
    """``Subject:LFHD`` → ``LFHD`` (SPEC §6); surrounding blanks removed."""
    return label.strip().rsplit(":", 1)[-1].strip()


def _norm(name: str) -> str:
    return re.sub(r"[\s._\-]", "", strip_prefix(name)).lower()


def _split_unlabeled(labels, xyz, res):
    keep = [i for i, s in enumerate(labels) if not _UNLABELED_RE.match(s)]
    unl = [i for i, s in enumerate(labels) if _UNLABELED_RE.match(s)]
    unl.sort(key=lambda i: int(labels[i][1:]))
    unlabeled = [xyz[:, i].copy() for i in unl] or None
    return ([labels[i] for i in keep], xyz[:, keep], None if res is None else res[:, keep],
            unlabeled)


def _clean_missing(xyz: np.ndarray, res: np.ndarray | None) -> None:
    """In place: exact zeros and negative residuals → NaN (SPEC §6)."""
    zero = np.all(xyz == 0.0, axis=-1)
    bad = zero | ~np.all(np.isfinite(xyz), axis=-1)
    if res is not None:
        bad |= ~(res >= 0)
        res[bad] = np.nan
    xyz[bad] = np.nan


def _detect_up(xyz: np.ndarray) -> str:
    """``"y"`` or ``"z"``: the axis along which a frame's markers are spread most."""
    with np.errstate(all="ignore"):
        ext = np.nanmax(xyz, axis=1) - np.nanmin(xyz, axis=1)  # (T, 3)
    if not np.isfinite(ext).any():
        return "z"
    med = np.nanmedian(ext, axis=0)
    return "y" if med[1] > med[2] else "z"


def _apply_up(xyz: np.ndarray, up: str, where: str) -> tuple[np.ndarray, str]:
    if up == "auto":
        up = _detect_up(xyz)
    if up not in ("y", "z"):
        raise InputError(f"{where}: up must be 'auto', 'y' or 'z', got {up!r}")
    if up == "y":
        xyz = xyz @ _Y_UP_TO_Z_UP.T
    return xyz, up


def _scale_of(units: str, where: str) -> float:
    u = units.strip().lower()
    if u not in _UNIT_SCALE:
        raise InputError(f"{where}: unknown length unit {units!r} (expected one of "
                         f"{sorted(_UNIT_SCALE)})")
    return _UNIT_SCALE[u]


# --------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------
def read_markers(path, up: str = "auto") -> MarkerData:
    """Marker data of a ``.c3d``, ``.trc`` or ``.csv`` file, in metres, Z up.

    Parameters
    ----------
    path : path-like
        The file; the format is chosen by extension.
    up : {"auto", "y", "z"}
        The file's vertical axis (see the module notes for the ``auto`` rule).

    Returns
    -------
    MarkerData
        Prefix-free labels, NaN for missing samples, ``unlabeled_m`` from
        ``*N`` trajectories, ``meta["up"]`` the axis that was taken as up.

    Raises
    ------
    InputError
        Missing or unreadable file, unknown units, inconsistent columns.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"marker file {path} does not exist")
    ext = path.suffix.lower()
    if ext == ".c3d":
        return _read_c3d(path, up)
    if ext == ".trc":
        return _read_trc(path, up)
    if ext == ".csv":
        return _read_csv(path, up)
    raise InputError(f"{path}: unknown marker file type {ext!r} (expected .c3d, .trc or .csv)")


def _param(params: dict, group: str, name: str, default=None):
    try:
        return params[group][name]["value"]
    except KeyError:
        return default


def _read_c3d(path: Path, up: str) -> MarkerData:
    import ezc3d

    try:
        c = ezc3d.c3d(str(path))
    except Exception as e:  # ezc3d raises plain RuntimeError/ValueError on bad files
        raise InputError(f"{path}: not a readable C3D file: {e}") from None
    params = c["parameters"]
    labels_raw = list(_param(params, "POINT", "LABELS", []))
    # Files with more than 255 points continue their labels in LABELS2, LABELS3, ...
    k = 2
    while _param(params, "POINT", f"LABELS{k}") is not None:
        labels_raw += list(_param(params, "POINT", f"LABELS{k}"))
        k += 1
    pts = np.asarray(c["data"]["points"], dtype=np.float64)  # (4, M, T)
    m = pts.shape[1]
    labels_raw = labels_raw[:m] + [f"M{i:03d}" for i in range(len(labels_raw), m)]
    rate = float(c["header"]["points"]["frame_rate"])
    if not rate > 0:
        rate = float(np.ravel(_param(params, "POINT", "RATE", [0]))[0])
    if not rate > 0:
        raise InputError(f"{path}: no point rate (header and POINT:RATE are 0)")
    units = _param(params, "POINT", "UNITS", ["mm"])
    units = (units[0] if len(units) else "mm") or "mm"
    scale = _scale_of(units, f"{path}: POINT:UNITS")
    xyz = np.transpose(pts[:3], (2, 1, 0)).copy()  # (T, M, 3)
    res = None
    meta_pts = c["data"].get("meta_points", {}) or {}
    if "residuals" in meta_pts and np.size(meta_pts["residuals"]):
        res = np.asarray(meta_pts["residuals"], dtype=np.float64)[0].T.copy()  # (T, M)
    _clean_missing(xyz, res)
    if up == "auto":
        ys = _param(params, "POINT", "Y_SCREEN", None)
        up = "y" if ys is not None and len(ys) and str(ys[0]).strip().upper() == "+Y" else "z"
    xyz, up = _apply_up(xyz * scale, up, str(path))
    if res is not None:
        res = res * scale
    labels = [strip_prefix(s) for s in labels_raw]
    labels, xyz, res, unl = _split_unlabeled(labels, xyz, res)
    first = int(c["header"]["points"]["first_frame"])  # ezc3d: 0-based (file field - 1)
    # the 16-bit header overflows after 65535 frames; Vicon's TRIAL:ACTUAL_START_FIELD (two
    # 16-bit words, low then high) holds the whole number when present
    asf = _param(params, "TRIAL", "ACTUAL_START_FIELD", None)
    if asf is not None and len(asf) >= 2:
        full = int(round(float(asf[0]))) + 65536 * int(round(float(asf[1])))
        low = full % 65536
        if full >= 1 and (low == (first + 1) % 65536 or low == 0):  # agrees with the header
            first = full - 1
    return MarkerData(labels, xyz, rate, first, res, unl,
                      meta={"path": str(path), "units": units, "up": up,
                            "labels_raw": labels_raw})


def _read_trc(path: Path, up: str) -> MarkerData:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as e:
        raise InputError(f"{path}: cannot read: {e}") from None
    if len(lines) < 5:
        raise InputError(f"{path}: too short for a TRC file ({len(lines)} lines)")
    keys = lines[1].split("\t")
    vals = lines[2].split("\t")
    keys = [k.strip() for k in keys if k.strip()]
    vals = [v.strip() for v in vals if v.strip()]
    hdr = dict(zip(keys, vals))
    try:
        rate = float(hdr.get("DataRate") or hdr.get("CameraRate"))
    except (TypeError, ValueError):
        raise InputError(f"{path}: line 3: no valid DataRate") from None
    units = hdr.get("Units", "mm")
    scale = _scale_of(units, f"{path}: Units")
    names_row = lines[3].split("\t")
    # Marker names sit in columns 2, 5, 8, ... (each followed by two blank cells).
    labels = [names_row[i].strip() for i in range(2, len(names_row), 3) if names_row[i].strip()]
    if not labels:
        raise InputError(f"{path}: line 4 holds no marker names")
    ncols = 2 + 3 * len(labels)
    frames, rows = [], []
    for ln, line in enumerate(lines[5:], start=6):
        if not line.strip():
            continue
        cells = line.split("\t")
        if len(cells) < 2:
            continue
        row = np.full(ncols, np.nan)
        for j, cell in enumerate(cells[:ncols]):
            cell = cell.strip()
            if cell:
                try:
                    row[j] = float(cell)
                except ValueError:
                    raise InputError(f"{path}: line {ln}, column {j + 1}: {cell!r} is not a "
                                     "number") from None
        if math.isnan(row[0]):
            continue
        frames.append(row[0])
        rows.append(row[2:])
    if not rows:
        raise InputError(f"{path}: no data rows")
    xyz = np.asarray(rows).reshape(len(rows), len(labels), 3)
    _clean_missing(xyz, None)
    xyz, up = _apply_up(xyz * scale, up, str(path))
    labels = [strip_prefix(s) for s in labels]
    labels, xyz, _, unl = _split_unlabeled(labels, xyz, None)
    first = int(round(frames[0])) - 1
    return MarkerData(labels, xyz, rate, first, None, unl,
                      meta={"path": str(path), "units": units, "up": up})


_CSV_COL_RE = re.compile(r"^(?P<label>.+)_(?P<ax>x|y|z|res)_(?P<unit>mm|m)$")


def _read_csv(path: Path, up: str) -> MarkerData:
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise InputError(f"{path}: cannot read: {e}") from None
    if len(rows) < 2:
        raise InputError(f"{path}: no header and data rows")
    header = [h.strip() for h in rows[0]]
    if len(header) < 2 or header[0] != "frame" or header[1] != "t_s":
        raise InputError(f"{path}: header must start with 'frame,t_s' (got {header[:2]})")
    cols: dict[str, dict[str, tuple[int, float]]] = {}
    order: list[str] = []
    for j, h in enumerate(header[2:], start=2):
        mt = _CSV_COL_RE.match(h)
        if not mt:
            raise InputError(f"{path}: column {j + 1} {h!r} is not LABEL_{{x,y,z,res}}_{{mm,m}}")
        lab = mt["label"]
        if lab not in cols:
            cols[lab] = {}
            order.append(lab)
        cols[lab][mt["ax"]] = (j, _UNIT_SCALE[mt["unit"]])
    for lab in order:
        miss = [a for a in "xyz" if a not in cols[lab]]
        if miss:
            raise InputError(f"{path}: marker {lab!r} lacks column(s) {miss}")
    data = np.full((len(rows) - 1, len(header)), np.nan)
    for i, r in enumerate(rows[1:]):
        for j, cell in enumerate(r[: len(header)]):
            cell = cell.strip()
            if cell:
                try:
                    data[i, j] = float(cell)
                except ValueError:
                    raise InputError(f"{path}: line {i + 2}, column {header[j]!r}: {cell!r} is "
                                     "not a number") from None
    data = data[np.isfinite(data[:, 0])]
    if not len(data):
        raise InputError(f"{path}: no data rows")
    T = len(data)
    xyz = np.full((T, len(order), 3), np.nan)
    res = np.full((T, len(order)), np.nan)
    has_res = False
    for m, lab in enumerate(order):
        for a, ax in enumerate("xyz"):
            j, s = cols[lab][ax]
            xyz[:, m, a] = data[:, j] * s
        if "res" in cols[lab]:
            has_res = True
            j, s = cols[lab]["res"]
            res[:, m] = data[:, j] * s
    res = res if has_res else None
    _clean_missing(xyz, res)
    xyz, up = _apply_up(xyz, up, str(path))
    ok = np.isfinite(data[:, 1])
    fr, ts = data[ok, 0], data[ok, 1]
    if len(ts) >= 2 and ts[-1] > ts[0]:
        rate = float(fr[-1] - fr[0]) / float(ts[-1] - ts[0])
    else:
        rate = 60.0
    labels = [strip_prefix(s) for s in order]
    labels, xyz, res, unl = _split_unlabeled(labels, xyz, res)
    return MarkerData(labels, xyz, round(rate, 6), int(data[0, 0]), res, unl,
                      meta={"path": str(path), "units": "mixed", "up": up})


# --------------------------------------------------------------------------
# the 18-marker set (SPEC §6)
# --------------------------------------------------------------------------
#: thesis marker -> candidate source-marker groups (normalized names: prefix stripped,
#: lower case, without . _ - blanks), the first group wholly present wins; the marker is
#: their mean.  CMU/Vicon 41 (SPEC §6), MoCap Toolbox/Qualisys (walk1.trc), AddBiomechanics
#: and OpenCap TRC names (data README hints table).
MAPPING: dict[str, list[tuple[str, ...]]] = {
    "FHEAD": [("lfhd", "rfhd"), ("headfl", "headfr")],
    "LHEAD": [("lfhd", "lbhd"), ("headfl", "headbl")],
    "RHEAD": [("rfhd", "rbhd"), ("headfr", "headbr")],
    "NECK": [("c7",), ("shoulderl", "shoulderr"), ("lshoulder", "rshoulder")],
}
_LEFT = {
    "SHO": [("lsho",), ("shoulderl",), ("lshoulder",)],
    "ELB": [("lelb",), ("elbowl",), ("lelbow",), ("lelbowlat",)],
    "WRI": [("lwra", "lwrb"), ("radiusl", "ulnal"), ("lwristradius", "lwristulna"), ("lwrist",)],
    "HIP": [("lfwt", "lbwt"), ("lasi", "lpsi"), ("hipfl", "hipbl"), ("lasis", "lpsis")],
    "KNE": [("lkne",), ("kneel",), ("lknee",), ("lkneelat",)],
    "ANK": [("lank",), ("anklel",), ("lankle",), ("lanklelat",)],
    "TOE": [("ltoe",), ("bigtoel",), ("ltoetip",)],
}


def _mirror_name(n: str) -> str:
    if n.startswith("l"):
        return "r" + n[1:]
    if n.endswith("l"):
        return n[:-1] + "r"
    raise AssertionError(n)


for _part, _cands in _LEFT.items():
    MAPPING["L" + _part] = _cands
    MAPPING["R" + _part] = [tuple(_mirror_name(n) for n in c) for c in _cands]
assert set(MAPPING) == set(MARKERS)


def to_marker_set(data: MarkerData, allow_missing: bool = False) -> MarkerData:
    """The 18 markers of :data:`common.conventions.MARKERS`, in order, from any known set.

    Each thesis marker is the mean of the first group of :data:`MAPPING` whose
    members are all present (a frame where one member is missing is missing).
    Data that already carries the 18 labels is passed through (reordered).

    Parameters
    ----------
    data : MarkerData
    allow_missing : bool
        Give markers that cannot be derived as all-NaN columns instead of raising.

    Raises
    ------
    InputError
        Naming the thesis markers that cannot be derived and the labels found.
    """
    by_norm: dict[str, int] = {}
    for i, s in enumerate(data.labels):
        by_norm.setdefault(_norm(s), i)
    T = data.n_frames
    out = np.full((T, len(MARKERS), 3), np.nan)
    res = None if data.residual_m is None else np.full((T, len(MARKERS)), np.nan)
    used: dict[str, list[str]] = {}
    missing = []
    for m, name in enumerate(MARKERS):
        groups = [(name.lower(),)] + MAPPING[name]
        for g in groups:
            if all(n in by_norm for n in g):
                idx = [by_norm[n] for n in g]
                out[:, m] = data.xyz_m[:, idx].mean(axis=1)  # NaN if any member is missing
                if res is not None:
                    res[:, m] = data.residual_m[:, idx].max(axis=1)
                used[name] = [data.labels[i] for i in idx]
                break
        else:
            missing.append(name)
    if missing and not allow_missing:
        src = data.meta.get("path", "marker data")
        raise InputError(f"{src}: cannot derive marker(s) {', '.join(missing)} of the 18-marker "
                         f"set (SPEC §6) from labels {data.labels}")
    return MarkerData(list(MARKERS), out, data.rate_hz, data.first_frame, res,
                      data.unlabeled_m, meta={**data.meta, "mapping": used, "missing": missing})


def resample(data: MarkerData, rate_hz: float) -> MarkerData:
    """Linear resampling of every trajectory to ``rate_hz`` (NaN where a neighbour is missing).

    The new rows sit at ``k / rate_hz`` seconds from the start of ``data``; ``first_frame``
    becomes the old start time in frames of the new rate (rounded).
    """
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    T = data.n_frames
    dur = (T - 1) / data.rate_hz
    n = int(math.floor(dur * rate_hz + 1e-9)) + 1
    src = np.arange(n) * data.rate_hz / rate_hz  # fractional source rows
    i0 = np.clip(np.floor(src).astype(int), 0, T - 1)
    i1 = np.clip(i0 + 1, 0, T - 1)
    w = (src - i0)[:, None, None]

    def interp(a):
        if a.ndim == 2:
            return (a[i0] * (1 - w[:, :, 0]) + a[i1] * w[:, :, 0])
        return a[i0] * (1 - w) + a[i1] * w

    xyz = interp(data.xyz_m)
    exact = w[:, 0, 0] == 0  # no contribution from i1: keep it from poisoning with NaN
    xyz[exact] = data.xyz_m[i0[exact]]
    res = None
    if data.residual_m is not None:
        res = interp(data.residual_m)
        res[exact] = data.residual_m[i0[exact]]
    unl = None
    if data.unlabeled_m is not None:
        unl = []
        for tr in data.unlabeled_m:
            u = interp(tr[:, None, :])[:, 0]
            u[exact] = tr[i0[exact]]
            unl.append(u)
    first = int(round(data.first_frame * rate_hz / data.rate_hz))
    return MarkerData(list(data.labels), xyz, rate_hz, first, res, unl, dict(data.meta))


# --------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------
def _all_points(data: MarkerData):
    labels = list(data.labels)
    xyz = data.xyz_m
    res = data.residual_m
    if data.unlabeled_m:
        labels += [f"*{k}" for k in range(len(data.unlabeled_m))]
        xyz = np.concatenate([xyz, np.stack(data.unlabeled_m, axis=1)], axis=1)
        if res is not None:
            extra = np.where(np.isfinite(np.stack(data.unlabeled_m, axis=1)[..., 0]), 0.0, np.nan)
            res = np.concatenate([res, extra], axis=1)
    return labels, xyz, res


def write_markers(path, data: MarkerData) -> None:
    """Write marker data by extension: ``.c3d``, ``.trc`` or ``.csv`` (SPEC §4).

    C3D: labels in ``data`` order then ``*0``, ``*1``, ... for ``unlabeled_m``;
    millimetres; ``POINT:RATE`` = ``rate_hz``; header first frame =
    ``first_frame + 1``; residual in mm (resolution 0.1 mm, clipped to 25.5 mm,
    which is what one C3D residual byte holds at ``POINT:SCALE = -0.1``), -1
    where missing (a sample with unknown residual is stored with residual 0).
    TRC: OpenSim layout, mm, ``Frame#`` = studio frame + 1, missing cells empty,
    no residuals (TRC has no field for them).  CSV: ``frame,t_s`` then
    ``LABEL_x_mm, LABEL_y_mm, LABEL_z_mm, LABEL_res_mm`` per marker, missing
    cells empty.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ext = path.suffix.lower()
    if ext == ".c3d":
        _write_c3d(path, data)
    elif ext == ".trc":
        _write_trc(path, data)
    elif ext == ".csv":
        _write_csv(path, data)
    else:
        raise InputError(f"{path}: unknown marker file type {ext!r} (expected .c3d, .trc or .csv)")


def _write_c3d(path: Path, data: MarkerData) -> None:
    import ezc3d

    labels, xyz, res = _all_points(data)
    T, M = xyz.shape[:2]
    if T > C3D_MAX_FRAMES:
        raise InputError(f"{path}: {T} frames do not fit a C3D file (at most {C3D_MAX_FRAMES}: "
                         "its frame counts are 16-bit); write .trc or .csv, or split the take")
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(data.rate_hz)]
    c["parameters"]["POINT"]["LABELS"]["value"] = labels
    c["parameters"]["POINT"]["DESCRIPTIONS"]["value"] = [""] * M
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c["parameters"]["POINT"]["SCALE"]["value"] = [C3D_POINT_SCALE]
    pts = np.ones((4, M, T))
    pts[:3] = np.transpose(xyz * 1e3, (2, 1, 0))
    c["data"]["points"] = pts
    missing = ~np.all(np.isfinite(xyz), axis=-1)  # (T, M)
    r = np.zeros((T, M)) if res is None else np.nan_to_num(res * 1e3, nan=0.0)
    r = np.clip(r, 0.0, C3D_MAX_RESIDUAL_MM)
    # ezc3d truncates residual / |scale| to an integer: round to the resolution first
    step = abs(C3D_POINT_SCALE)
    r = np.round(r / step) * step + 0.25 * step
    r[missing] = -1.0
    c["data"]["meta_points"] = {"residuals": r.T[None].copy(),
                                "camera_masks": np.zeros((7, M, T), dtype=bool)}
    # header field = studio frame + 1 (ezc3d writes first_frame + 1); it is 16-bit, so the whole
    # number also goes to TRIAL:ACTUAL_START_FIELD / ACTUAL_END_FIELD as Vicon writes them
    c["header"]["points"]["first_frame"] = int(data.first_frame) % 65536
    f1, f2 = int(data.first_frame) + 1, int(data.first_frame) + T
    c.add_parameter("TRIAL", "ACTUAL_START_FIELD", [f1 % 65536, f1 // 65536])
    c.add_parameter("TRIAL", "ACTUAL_END_FIELD", [f2 % 65536, f2 // 65536])
    tmp = path.with_name(path.name + ".tmp.c3d")
    c.write(str(tmp))
    tmp.replace(path)


def _fmt(v: float, digits: int) -> str:
    return "" if not math.isfinite(v) else f"{v:.{digits}f}"


def _write_trc(path: Path, data: MarkerData) -> None:
    labels, xyz, _ = _all_points(data)
    T, M = xyz.shape[:2]
    lines = [f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
             "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
             "OrigDataStartFrame\tOrigNumFrames",
             f"{data.rate_hz:g}\t{data.rate_hz:g}\t{T}\t{M}\tmm\t{data.rate_hz:g}\t"
             f"{data.first_frame + 1}\t{T}",
             "Frame#\tTime\t" + "\t\t\t".join(labels) + "\t\t",
             "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(M)),
             ""]
    mm = xyz * 1e3
    for t in range(T):
        f = data.first_frame + t
        cells = [str(f + 1), f"{f / data.rate_hz:.6f}"]
        cells += [_fmt(v, 4) for v in mm[t].reshape(-1)]
        lines.append("\t".join(cells))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)


def _write_csv(path: Path, data: MarkerData) -> None:
    labels, xyz, res = _all_points(data)
    T, M = xyz.shape[:2]
    header = ["frame", "t_s"]
    for lab in labels:
        header += [f"{lab}_x_mm", f"{lab}_y_mm", f"{lab}_z_mm", f"{lab}_res_mm"]
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for t in range(T):
            f = data.first_frame + t
            row = [str(f), f"{f / data.rate_hz:.9f}"]
            for m in range(M):
                p = xyz[t, m] * 1e3
                row += [_fmt(v, 4) for v in p]
                rv = np.nan if res is None or not np.isfinite(p).all() else res[t, m] * 1e3
                row.append(_fmt(rv, 4))
            w.writerow(row)
    tmp.replace(path)
