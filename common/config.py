"""The studio configuration (SPEC §4): one TOML file per deployment.

Loaded once at start-up into frozen dataclasses and passed down; nothing
reads the file deep inside a node.  Every section is a dataclass whose fields
(name, type, default) *are* the schema: an unknown key, a missing required
key or a wrong type is an :class:`~common.errors.InputError` naming the file,
the key and what was expected.  To add a setting, add a field with a default
to its section here.

Example (``deploy/studio.example.toml`` is the commented version)::

    [studio]
    name = "lab"
    rate_hz = 60

    [[camera]]
    id = "cam1"
    source = "v4l2:/dev/video0"
    publish = "tcp://127.0.0.1:5551"
"""
from __future__ import annotations

import dataclasses
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import InputError
from .tomlio import load_toml

CAMERA_ID_RE = re.compile(r"^[A-Za-z0-9_-]+$")
ENDPOINT_RE = re.compile(r"^(tcp://[^\s:]+:\d+|ipc://\S+|inproc://\S+)$")


@dataclass(frozen=True)
class StudioSection:
    name: str = "studio"
    rate_hz: float = 60.0
    #: where `lumocap record` keeps sessions by default
    sessions_dir: str = "sessions"
    #: where `lumocap record` publishes its status/recorder heartbeat
    recorder_publish: str = "tcp://127.0.0.1:5590"


@dataclass(frozen=True)
class CameraSection:
    id: str
    source: str
    publish: str
    #: bind address when it differs from `publish` (e.g. "tcp://*:5551" on a capture PC)
    bind: str = ""
    width: int = 640
    height: int = 480
    fps: float = 60.0
    pixel_format: str = "GREY"
    exposure: float = -1.0  # -1: leave the driver's setting
    gain: float = -1.0
    threshold: float = 0.0  # DN above background; 0: automatic from background statistics
    estimator: str = "gauss"
    mask: str = ""
    max_dots: int = 256
    frames: str = "off"  # off | gray8 | ycrcb8 | jpeg
    frame_decimate: int = 1
    time_offset_s: float = 0.0  # simulated sources only: unsynchronized webcams


@dataclass(frozen=True)
class TriggerSection:
    vendor_id: int = 0
    product_id: int = 0
    enabled: bool = False


@dataclass(frozen=True)
class ReconstructSection:
    publish: str = "tcp://127.0.0.1:5560"
    bind: str = ""
    calibration: str = ""
    sync: str = "auto"  # trigger | timestamp | auto
    wait_ms: float = 30.0
    tolerance_ms: float = 4.0
    segment_near_px: float = 1.5
    segment_near_fast_px: float = 6.0
    segment_second_px: float = 2.0
    segment_second_fast_px: float = 6.0
    match_error_m: float = 0.007
    start_pose: str = "auto"  # auto | standing | t-pose
    # reconstruction details (docs/reconstruction.md)
    accept_error_m: float = 0.003
    ambiguity_m: float = 0.010
    attach_m: float = 0.0035
    min_overlap_frames: int = 3
    match_window: int = 30
    refine: bool = True
    predict_m: float = 0.02
    outlier_px: float = 0.6
    jump_m: float = 0.04
    triple_views: bool = True
    segment_accel: bool = True
    segment_slow: bool = True
    interpolate: str = "auto"  # auto | on | off: 2-D tracks to studio time (unsynchronized)
    pair_accept_m: float = 0.0012  # two lone segments: mean two-ray error below this
    max_backlog: int = 30  # live: frames ready at once beyond this many newest are skipped (0.5 s)


@dataclass(frozen=True)
class TrackerSection:
    publish: str = "tcp://127.0.0.1:5570"
    bind: str = ""
    control: str = "tcp://127.0.0.1:5571"
    camera: str = ""
    arm: str = ""
    calibration: str = ""
    rate_hz: float = 30.0
    id: str = "arm"
    #: frames of the empty scene (a track-arm source); empty: learn from the first frames
    background: str = ""


@dataclass(frozen=True)
class SynthSection:
    publish: str = "tcp://127.0.0.1:5580"
    bind: str = ""
    command: str = "tcp://127.0.0.1:5581"
    models: list[str] = field(default_factory=list)
    id: str = "char"


@dataclass(frozen=True)
class StudioConfig:
    studio: StudioSection
    cameras: tuple[CameraSection, ...]
    trigger: TriggerSection = TriggerSection()
    reconstruct: ReconstructSection = ReconstructSection()
    tracker: TrackerSection = TrackerSection()
    synth: SynthSection = SynthSection()
    path: str = ""

    def camera(self, cam_id: str) -> CameraSection:
        for c in self.cameras:
            if c.id == cam_id:
                return c
        raise InputError(f"{self.path or 'studio config'}: no [[camera]] with id {cam_id!r} "
                         f"(have {[c.id for c in self.cameras]})")

    def endpoints(self) -> dict[str, str]:
        """Every publishing endpoint of the studio: node id → connect address."""
        out = {f"capture-{c.id}": c.publish for c in self.cameras}
        out["reconstruct"] = self.reconstruct.publish
        out["tracker"] = self.tracker.publish
        out["synth"] = self.synth.publish
        return out

    def to_dict(self) -> dict:
        """Plain-data form, as stored in a session's ``[studio]`` table."""
        d = {"studio": dataclasses.asdict(self.studio),
             "camera": [dataclasses.asdict(c) for c in self.cameras]}
        for name in ("trigger", "reconstruct", "tracker", "synth"):
            d[name] = dataclasses.asdict(getattr(self, name))
        return d


_SECTIONS = {"studio": StudioSection, "trigger": TriggerSection,
             "reconstruct": ReconstructSection, "tracker": TrackerSection, "synth": SynthSection}


def _type_ok(value: Any, tp: Any) -> bool:
    origin = typing.get_origin(tp)
    if origin is list:
        (inner,) = typing.get_args(tp)
        return isinstance(value, list) and all(_type_ok(v, inner) for v in value)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, tp)


def _section(cls, table: Any, where: str):
    if not isinstance(table, dict):
        raise InputError(f"{where}: expected a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in table:
        if key not in fields:
            raise InputError(f"{where}: unknown key {key!r} (known: {sorted(fields)})")
    kw = {}
    for name, f in fields.items():
        if name not in table:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise InputError(f"{where}: missing required key {name!r}")
            continue
        value, tp = table[name], hints[name]
        if not _type_ok(value, tp):
            tname = getattr(tp, "__name__", str(tp))
            raise InputError(f"{where}: key {name!r} must be {tname}, got {value!r}")
        kw[name] = float(value) if tp is float else value
    return cls(**kw)


def _check_endpoint(value: str, where: str, key: str) -> None:
    if value and not ENDPOINT_RE.match(value):
        raise InputError(f"{where}: key {key!r} = {value!r} is not a ZeroMQ endpoint "
                         "(tcp://HOST:PORT or ipc://PATH)")


def config_from_dict(doc: dict, source: str = "studio config") -> StudioConfig:
    """Validated :class:`StudioConfig` of a parsed TOML document."""
    known = set(_SECTIONS) | {"camera"}
    for key in doc:
        if key not in known:
            raise InputError(f"{source}: unknown section {key!r} (known: {sorted(known)})")
    studio = _section(StudioSection, doc.get("studio", {}), f"{source}: [studio]")
    if studio.rate_hz <= 0:
        raise InputError(f"{source}: [studio] rate_hz must be positive")
    _check_endpoint(studio.recorder_publish, f"{source}: [studio]", "recorder_publish")
    cams_raw = doc.get("camera", [])
    if not isinstance(cams_raw, list):
        raise InputError(f"{source}: 'camera' must be an array of tables ([[camera]])")
    cams = []
    for i, t in enumerate(cams_raw):
        where = f"{source}: [[camera]] #{i + 1}"
        c = _section(CameraSection, t, where)
        if not CAMERA_ID_RE.match(c.id):
            raise InputError(f"{where}: id {c.id!r} must match [A-Za-z0-9_-]+")
        _check_endpoint(c.publish, where, "publish")
        _check_endpoint(c.bind, where, "bind")
        if c.frames not in ("off", "gray8", "ycrcb8", "jpeg"):
            raise InputError(f"{where}: frames = {c.frames!r}, expected off|gray8|ycrcb8|jpeg")
        if c.width <= 0 or c.height <= 0 or c.fps <= 0 or c.frame_decimate < 1 or c.max_dots < 1:
            raise InputError(f"{where}: width, height, fps, frame_decimate and max_dots "
                             "must be positive")
        cams.append(c)
    ids = [c.id for c in cams]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise InputError(f"{source}: camera id(s) {dup} used by more than one [[camera]]")
    pubs = [c.publish for c in cams]
    dup = sorted({p for p in pubs if pubs.count(p) > 1})
    if dup:
        raise InputError(f"{source}: endpoint(s) {dup} used by more than one [[camera]]")
    kw = {}
    for name in ("trigger", "reconstruct", "tracker", "synth"):
        if name in doc:
            kw[name] = _section(_SECTIONS[name], doc[name], f"{source}: [{name}]")
    for name in ("reconstruct", "tracker", "synth"):
        sec = kw.get(name)
        if sec is not None:
            for key in ("publish", "bind"):
                _check_endpoint(getattr(sec, key), f"{source}: [{name}]", key)
    if "reconstruct" in kw and kw["reconstruct"].sync not in ("trigger", "timestamp", "auto"):
        raise InputError(f"{source}: [reconstruct] sync must be trigger|timestamp|auto")
    return StudioConfig(studio, tuple(cams), path=source, **kw)


def load_config(path: str | Path) -> StudioConfig:
    """Read and validate a studio TOML file."""
    return config_from_dict(load_toml(path, "studio config"), str(path))
