"""common.transport over real TCP sockets on free ports, with timeouts everywhere."""
from __future__ import annotations

import os
import signal
import threading
import time

import msgpack
import pytest
import zmq

from common.messages import MessageError, decode
from common.transport import (Heartbeat, Publisher, Replier, Subscriber, context, free_port,
                              install_signal_handlers, request)


def recv_all(sub, n, timeout_s=5.0):
    out = []
    t_end = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < t_end:
        r = sub.recv(50)
        if r is not None:
            out.append(r)
    return out


def joined(pub, sub, topic="x/probe", timeout_s=5.0):
    """Send probes until the subscriber sees one (the slow-joiner handshake)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        pub.send(topic, b"probe")
        r = sub.recv(20)
        if r is not None:
            while sub.recv(20) is not None:  # drain other probes
                pass
            return True
    return False


def test_free_port_is_bindable():
    p = free_port()
    assert 1024 < p < 65536
    with Publisher(f"tcp://127.0.0.1:{p}"):
        pass


def test_pub_sub_topic_filter(endpoint):
    ep = endpoint()
    with Publisher(ep) as pub, Subscriber([ep], ("dots/", "x/")) as sub:
        assert joined(pub, sub)
        for i in range(20):
            pub.send("dots/cam1", b"d%d" % i)
            pub.send("markers/lab", b"m%d" % i)  # filtered out
        got = recv_all(sub, 20)
        assert [p for _, p in got] == [b"d%d" % i for i in range(20)]
        assert {t for t, _ in got} == {"dots/cam1"}
        assert sub.recv(50) is None
        assert pub.sent >= 40


def test_subscriber_pending_tells_a_queued_message_without_taking_it(endpoint):
    ep = endpoint()
    with Publisher(ep) as pub, Subscriber([ep], ("dots/",)) as sub:
        assert joined(pub, sub, "dots/probe")
        assert not sub.pending()
        pub.send("dots/cam1", b"a")
        t_end = time.monotonic() + 5
        while not sub.pending() and time.monotonic() < t_end:
            time.sleep(0.001)
        assert sub.pending() and sub.pending()  # asking does not consume it
        assert sub.recv(100) == ("dots/cam1", b"a")
        assert not sub.pending()


def test_publisher_direct_send_sends_what_send_multipart_sends(endpoint):
    """Publisher.send's direct Cython path: the same two-part messages as its send_multipart
    fallback, small (copied) and large (zero-copy) payloads, counted."""
    ep = endpoint()
    pub = Publisher(ep)
    sub = Subscriber([ep], [""])
    slow = Publisher.__new__(Publisher)  # the same socket through the fallback path
    slow.__dict__.update(pub.__dict__, _raw_send=None, _topics={})
    try:
        assert pub._raw_send is not None  # pyzmq has its Cython Socket here
        small, big = b"\x01\x02" * 100, bytes(range(256)) * 1024  # 200 B, 256 kB
        deadline = time.monotonic() + 10
        got = None
        while got is None and time.monotonic() < deadline:  # slow joiner
            pub.send("dots/c1", small)
            got = sub.recv(100)
        assert got == ("dots/c1", small)
        while sub.recv(100) is not None:
            pass
        n0, s0 = pub.sent, slow.sent
        for tp, payload in (("dots/c1", small), ("frame/c1", big), ("dots/c1", b"")):
            pub.send(tp, payload)
            slow.send(tp, payload)
            assert sub.recv(2000) == sub.recv(2000) == (tp, payload)
        assert pub.sent == n0 + 3 and slow.sent == s0 + 3
    finally:
        sub.close()
        pub.close()

def test_subscriber_to_several_publishers(endpoint):
    eps = [endpoint(), endpoint()]
    pubs = [Publisher(e) for e in eps]
    sub = Subscriber(eps)
    try:
        for i, p in enumerate(pubs):
            assert joined(p, sub, f"x/{i}")
        pubs[0].send("a/1", b"1")
        pubs[1].send("b/1", b"2")
        assert sorted(recv_all(sub, 2)) == [("a/1", b"1"), ("b/1", b"2")]
    finally:
        sub.close()
        for p in pubs:
            p.close()


def test_recv_times_out_without_publisher(endpoint):
    with Subscriber(endpoint()) as sub:
        t0 = time.monotonic()
        assert sub.recv(100) is None
        assert 0.08 < time.monotonic() - t0 < 1.0


def test_bad_frames_are_message_errors_and_consumed(endpoint):
    ep = endpoint()
    raw = context().socket(zmq.PUB)
    raw.setsockopt(zmq.LINGER, 0)
    raw.bind(ep)
    try:
        with Subscriber(ep) as sub:
            t_end = time.monotonic() + 5
            while time.monotonic() < t_end:  # join
                raw.send_multipart([b"x/p", b"p"])
                if sub.recv(20):
                    break
            while sub.recv(20):
                pass
            raw.send_multipart([b"a/1", b"1", b"extra"])
            raw.send_multipart([b"\xff\xfe", b"2"])
            raw.send_multipart([b"lonely"])
            raw.send_multipart([b"ok/1", b"3"])
            reasons = []
            good = []
            t_end = time.monotonic() + 5
            while len(reasons) + len(good) < 4 and time.monotonic() < t_end:
                try:
                    r = sub.recv(50)
                except MessageError as e:
                    reasons.append(e.reason)
                    continue
                if r:
                    good.append(r)
            assert reasons == ["frames", "type", "frames"] and good == [("ok/1", b"3")]
    finally:
        raw.close(0)


def test_bind_conflict_is_oserror(endpoint):
    ep = endpoint()
    with Publisher(ep):
        with pytest.raises(OSError, match="cannot bind"):
            Publisher(ep)


def test_publisher_never_blocks_at_hwm(endpoint):
    ep = endpoint()
    with Publisher(ep, hwm=10) as pub, Subscriber(ep, hwm=10) as sub:
        assert joined(pub, sub)
        t0 = time.monotonic()
        for _ in range(20000):
            pub.send("x/1", b"z" * 1000)
        assert time.monotonic() - t0 < 5.0  # dropped, not blocked


def test_heartbeat_status_message():
    hb = Heartbeat("cap1", "capture", interval_s=0.2)
    t = 1000.0
    for i in range(50):
        hb.item(latency_ms=float(i), now=t + i * 0.01)
    hb.dropped, hb.errors = 3, 1
    hb.reject(ValueError("bad thing"))
    hb.extra = {"accepted": 50}
    hb.state = "running"
    msg = decode(hb.payload(), "status")
    assert (msg["src"], msg["role"], msg["state"]) == ("cap1", "capture", "running")
    assert (msg["dropped"], msg["rejected"], msg["errors"]) == (3, 1, 1)
    assert msg["latency_p50_ms"] == pytest.approx(24.5)
    assert msg["latency_p99_ms"] == pytest.approx(48.51)
    raw = msgpack.unpackb(hb.payload(), raw=False)
    assert raw["accepted"] == 50 and raw["last_error"] == "bad thing" and raw["seq"] == 1
    assert hb.rate_hz(now=t + 0.49) == pytest.approx(49 / 0.49)
    assert hb.rate_hz(now=t + 100) == 0.0
    # 1 Hz (here 5 Hz) cadence
    now = time.monotonic()
    assert hb.due(now) is not None and hb.due(now + 0.1) is None and hb.due(now + 0.25)


def test_heartbeat_clamps_wild_counters():
    hb = Heartbeat("n", "r")
    hb.dropped = 2**64 + 5
    assert decode(hb.payload())["dropped"] == 2**63 - 1


def test_heartbeat_without_samples_has_nan_latency():
    msg = decode(Heartbeat("n", "r").payload())
    assert msg["latency_p50_ms"] != msg["latency_p50_ms"] and msg["rate_hz"] == 0.0


def test_signal_handlers_set_the_event():
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            stop = install_signal_handlers()
            assert not stop.is_set()
            os.kill(os.getpid(), sig)
            assert stop.wait(2.0)
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def test_request_reply_and_timeout(endpoint):
    ep = endpoint()
    rep = Replier(ep)
    done = threading.Event()

    def serve():
        while not done.is_set():
            rep.serve_once(lambda m: {"ok": True, "echo": m["cmd"]} if m.get("cmd") != "boom"
                           else 1 / 0, timeout_ms=20)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        assert request(ep, {"cmd": "stand"}) == {"ok": True, "echo": "stand"}
        bad = request(ep, {"cmd": "boom"})
        assert bad["ok"] is False and "ZeroDivisionError" in bad["error"]
    finally:
        done.set()
        th.join(2)
        rep.close()
    t0 = time.monotonic()
    with pytest.raises(TimeoutError):
        request(endpoint(), {"cmd": "x"}, timeout_ms=200)
    assert time.monotonic() - t0 < 2.0
