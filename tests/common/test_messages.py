"""common.messages: every kind round-trips; every kind of rejection is a MessageError."""
from __future__ import annotations

import msgpack
import numpy as np
import pytest

from common import messages as M
from common.messages import MessageError, build, decode, encode, encode_map

T_NS = 1_700_000_000_000_000_000


def valid_fields(kind: str) -> dict:
    """Fields of a valid message of each kind (arrays as numpy)."""
    rng = np.random.default_rng(0)
    if kind == "dots":
        return dict(cam="cam1", frame=12, width=640, height=480,
                    dots=rng.uniform(0, 400, (7, 3)).astype("f4"), dropped=0, trigger=-1)
    if kind == "frame":
        return dict(cam="cam1", frame=3, width=4, height=2, encoding="gray8", data=bytes(range(8)))
    if kind == "markers":
        xyz = rng.normal(size=(18, 3)).astype("f4")
        xyz[3] = np.nan
        res = np.full(18, 0.002, "f4")
        res[3] = np.nan
        return dict(frame=5, labels=["FHEAD", "LHEAD", "RHEAD", "NECK", "LSHO", "RSHO", "LELB",
                                     "RELB", "LWRI", "RWRI", "LHIP", "RHIP", "LKNE", "RKNE",
                                     "LANK", "RANK", "LTOE", "RTOE"],
                    xyz_m=xyz, residual_m=res, support=np.arange(18, dtype="u2"),
                    unlabeled_m=np.zeros((2, 3), "f4"), latency_ns=12_000_000)
    if kind == "arm":
        return dict(theta_rad=np.array([0.1, 0.2, 0.3, 0.4]), theta_dot_rad_s=np.zeros(4),
                    joints_m=np.arange(12.0).reshape(4, 3), cov_diag=np.ones(8), state="tracking")
    if kind == "character":
        j = ["HumanoidRoot", "sacroiliac", "l_hip"]
        return dict(skeleton="h-anim-loa1", joints=j, root_m=np.zeros(3),
                    rot_wxyz=np.tile([1.0, 0, 0, 0], (3, 1)), markers_m=np.full((18, 3), np.nan))
    if kind == "status":
        return dict(role="capture", state="running", rate_hz=59.9, latency_p50_ms=float("nan"),
                    latency_p99_ms=3.0, dropped=0, rejected=2, errors=0, version="0.1.0")
    raise KeyError(kind)


def valid_map(kind: str) -> dict:
    return build(kind, "node1", 7, T_NS, **valid_fields(kind))


def reason_of(payload_or_map, expect_kind=None) -> str:
    payload = payload_or_map if isinstance(payload_or_map, bytes) else encode_map(payload_or_map)
    with pytest.raises(MessageError) as ei:
        decode(payload, expect_kind)
    return ei.value.reason


@pytest.mark.parametrize("kind", M.KINDS)
def test_every_kind_round_trips(kind):
    f = valid_fields(kind)
    payload = encode(kind, "node1", 7, T_NS, **f)
    msg = decode(payload, kind)
    assert (msg["v"], msg["kind"], msg["src"], msg["seq"], msg["t_ns"]) == (1, kind, "node1", 7, T_NS)
    for key, value in f.items():
        spec = M.SCHEMAS[kind][key]
        if isinstance(spec, M.Arr):
            a = msg[key]
            assert a.dtype == np.dtype(spec.dtype)
            assert not a.flags.writeable  # a read-only view on the payload
            np.testing.assert_array_equal(a, np.asarray(value, dtype=spec.dtype))
        elif isinstance(value, float) and value != value:
            assert msg[key] != msg[key]
        else:
            assert msg[key] == value


def test_every_kind_is_covered():
    assert set(M.KINDS) == {"dots", "frame", "markers", "arm", "character", "status"}


def test_empty_dots_is_valid():
    f = valid_fields("dots")
    f["dots"] = np.zeros((0, 3), "f4")
    assert decode(encode("dots", "c", 0, 0, **f))["dots"].shape == (0, 3)


def test_unknown_extra_keys_are_ignored():
    m = valid_map("dots")
    m["future_key"] = {"anything": [1, 2, 3]}
    out = decode(encode_map(m), "dots")
    assert "future_key" not in out and out["cam"] == "cam1"


def test_arm_and_character_arrays_are_f4():
    assert valid_map("arm")["theta_rad"]["dtype"] == "<f4"
    assert valid_map("character")["rot_wxyz"]["dtype"] == "<f4"


@pytest.mark.parametrize("v", [0, 2, 99, "1", 1.0, True, None])
def test_rejects_unknown_version(v):
    m = valid_map("dots")
    m["v"] = v
    assert reason_of(m) == "version"


def test_rejects_missing_version():
    m = valid_map("dots")
    del m["v"]
    assert reason_of(m) == "missing"


def test_rejects_unknown_and_unexpected_kind():
    m = valid_map("dots")
    m["kind"] = "blobs"
    assert reason_of(m) == "kind"
    for unhashable in ({"a": 1}, [1], None, 3):
        m["kind"] = unhashable
        assert reason_of(m) == "kind"
    assert reason_of(valid_map("dots"), "markers") == "kind"
    assert reason_of(valid_map("dots"), ("markers", "arm")) == "kind"
    assert decode(encode_map(valid_map("dots")), ("markers", "dots"))["kind"] == "dots"


@pytest.mark.parametrize("kind", M.KINDS)
def test_rejects_each_missing_key(kind):
    for key in list(M.SCHEMAS[kind]) + ["src", "seq", "t_ns"]:
        m = valid_map(kind)
        del m[key]
        with pytest.raises(MessageError) as ei:
            decode(encode_map(m))
        assert ei.value.reason == "missing" and ei.value.field == key
        assert key in str(ei.value)


@pytest.mark.parametrize("kind,key,value", [
    ("dots", "frame", "12"), ("dots", "frame", 1.5), ("dots", "frame", True),
    ("dots", "cam", 3), ("dots", "dots", [[1, 2, 3]]), ("dots", "seq", -1 + 0.5),
    ("frame", "data", "text"), ("markers", "labels", "FHEAD"), ("markers", "labels", [1, 2]),
    ("status", "rate_hz", "fast"), ("status", "rate_hz", None), ("arm", "state", 1),
    ("character", "joints", None), ("dots", "src", b"bytes"),
])
def test_rejects_wrong_types(kind, key, value):
    m = valid_map(kind)
    m[key] = value
    assert reason_of(m) == "type"


@pytest.mark.parametrize("kind,key,value", [
    ("dots", "seq", -1), ("dots", "t_ns", 2**63), ("dots", "width", 0), ("dots", "dropped", -3),
    ("dots", "trigger", -2), ("dots", "cam", "cam/1"), ("frame", "encoding", "png"),
    ("arm", "state", "asleep"), ("character", "skeleton", "mixamo"),
])
def test_rejects_values_out_of_range(kind, key, value):
    m = valid_map(kind)
    m[key] = value
    assert reason_of(m) == "value"


def test_rejects_non_map_messages():
    for obj in ([1, 2, 3], 5, "dots", None):
        assert reason_of(msgpack.packb(obj)) == "type"


@pytest.mark.parametrize("dtype", ["<f8", ">f4", "<i4", "float32", "<u2"])
def test_rejects_wrong_dtype(dtype):
    m = valid_map("dots")
    m["dots"]["dtype"] = dtype
    assert reason_of(m) == "dtype"


@pytest.mark.parametrize("shape", [[7], [7, 2], [7, 3, 1], [-1, 3], [7.0, 3], "7x3", None,
                                   [True, 3]])
def test_rejects_wrong_shape(shape):
    m = valid_map("dots")
    m["dots"]["shape"] = shape
    assert reason_of(m) == "shape"


def test_rejects_array_map_without_data_or_bad_data():
    m = valid_map("dots")
    del m["dots"]["data"]
    assert reason_of(m) == "missing"
    m = valid_map("dots")
    m["dots"]["data"] = "not bytes"
    assert reason_of(m) == "type"
    m = valid_map("dots")
    m["dots"]["data"] = m["dots"]["data"][:-1]
    assert reason_of(m) == "size"


def test_rejects_inconsistent_dimensions():
    m = valid_map("markers")
    m["labels"] = m["labels"][:17]
    assert reason_of(m) == "shape"
    m = valid_map("markers")
    m["residual_m"] = M.pack_array(np.zeros(17), "<f4")
    assert reason_of(m) == "shape"
    m = valid_map("character")
    m["rot_wxyz"] = M.pack_array(np.zeros((4, 4)), "<f4")
    assert reason_of(m) == "shape"


def test_rejects_non_finite_where_finite_required():
    for kind, key in [("dots", "dots"), ("arm", "theta_rad"), ("markers", "unlabeled_m"),
                      ("character", "root_m")]:
        for bad in (np.nan, np.inf, -np.inf):
            f = valid_fields(kind)
            a = np.array(f[key], dtype="f4")
            a.reshape(-1)[0] = bad
            m = build(kind, "n", 0, 0, **{**f, key: a})
            assert reason_of(m) == "finite", (kind, key, bad)
    m = valid_map("status")
    m["rate_hz"] = float("inf")
    assert reason_of(m) == "finite"


def test_nan_allowed_where_missing_is_meaningful():
    out = decode(encode_map(valid_map("markers")))
    assert np.isnan(out["xyz_m"][3]).all()
    assert np.isnan(decode(encode_map(valid_map("character")))["markers_m"]).all()


def test_rejects_oversize(monkeypatch):
    f = valid_fields("dots")
    f["dots"] = np.zeros((M.MAX_DOTS + 1, 3), "f4")
    assert reason_of(build("dots", "c", 0, 0, **f)) == "size"
    m = valid_map("dots")
    m["dots"]["shape"] = [10**9, 3]  # a huge shape with little data
    assert reason_of(m) == "size"
    m = valid_map("status")
    m["role"] = "r" * (M.MAX_STR + 1)
    assert reason_of(m) == "size"
    payload = encode_map(valid_map("dots"))
    monkeypatch.setattr(M, "MAX_PAYLOAD_BYTES", len(payload) - 1)
    assert reason_of(payload) == "size"


def test_rejects_garbage_and_truncated_msgpack():
    payload = encode_map(valid_map("markers"))
    for cut in (1, len(payload) // 2, len(payload) - 1):
        assert reason_of(payload[:cut]) == "msgpack"
    assert reason_of(b"") == "msgpack"
    assert reason_of(payload + b"\x00") == "msgpack"  # trailing bytes
    with pytest.raises(MessageError):
        decode("a str is not a payload")


def test_encode_refuses_invalid_fields_unless_unchecked():
    f = valid_fields("dots")
    f["width"] = -1
    with pytest.raises(MessageError):
        encode("dots", "c", 0, 0, **f)
    raw = encode("dots", "c", 0, 0, check=False, **f)
    assert reason_of(raw) == "value"


def test_topic_and_check_topic():
    assert M.topic("dots", "cam1") == "dots/cam1"
    msg = decode(encode_map(valid_map("dots")))
    M.check_topic("dots/cam1", msg)
    with pytest.raises(MessageError):
        M.check_topic("markers/lab", msg)


def test_counters_count_gaps_per_stream():
    c = M.Counters()
    for seq in (0, 1, 2, 5, 6):
        c.accept(decode(encode("dots", "cap", seq, 0, **valid_fields("dots"))))
    c.accept(decode(encode("status", "cap", 0, 0, **valid_fields("status"))))  # another stream
    c.reject(MessageError("kind", "x"))
    assert (c.accepted, c.lost, c.rejected) == (6, 2, 1)


def test_counters_take_a_huge_seq_jump_as_a_restart_not_loss():
    c = M.Counters()
    for seq in (0, 1, M.MAX_SEQ_GAP + 10, M.MAX_SEQ_GAP + 12):
        c.accept(decode(encode("dots", "cap", seq, 0, **valid_fields("dots"))))
    assert (c.lost, c.restarts) == (1, 1)


def test_docs_list_every_kind_and_field():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[2] / "docs" / "messages.md").read_text()
    for kind, schema in M.SCHEMAS.items():
        assert f"### `{kind}`" in doc, kind
        section = doc.split(f"### `{kind}`", 1)[1].split("\n### ", 1)[0]
        for key, spec in schema.items():
            assert f"| `{key}` |" in section, (kind, key)
            if isinstance(spec, M.Arr):
                row = next(ln for ln in section.splitlines() if ln.startswith(f"| `{key}` |"))
                assert f"`{spec.dtype}`" in row, (kind, key)


def _outcome(payload, expect_kind):
    """What decode gives: ('ok', map) or ('error', reason, field, text)."""
    try:
        return ("ok", decode(payload, expect_kind))
    except MessageError as e:
        return ("error", e.reason, e.field, str(e))


def _same_outcome(a, b):
    if a[0] != b[0] or a[0] == "error":
        return a == b
    x, y = a[1], b[1]
    if list(x) != list(y):
        return False
    for k in x:
        if isinstance(x[k], np.ndarray):
            if not (isinstance(y[k], np.ndarray) and x[k].dtype == y[k].dtype
                    and x[k].shape == y[k].shape and x[k].flags.writeable == y[k].flags.writeable
                    and np.array_equal(x[k], y[k], equal_nan=True)):
                return False
        elif type(x[k]) is not type(y[k]) or x[k] != y[k]:
            return False
    return True


def _dots_variants(rng):
    """Valid and broken dots maps: every field with wrong types and edge values, arrays
    with bad values at random places, odd shapes and buffers."""
    def base(n=7, scale=400.0):
        f = valid_fields("dots")
        f["dots"] = rng.uniform(0, scale, (n, 3)).astype("f4")
        return build("dots", "capture-cam1", 7, T_NS, **f)

    yield base()
    for n in (0, 1, 32, 33, 200, M.MAX_DOTS, M.MAX_DOTS + 1):
        yield base(n)
    yield base(40, 3e38)  # float32 sum overflows: still valid
    yield base(8, 3e38)
    for key, values in {
            "v": [0, 2, "1", 1.0, True, None], "kind": ["dot", None, 3],
            "src": ["", "s" * M.MAX_STR, "s" * (M.MAX_STR + 1), 3, b"x", None],
            "seq": [-1, 0, M.UINT64_MAX, -(2**63), 1.0, True, "1"],
            "t_ns": [-1, 0, 2**63 - 1, 2**63, 1.5, False],
            "cam": ["cam2", "a-b_C9", "", "cam 1", "cam/1", "cam1\n", "c" * (M.MAX_STR + 1),
                    "é", 1, None],
            "frame": [-(2**63), 2**63 - 1, 2**63, M.UINT64_MAX, 0.0, True],
            "width": [0, 1, 65535, 65536, -3, 640.0], "height": [0, 65535, 65536, "480"],
            "dropped": [-1, 0, 2**63 - 1, 2**63, None], "trigger": [-2, -1, 0, 2**63, 1.0],
            "dots": [None, [], {}, b"x", 3]}.items():
        for value in values:
            m = base()
            m[key] = value
            yield m
            m = base()
            del m[key]
            yield m
    for akey, values in {"dtype": ["<f8", ">f4", "f4", "float32", 4, None, b"<f4"],
                         "shape": [[7], [7, 3, 1], [7, 2], [7, 4], [-7, 3], [7.0, 3], [7, 3.0],
                                   [True, 3], (7, 3), "7,3", None, [10**9, 3], [6, 3], [8, 3]],
                         "data": [None, "x" * 84, bytearray(84), b"\0" * 83, b"\0" * 85]}.items():
        for value in values:
            m = base()
            m["dots"] = dict(m["dots"])
            m["dots"][akey] = value
            yield m
            m = base()
            m["dots"] = dict(m["dots"])
            del m["dots"][akey]
            yield m
    for n in (1, 7, 32, 33, 300):
        for bad in (np.nan, np.inf, -np.inf):
            m = base(n)
            a = np.frombuffer(m["dots"]["data"], "<f4").copy()
            a[rng.integers(0, a.size)] = bad
            m["dots"]["data"] = a.tobytes()
            yield m
    m = base()
    m["future_key"] = [1, 2]
    yield m


@pytest.mark.parametrize("expect_kind", [None, "dots", ("markers", "dots"), ("markers",),
                                         "markers", ["dots"]])
def test_dots_fast_path_gives_what_the_generic_path_gives(monkeypatch, expect_kind):
    """The validated fast path for ``dots`` (live hot path) against the generic validation:
    the same map (same arrays, read-only) or the same error, for valid and broken messages."""
    rng = np.random.default_rng(3)
    payloads = [encode_map(m) for m in _dots_variants(rng)]
    real = M._valid_dots
    taken = []

    def counting(msg):
        out = real(msg)
        taken.append(out is not None)
        return out

    monkeypatch.setattr(M, "_valid_dots", counting)
    fast = [_outcome(p, expect_kind) for p in payloads]
    monkeypatch.setattr(M, "_valid_dots", lambda msg: None)  # generic path only
    generic = [_outcome(p, expect_kind) for p in payloads]
    bad = [i for i, (a, b) in enumerate(zip(fast, generic)) if not _same_outcome(a, b)]
    assert not bad, [(fast[i], generic[i]) for i in bad[:3]]
    n_ok = sum(o[0] == "ok" for o in generic)
    assert n_ok >= (20 if expect_kind in (None, "dots", ("markers", "dots"), ["dots"]) else 0)
    assert sum(o[0] == "error" for o in generic) >= 40
    if expect_kind in (None, "dots", ("markers", "dots")):
        # the fast path answered for nearly every valid one (not the float32-overflow ones)
        assert sum(taken) >= n_ok - 2


def test_dots_fast_path_on_random_mutations(monkeypatch):
    """Random byte flips of valid dots payloads: fast and generic paths agree."""
    rng = np.random.default_rng(11)
    payloads = []
    for i in range(3000):
        f = valid_fields("dots")
        f["dots"] = rng.uniform(-1e3, 1e3, (int(rng.integers(0, 40)), 3)).astype("f4")
        b = bytearray(encode("dots", "capture-cam1", i, T_NS + i, **f))
        for _ in range(int(rng.integers(0, 3))):
            b[int(rng.integers(0, len(b)))] ^= int(rng.integers(1, 256))
        payloads.append(bytes(b))
    fast = [_outcome(p, "dots") for p in payloads]
    monkeypatch.setattr(M, "_valid_dots", lambda msg: None)
    generic = [_outcome(p, "dots") for p in payloads]
    assert all(_same_outcome(a, b) for a, b in zip(fast, generic))
    assert 500 < sum(o[0] == "ok" for o in generic) < 2900
