"""Fuzz: >= 10,000 random and mutated payloads over a real socket to a running recorder.

Every payload goes to a ``lumocap record`` process through a real TCP PUB
socket.  Valid messages of every kind are mutated (bytes flipped, truncated,
keys dropped, values of the wrong type, huge shapes, NaN/inf, wrong
dtype/version/kind), mixed with random msgpack objects, random bytes and
malformed ZeroMQ messages (wrong frame count, non-UTF-8 topics).  The oracle
is SPEC §3 as implemented by :func:`common.messages.decode` plus the
recorder's topic rule; mutations that must break the schema are also checked
to be rejected by the oracle itself.  At the end the recorder's status stream
must count every bad payload as rejected and every good one as accepted,
valid messages sent after the storm must still be recorded, and the session
must hold exactly the good payloads in order.
"""
from __future__ import annotations

import signal
import time

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.commands import wait_for_subscribers
from common.config import load_config
from common.messages import KINDS, SCHEMAS, MessageError, build, decode, encode_map
from common.recorder import check_record_topic
from common.sessions import SessionReader
from common.transport import Publisher, Subscriber

N_PAYLOADS = 10_000
TOPICS = {"dots": "dots/cam1", "frame": "frame/cam1", "markers": "markers/test", "arm": "arm/arm",
          "character": "character/char", "status": "status/fuzzer"}
MARKERS = ["FHEAD", "LHEAD", "RHEAD", "NECK", "LSHO", "RSHO", "LELB", "RELB", "LWRI", "RWRI",
           "LHIP", "RHIP", "LKNE", "RKNE", "LANK", "RANK", "LTOE", "RTOE"]


def fields(kind: str, n: int, rng: np.random.Generator) -> dict:
    if kind == "dots":
        return dict(cam="cam1", frame=int(rng.integers(0, 10**6)), width=640, height=480,
                    dots=rng.uniform(0, 480, (n, 3)), dropped=int(rng.integers(0, 3)), trigger=-1)
    if kind == "frame":
        return dict(cam="cam1", frame=1, width=8, height=2, encoding="gray8",
                    data=rng.bytes(16))
    if kind == "markers":
        m = min(n, 18)
        xyz = rng.normal(size=(m, 3))
        if m:
            xyz[rng.integers(0, m)] = np.nan
        return dict(frame=n, labels=MARKERS[:m], xyz_m=xyz, residual_m=np.abs(rng.normal(size=m)),
                    support=rng.integers(0, 16, m), unlabeled_m=rng.normal(size=(n % 4, 3)),
                    latency_ns=int(rng.integers(0, 10**8)))
    if kind == "arm":
        return dict(theta_rad=rng.normal(size=4), theta_dot_rad_s=rng.normal(size=4),
                    joints_m=rng.normal(size=(4, 3)), cov_diag=np.abs(rng.normal(size=8)),
                    state="tracking")
    if kind == "character":
        j = ["HumanoidRoot", "sacroiliac", "l_hip", "l_knee"][: 1 + n % 4]
        return dict(skeleton="h-anim-loa1", joints=j, root_m=rng.normal(size=3),
                    rot_wxyz=rng.normal(size=(len(j), 4)), markers_m=rng.normal(size=(18, 3)))
    return dict(role="fuzz", state="running", rate_hz=float(rng.uniform(0, 100)),
                latency_p50_ms=1.0, latency_p99_ms=float("nan"), dropped=0, rejected=0,
                errors=0, version="0")


def accepted_by_spec(topic, payload) -> bool:
    """The oracle; anything but a MessageError escaping decode fails the test."""
    try:
        msg = decode(payload)
        check_record_topic(topic, msg)
        return True
    except MessageError:
        return False


msgpack_obj = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats()
    | st.text(max_size=12) | st.binary(max_size=40),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
    max_leaves=12)

WRONG_TYPES = [None, True, "text", b"bin", 1.5, [1, 2], {"a": 1}, -(2**63)]

#: mutations that must always give an invalid message
MUST_FAIL = {"drop_key", "bad_version", "bad_kind", "huge_shape", "non_finite", "bad_dtype",
             "truncate", "not_a_map", "wrong_topic"}


def mutate(data, kind, msg, payload):
    """(topic, payload or frames, mutation name)."""
    topic = TOPICS[kind]
    how = data.draw(st.sampled_from([
        "valid", "flip", "flip", "truncate", "drop_key", "wrong_type", "wrong_type", "bad_version",
        "bad_kind", "huge_shape", "non_finite", "bad_dtype", "random_value", "random_msgpack",
        "random_bytes", "append", "not_a_map", "wrong_topic", "frames", "extra_key"]))
    if how == "valid":
        return topic, payload, how
    if how == "flip":
        b = bytearray(payload)
        for _ in range(data.draw(st.integers(1, 4))):
            i = data.draw(st.integers(0, len(b) - 1))
            b[i] ^= data.draw(st.integers(1, 255))
        return topic, bytes(b), how
    if how == "truncate":
        return topic, payload[: data.draw(st.integers(0, len(payload) - 1))], how
    if how == "append":
        return topic, payload + data.draw(st.binary(min_size=1, max_size=8)), how
    if how == "random_msgpack":
        return topic, msgpack.packb(data.draw(msgpack_obj), use_bin_type=True), how
    if how == "random_bytes":
        return topic, data.draw(st.binary(max_size=200)), how
    if how == "not_a_map":
        return topic, msgpack.packb(data.draw(st.lists(msgpack_obj, max_size=3))), how
    if how == "wrong_topic":
        other = data.draw(st.sampled_from([t for k, t in TOPICS.items() if k != kind]
                                          + ["dots/cam2", "bogus", "dots/a.b", ""]))
        if kind in ("dots", "frame") and other in ("dots/cam1", "frame/cam1"):
            other = "dots/cam2"
        return other, payload, how
    if how == "frames":
        n = data.draw(st.sampled_from([1, 3]))
        frames = [topic.encode(), payload, b"x"][:n]
        if data.draw(st.booleans()):
            frames = [b"\xff\xfe" + topic.encode(), payload]  # a topic that is not UTF-8
        return topic, frames, how
    m = dict(msg)
    keys = list(SCHEMAS[kind]) + ["v", "kind", "src", "seq", "t_ns"]
    key = data.draw(st.sampled_from(keys))
    arrays = [k for k, v in m.items() if isinstance(v, dict) and "dtype" in v]
    if how == "drop_key":
        del m[key]
    elif how == "wrong_type":
        m[key] = data.draw(st.sampled_from(WRONG_TYPES))
    elif how == "random_value":
        m[key] = data.draw(msgpack_obj)
    elif how == "extra_key":
        m[data.draw(st.text(min_size=1, max_size=10))] = data.draw(msgpack_obj)
    elif how == "bad_version":
        m["v"] = data.draw(st.sampled_from([0, 2, 3, 255, -1, "1", 1.0]))
    elif how == "bad_kind":
        m["kind"] = data.draw(st.sampled_from(["dot", "", "DOTS", "marker", "x" * 300]))
    elif arrays and how in ("huge_shape", "non_finite", "bad_dtype"):
        a = dict(m[data.draw(st.sampled_from(arrays))])
        name = next(k for k in arrays if m[k]["data"] == a["data"] and m[k]["shape"] == a["shape"])
        if how == "huge_shape":
            a["shape"] = [data.draw(st.integers(5000, 2**62))] + list(a["shape"][1:])
        elif how == "bad_dtype":
            a["dtype"] = data.draw(st.sampled_from(["<f8", ">f4", "<i8", "|u1", "<u4", "f4"]))
        else:
            spec = SCHEMAS[kind][name]
            if not spec.finite or len(a["data"]) == 0 or spec.dtype[1] != "f":
                return topic, payload, "valid"
            arr = np.frombuffer(a["data"], spec.dtype).copy()
            arr[data.draw(st.integers(0, arr.size - 1))] = data.draw(
                st.sampled_from([np.nan, np.inf, -np.inf]))
            a["data"] = arr.tobytes()
        m[name] = a
    else:
        return topic, payload, "valid"
    return topic, encode_map(m), how


class Storm:
    def __init__(self, pub):
        self.pub = pub
        self.sent = 0
        self.good: dict[str, list[bytes]] = {}
        self.bad = 0
        self.by_mutation: dict[str, int] = {}

    def send(self, topic, payload, how):
        if isinstance(payload, list):  # malformed ZeroMQ message
            self.pub.sock.send_multipart(payload)
            ok = False
        else:
            ok = accepted_by_spec(topic, payload)
            if how in MUST_FAIL:
                assert not ok, (how, topic, payload[:80])
            self.pub.sock.send_multipart([topic.encode("utf-8", "surrogatepass"), payload])
        self.sent += 1
        self.by_mutation[how] = self.by_mutation.get(how, 0) + 1
        if ok:
            self.good.setdefault(topic, []).append(payload)
        else:
            self.bad += 1


def run_storm(storm: Storm, n_examples: int, seed: int):
    @settings(max_examples=n_examples, deadline=None, database=None, derandomize=False,
              suppress_health_check=list(HealthCheck), phases=[__import__("hypothesis").Phase.generate])
    @given(data=st.data(), kind=st.sampled_from(KINDS), n=st.integers(0, 40),
           seed=st.integers(0, 2**32 - 1), seq=st.integers(0, 2**64 - 1),
           t_ns=st.integers(0, 2**63 - 1))
    def one(data, kind, n, seed, seq, t_ns):
        rng = np.random.default_rng(seed)
        msg = build(kind, "fuzzer", seq, t_ns, **fields(kind, n, rng))
        payload = encode_map(msg)
        assert accepted_by_spec(TOPICS[kind], payload), kind  # the generator itself is valid
        storm.send(*mutate(data, kind, msg, payload))

    one()


def latest_status(sub, timeout_s):
    last = None
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        r = sub.recv(100)
        if r is not None:
            last = msgpack.unpackb(r[1], raw=False)
            yield last


@pytest.mark.timeout(180)
def test_recorder_survives_10000_bad_and_mutated_payloads(tmp_path, make_studio, spawn_cli):
    cfg_path = make_studio(cameras=("cam1",))
    cfg = load_config(cfg_path)
    status = Subscriber(cfg.studio.recorder_publish, ("status/recorder",))
    pub = Publisher(cfg.camera("cam1").publish, hwm=0)  # lossless: the storm waits for TCP
    proc = spawn_cli("record", "--config", cfg_path, "--out", tmp_path / "S")
    try:
        assert wait_for_subscribers([pub], 30), "the recorder never connected"
        storm = Storm(pub)
        t0 = time.monotonic()
        for i in range(10):
            run_storm(storm, 2500, i)
            if storm.sent >= N_PAYLOADS:
                break
        fuzz_s = time.monotonic() - t0
        assert storm.sent >= N_PAYLOADS
        assert proc.poll() is None, "the recorder died during the storm: " + proc.stderr.read()[-3000:]
        # it keeps serving: valid messages after the storm are still recorded
        rng = np.random.default_rng(7)
        after = []
        for seq in range(20):
            p = encode_map(build("dots", "after", seq, time.time_ns(), **fields("dots", 5, rng)))
            pub.send("dots/cam1", p)
            after.append(p)
        storm.good.setdefault("dots/cam1", []).extend(after)
        n_good = sum(len(v) for v in storm.good.values())
        final = None
        for final in latest_status(status, 30):
            if final["accepted"] == n_good and final["rejected"] == storm.bad:
                break
        assert final is not None, "no status from the recorder"
        assert (final["accepted"], final["rejected"]) == (n_good, storm.bad), (final, storm.by_mutation)
        assert final["errors"] == 0 and final["state"] == "recording"
        assert sum(final["rejected_by_reason"].values()) == storm.bad
    finally:
        pub.close()
        status.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=15)
    assert proc.returncode == 0
    r = SessionReader(tmp_path / "S")
    for topic, payloads in storm.good.items():
        assert [x.payload for x in r.records(topic)] == payloads, topic
    assert set(r.topics) == set(storm.good)
    print(f"fuzz: {storm.sent} payloads in {fuzz_s:.1f} s, {storm.bad} bad, {n_good} good; "
          f"mutations {storm.by_mutation}; reasons {final['rejected_by_reason']}")
    assert storm.bad >= N_PAYLOADS // 2  # its time is printed, not asserted (a shared machine)
