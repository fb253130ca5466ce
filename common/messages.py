"""Every message of SPEC §3: encode, decode and validation in one place.

A message travels as two ZeroMQ frames: the topic (UTF-8) and a msgpack map.
Every map carries the common keys

    v      int      schema version, :data:`SCHEMA_VERSION`
    kind   str      one of :data:`KINDS`
    src    str      node id of the publisher
    seq    uint64   per stream, consecutive; a gap means loss
    t_ns   int      capture time, CLOCK_REALTIME nanoseconds

and the kind's own keys, listed in :data:`SCHEMAS`.  Arrays are maps
``{"dtype": "<f4", "shape": [N, 3], "data": <bin, C order>}``.

:func:`decode` is the only way a node should read a payload: it rejects
unknown versions, wrong kinds, missing keys, bad types, bad dtypes and
shapes, inconsistent dimensions, non-finite values where finite ones are
required and oversize payloads by raising :class:`MessageError`, which the
caller counts, logs and drops.  Unknown extra keys are ignored.  ``dots`` (the
live hot path) has a fast path that only accepts what the generic checks accept
and hands everything else to them, so the errors are the same.  Decoded
arrays are read-only views on the payload bytes (no copy).

Dtypes that SPEC §3 leaves open are pinned here (and in docs/messages.md):
``arm`` and ``character`` arrays are ``<f4``.
"""
from __future__ import annotations

import math
import operator
import re
import sys
from dataclasses import dataclass
from typing import Any, Mapping

import msgpack
import numpy as np

SCHEMA_VERSION = 1

#: Hard limits a receiver enforces before and after unpacking.
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
MAX_DOTS = 4096
MAX_MARKERS = 1024
MAX_STR = 256
CAMERA_ID_RE = re.compile(r"^[A-Za-z0-9_-]+$")
FRAME_ENCODINGS = ("gray8", "bgr8", "ycrcb8", "jpeg")
ARM_STATES = ("init", "tracking", "lost")
UINT64_MAX = 2**64 - 1
#: a larger forward seq jump is a restarted publisher, not loss (4.8 h at 60 Hz)
MAX_SEQ_GAP = 1 << 20


class MessageError(ValueError):
    """A payload that breaks the schema.

    Attributes
    ----------
    reason : str
        Short machine-readable cause (``"version"``, ``"kind"``, ``"missing"``,
        ``"type"``, ``"dtype"``, ``"shape"``, ``"finite"``, ``"size"``,
        ``"msgpack"``, ``"value"``).
    field : str or None
        The offending key, when there is one.
    """

    def __init__(self, reason: str, message: str, field: str | None = None):
        self.reason = reason
        self.field = field
        super().__init__(f"{message}" if field is None else f"{field}: {message}")


# --------------------------------------------------------------------------
# field specifications
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class Int:
    lo: int = -(2**63)
    hi: int = 2**63 - 1


@dataclass(frozen=True)
class Float:
    finite: bool = True


@dataclass(frozen=True)
class Str:
    pattern: re.Pattern | None = None
    choices: tuple[str, ...] | None = None


@dataclass(frozen=True)
class StrList:
    max_len: int = MAX_MARKERS
    dim: str | None = None  # shared dimension letter


@dataclass(frozen=True)
class Bytes:
    max_len: int = MAX_PAYLOAD_BYTES


@dataclass(frozen=True)
class Arr:
    """An array field: dtype string and shape with ints or dimension letters."""

    dtype: str
    shape: tuple[int | str, ...]
    finite: bool = True  # NaN allowed when False (missing markers)
    max_rows: int = MAX_MARKERS


_COMMON = {
    "v": Int(0, 2**31),
    "kind": Str(),
    "src": Str(),
    "seq": Int(0, UINT64_MAX),
    "t_ns": Int(0, 2**63 - 1),
}

#: kind -> {key: spec}.  Dimension letters (N, M, K, J) must agree within a message.
SCHEMAS: dict[str, dict[str, Any]] = {
    "dots": {
        "cam": Str(CAMERA_ID_RE),
        "frame": Int(),
        "width": Int(1, 65535),
        "height": Int(1, 65535),
        "dots": Arr("<f4", ("N", 3), max_rows=MAX_DOTS),
        "dropped": Int(0),
        "trigger": Int(-1),
    },
    "frame": {
        "cam": Str(CAMERA_ID_RE),
        "frame": Int(),
        "width": Int(1, 65535),
        "height": Int(1, 65535),
        "encoding": Str(choices=FRAME_ENCODINGS),
        "data": Bytes(),
    },
    "markers": {
        "frame": Int(),
        "labels": StrList(dim="M"),
        "xyz_m": Arr("<f4", ("M", 3), finite=False),
        "residual_m": Arr("<f4", ("M",), finite=False),
        "support": Arr("<u2", ("M",)),
        "unlabeled_m": Arr("<f4", ("K", 3)),
        "latency_ns": Int(),
    },
    "arm": {
        "theta_rad": Arr("<f4", (4,)),
        "theta_dot_rad_s": Arr("<f4", (4,)),
        "joints_m": Arr("<f4", (4, 3)),
        "cov_diag": Arr("<f4", (8,)),
        "state": Str(choices=ARM_STATES),
    },
    "character": {
        "skeleton": Str(choices=("h-anim-loa1",)),
        "joints": StrList(dim="J"),
        "root_m": Arr("<f4", (3,)),
        "rot_wxyz": Arr("<f4", ("J", 4)),
        "markers_m": Arr("<f4", (18, 3), finite=False),
    },
    "status": {
        "role": Str(),
        "state": Str(),
        "rate_hz": Float(),
        "latency_p50_ms": Float(finite=False),  # NaN = no sample yet
        "latency_p99_ms": Float(finite=False),
        "dropped": Int(0),
        "rejected": Int(0),
        "errors": Int(0),
        "version": Str(),
    },
}
KINDS = tuple(SCHEMAS)


def topic(kind: str, ident: str) -> str:
    """Topic of a stream, ``"<kind>/<id>"`` (``dots/cam1``, ``status/recon``)."""
    return f"{kind}/{ident}"


# --------------------------------------------------------------------------
# arrays
# --------------------------------------------------------------------------
def pack_array(a: np.ndarray, dtype: str) -> dict:
    """SPEC array map of ``a`` cast to ``dtype`` (C order)."""
    a = np.ascontiguousarray(a, dtype=np.dtype(dtype))
    return {"dtype": np.dtype(dtype).str, "shape": list(a.shape), "data": a.tobytes()}


def _unpack_array(obj: Any, spec: Arr, key: str, dims: dict[str, int]) -> np.ndarray:
    if not isinstance(obj, Mapping):
        raise MessageError("type", "expected an array map {dtype, shape, data}", key)
    try:
        dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    except KeyError as e:
        raise MessageError("missing", f"array map lacks {e.args[0]!r}", key) from None
    if dtype != spec.dtype:
        raise MessageError("dtype", f"dtype {dtype!r}, expected {spec.dtype!r}", key)
    if (not isinstance(shape, (list, tuple)) or len(shape) != len(spec.shape)
            or not all(type(s) is int and s >= 0 for s in shape)):
        raise MessageError("shape", f"shape {shape!r}, expected {list(spec.shape)}", key)
    for want, got in zip(spec.shape, shape):
        if isinstance(want, int):
            if got != want:
                raise MessageError("shape", f"shape {shape}, expected {list(spec.shape)}", key)
        else:
            if got > spec.max_rows:
                raise MessageError("size", f"{got} rows exceed the limit {spec.max_rows}", key)
            if dims.setdefault(want, got) != got:
                raise MessageError("shape", f"dimension {want}={got} disagrees with "
                                   f"{dims[want]} elsewhere in the message", key)
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError("type", "array data must be msgpack bin", key)
    dt = np.dtype(spec.dtype)
    n = 1
    for s in shape:
        n *= s
    if len(data) != n * dt.itemsize:
        raise MessageError("size", f"{len(data)} data bytes for shape {shape} of {dtype}", key)
    a = np.frombuffer(data, dtype=dt).reshape(shape)
    if spec.finite and a.dtype.kind == "f" and a.size and not np.isfinite(a).all():
        raise MessageError("finite", "non-finite values", key)
    return a


# --------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------
def _check(spec: Any, value: Any, key: str, dims: dict[str, int]) -> Any:
    if isinstance(spec, Int):
        if type(value) is not int:  # bool is not an int here
            raise MessageError("type", f"expected an integer, got {type(value).__name__}", key)
        if not spec.lo <= value <= spec.hi:
            raise MessageError("value", f"{value} outside [{spec.lo}, {spec.hi}]", key)
        return value
    if isinstance(spec, Float):
        if type(value) not in (int, float):
            raise MessageError("type", f"expected a number, got {type(value).__name__}", key)
        value = float(value)
        if spec.finite and not np.isfinite(value):
            raise MessageError("finite", "non-finite value", key)
        return value
    if isinstance(spec, Str):
        if not isinstance(value, str):
            raise MessageError("type", f"expected a string, got {type(value).__name__}", key)
        if len(value) > MAX_STR:
            raise MessageError("size", f"string of {len(value)} characters", key)
        if spec.pattern is not None and not spec.pattern.match(value):
            raise MessageError("value", f"{value!r} does not match {spec.pattern.pattern}", key)
        if spec.choices is not None and value not in spec.choices:
            raise MessageError("value", f"{value!r} not one of {list(spec.choices)}", key)
        return value
    if isinstance(spec, StrList):
        if not isinstance(value, (list, tuple)) or not all(isinstance(s, str) and len(s) <= MAX_STR
                                                           for s in value):
            raise MessageError("type", "expected a list of strings", key)
        if len(value) > spec.max_len:
            raise MessageError("size", f"{len(value)} entries exceed {spec.max_len}", key)
        if spec.dim is not None and dims.setdefault(spec.dim, len(value)) != len(value):
            raise MessageError("shape", f"{len(value)} entries disagree with "
                               f"{spec.dim}={dims[spec.dim]}", key)
        return list(value)
    if isinstance(spec, Bytes):
        if not isinstance(value, (bytes, bytearray, memoryview)):
            raise MessageError("type", "expected msgpack bin", key)
        if len(value) > spec.max_len:
            raise MessageError("size", f"{len(value)} bytes exceed {spec.max_len}", key)
        return value
    if isinstance(spec, Arr):
        return _unpack_array(value, spec, key, dims)
    raise AssertionError(spec)  # internal: unknown spec type


_F4 = np.dtype("<f4")
_LITTLE = sys.byteorder == "little"  # memoryview "f" is native order; the payload's is "<"
_dots_fields = operator.itemgetter(*_COMMON, *SCHEMAS["dots"])
_good_cams: dict[str, bool] = {}  # camera ids already matched against CAMERA_ID_RE


def _valid_dots(msg: dict) -> dict | None:
    """The fast path of :func:`validate` for a ``dots`` map (the live node's hot path).

    Tests only sufficient conditions of the schema: every one it checks is the same as, or
    stricter than, the generic check (exact types, a ``bytes`` buffer, the common shapes), so
    whatever it accepts :func:`validate` accepts with the same result.  Anything else —
    including every invalid message — returns None and goes through the generic path, which
    raises the usual error.  Same output: the map of the schema keys in schema order, the
    ``dots`` array a read-only ``(N, 3)`` ``<f4`` view on the payload.
    """
    try:
        v, _, src, seq, t_ns, cam, frame, width, height, arr, dropped, trigger = _dots_fields(msg)
    except KeyError:
        return None
    if (v != SCHEMA_VERSION or type(v) is not int or type(src) is not str or len(src) > MAX_STR
            or type(seq) is not int or not 0 <= seq <= UINT64_MAX
            or type(t_ns) is not int or not 0 <= t_ns <= 2**63 - 1
            or type(cam) is not str or type(frame) is not int or not -(2**63) <= frame < 2**63
            or type(width) is not int or not 1 <= width <= 65535
            or type(height) is not int or not 1 <= height <= 65535
            or type(dropped) is not int or not 0 <= dropped < 2**63
            or type(trigger) is not int or not -1 <= trigger < 2**63
            or type(arr) is not dict):
        return None
    if cam not in _good_cams:
        if len(cam) > MAX_STR or not CAMERA_ID_RE.match(cam):
            return None
        if len(_good_cams) < 1024:
            _good_cams[cam] = True
    try:
        dtype, shape, data = arr["dtype"], arr["shape"], arr["data"]
    except KeyError:
        return None
    if (dtype != "<f4" or type(dtype) is not str or type(shape) is not list or len(shape) != 2
            or type(data) is not bytes):
        return None
    n, three = shape
    if (type(n) is not int or type(three) is not int or three != 3 or not 0 <= n <= MAX_DOTS
            or len(data) != 12 * n):
        return None
    # the sum in doubles (no float32 value can overflow it) is finite iff every value is (NaN
    # and inf propagate); a non-finite one takes the generic path, which names the error.  A
    # few dots: summed in Python (~2x cheaper than numpy's reduction for these sizes)
    if n:
        total = (sum(memoryview(data).cast("f")) if n <= 32 and _LITTLE
                 else np.add.reduce(np.frombuffer(data, dtype=_F4), dtype=np.float64))
        if not math.isfinite(total):
            return None
    a = np.frombuffer(data, dtype=_F4).reshape(n, 3)
    return {"v": v, "kind": "dots", "src": src, "seq": seq, "t_ns": t_ns, "cam": cam,
            "frame": frame, "width": width, "height": height, "dots": a, "dropped": dropped,
            "trigger": trigger}


def validate(msg: Any, expect_kind: str | tuple[str, ...] | None = None) -> dict:
    """Check an unpacked map against its schema; return it with arrays decoded.

    Raises
    ------
    MessageError
        Naming the first key at fault.
    """
    if not isinstance(msg, Mapping):
        raise MessageError("type", f"message is a {type(msg).__name__}, not a map")
    if "v" not in msg:
        raise MessageError("missing", "no schema version", "v")
    if msg["v"] != SCHEMA_VERSION or type(msg["v"]) is not int:
        raise MessageError("version", f"schema version {msg['v']!r}, this node reads "
                           f"{SCHEMA_VERSION}", "v")
    kind = msg.get("kind")
    if kind == "dots" and type(msg) is dict and (expect_kind is None or expect_kind == "dots"
                                                 or (type(expect_kind) is tuple
                                                     and "dots" in expect_kind)):
        out = _valid_dots(msg)
        if out is not None:
            return out
    if not isinstance(kind, str) or kind not in SCHEMAS:
        raise MessageError("kind", f"unknown kind {str(kind)[:80]!r}", "kind")
    if expect_kind is not None:
        allowed = (expect_kind,) if isinstance(expect_kind, str) else expect_kind
        if kind not in allowed:
            raise MessageError("kind", f"kind {kind!r} where {list(allowed)} expected", "kind")
    out: dict[str, Any] = {}
    dims: dict[str, int] = {}
    for schema in (_COMMON, SCHEMAS[kind]):
        for key, spec in schema.items():
            if key not in msg:
                raise MessageError("missing", f"required key of a {kind!r} message", key)
            out[key] = _check(spec, msg[key], key, dims)
    return out


# --------------------------------------------------------------------------
# wire format
# --------------------------------------------------------------------------
def build(kind: str, src: str, seq: int, t_ns: int, **fields: Any) -> dict:
    """The map of a message, arrays packed, ready for :func:`encode_map`.

    Numpy arrays among ``fields`` are packed with the dtype of the schema.
    """
    schema = SCHEMAS[kind]
    msg: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": kind, "src": src,
                           "seq": int(seq), "t_ns": int(t_ns)}
    for key, value in fields.items():
        spec = schema.get(key)
        if isinstance(spec, Arr):
            value = pack_array(value, spec.dtype)
        elif isinstance(value, np.generic):
            value = value.item()
        msg[key] = value
    return msg


def encode(kind: str, src: str, seq: int, t_ns: int, *, check: bool = True,
           **fields: Any) -> bytes:
    """msgpack payload of a message; validated first unless ``check=False``.

    Raises
    ------
    MessageError
        When the fields break the schema (a bug in the sender).
    """
    msg = build(kind, src, seq, t_ns, **fields)
    if check:
        validate(msg, kind)
    return msgpack.packb(msg, use_bin_type=True)


def encode_map(msg: Mapping) -> bytes:
    """msgpack payload of an already built map."""
    return msgpack.packb(msg, use_bin_type=True)


def unpack(payload: bytes) -> Any:
    """msgpack map of a payload, with size limits; raises MessageError."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise MessageError("type", f"payload is {type(payload).__name__}, not bytes")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError("size", f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True,
                               max_bin_len=MAX_PAYLOAD_BYTES, max_str_len=1 << 20,
                               max_array_len=1 << 16, max_map_len=1 << 10)
    except Exception as e:  # msgpack raises several unrelated exception types
        raise MessageError("msgpack", f"not a msgpack map: {type(e).__name__}: {e}") from None


def decode(payload: bytes, expect_kind: str | tuple[str, ...] | None = None) -> dict:
    """Validated message of a payload; raises :class:`MessageError`."""
    return validate(unpack(payload), expect_kind)


def check_topic(topic_str: str, msg: Mapping) -> None:
    """The topic must be ``<kind>/<...>`` of the message's kind."""
    kind = topic_str.split("/", 1)[0]
    if kind != msg["kind"]:
        raise MessageError("kind", f"topic {topic_str!r} carries a {msg['kind']!r} message", "kind")


class Counters:
    """Running counts of what a receiver accepted, rejected and lost.

    ``lost`` counts gaps in ``seq`` per stream (src, kind); a jump larger than
    :data:`MAX_SEQ_GAP` is a restarted stream (``restarts``), not loss.
    """

    def __init__(self) -> None:
        self.accepted = 0
        self.rejected = 0
        self.lost = 0
        self.restarts = 0
        self.last_error: str = ""
        self._seq: dict[tuple[str, str], int] = {}

    def reject(self, err: Exception) -> None:
        self.rejected += 1
        self.last_error = str(err)

    def accept(self, msg: Mapping) -> int:
        """Count an accepted message; returns how many were lost before it."""
        self.accepted += 1
        key = (msg["src"], msg["kind"] if "cam" not in msg else msg["cam"])
        last = self._seq.get(key)
        self._seq[key] = msg["seq"]
        gap = 0 if last is None or msg["seq"] <= last else msg["seq"] - last - 1
        if gap > MAX_SEQ_GAP:  # not loss: a publisher that restarted its seq far ahead
            self.restarts += 1
            gap = 0
        self.lost += gap
        return gap
