"""ZeroMQ transport: publishers, subscribers, heartbeats, requests, shutdown.

SPEC §3: PUB/SUB, publishers bind, subscribers connect; every message is two
frames, the UTF-8 topic and the msgpack payload.  Nothing here blocks
forever: receives poll with a timeout, sockets close with LINGER 0.

``Heartbeat`` builds the 1 Hz ``status/<node>`` message from the counters a
node keeps (rate, latency percentiles, dropped, rejected, errors).
"""
from __future__ import annotations

import collections
import logging
import signal
import socket
import threading
import time
from typing import Iterable, Sequence

import msgpack
import numpy as np
import zmq

from . import __version__
from .messages import MessageError, encode

log = logging.getLogger(__name__)

#: Default high-water marks (messages).  A publisher drops at the HWM
#: instead of blocking; 1000 dots messages are ~16 s at 60 Hz.
PUB_HWM = 1000
SUB_HWM = 10000
HEARTBEAT_INTERVAL_S = 1.0
#: payloads at least this large are sent zero-copy
ZERO_COPY_BYTES = 65536
REQUEST_TIMEOUT_MS = 2000


def context() -> zmq.Context:
    return zmq.Context.instance()


def set_realtime(prio: int, reset_on_fork: bool = True) -> bool:
    """SCHED_FIFO at ``prio`` for a node: this thread, the threads already there (numpy's
    BLAS pool, ...; not ZeroMQ's) and, when that is permitted, the ZeroMQ threads the context
    starts with its first socket (ZMQ_THREAD_SCHED_POLICY / PRIORITY: each sets its own at its
    start; changing a ZeroMQ thread's policy from outside while it starts makes libzmq abort).
    Call it before the first socket.  ``reset_on_fork``: processes (and threads) started later
    run at normal priority (the reconstruct node's labelling worker); False: they inherit it
    (the capture node's trigger thread).  The kernel's RT throttling still leaves 5 % of each
    CPU to the rest.  Without the privilege (CAP_SYS_NICE or an RLIMIT_RTPRIO, e.g. a unit's
    ``LimitRTPRIO``): a warning, False, the node goes on at normal priority."""
    import os

    if not hasattr(os, "sched_setscheduler"):
        log.warning("--realtime: not supported on this platform")
        return False
    policy = os.SCHED_FIFO | (getattr(os, "SCHED_RESET_ON_FORK", 0) if reset_on_fork else 0)
    try:
        os.sched_setscheduler(0, policy, os.sched_param(prio))
    except (OSError, ValueError) as e:
        log.warning("--realtime %d: %s (the node runs at normal priority)", prio, e)
        return False
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                if f.read().startswith("ZMQbg"):
                    continue
            os.sched_setscheduler(int(tid), policy, os.sched_param(prio))
        except (OSError, ValueError):
            pass  # a thread that ended meanwhile
    ctx = context()
    ctx.set(zmq.THREAD_SCHED_POLICY, os.SCHED_FIFO)
    ctx.set(zmq.THREAD_PRIORITY, prio)
    log.info("SCHED_FIFO %d for the loop and the ZeroMQ threads", prio)
    return True


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (for tests and the demo)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def bound_socket(kind: int, endpoint: str, bind: str | None = None, **options) -> zmq.Socket:
    """A socket of ``kind`` (``zmq.PUB``, ``zmq.REP``, ...) with LINGER 0 and ``options``
    (``zmq`` option names, e.g. ``SNDHWM=1000``), bound to ``bind`` or ``endpoint``.

    Raises OSError naming the address when it cannot be bound (port in use).
    """
    sock = context().socket(kind)
    sock.setsockopt(zmq.LINGER, 0)
    for name, value in options.items():
        sock.setsockopt(getattr(zmq, name), value)
    try:
        sock.bind(bind or endpoint)
    except zmq.ZMQError as e:
        sock.close(0)
        raise OSError(f"cannot bind {bind or endpoint}: {e}") from None
    return sock


class _Closing:
    """close() with LINGER 0 and use as a context manager, for the socket owners below."""

    sock: zmq.Socket

    def close(self) -> None:
        self.sock.close(0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Publisher(_Closing):
    """A bound PUB socket.

    Parameters
    ----------
    endpoint : str
        The address subscribers connect to (``tcp://127.0.0.1:5551``).
    bind : str, optional
        Address to bind when it differs (``tcp://*:5551`` on a capture PC).
    """

    def __init__(self, endpoint: str, bind: str | None = None, hwm: int = PUB_HWM):
        self.endpoint = endpoint
        self.sock = bound_socket(zmq.PUB, endpoint, bind, SNDHWM=hwm)
        self.sent = 0
        self._topics: dict[str, bytes] = {}
        # pyzmq's Cython send, under its Python layers (send_multipart and the sugar
        # Socket.send cost ~55 us of CPU a message on a cold cache, the capture node's case
        # after its sleep between frames: 109-112 against 51-53 us, paced 120 Hz, load 10-11)
        raw = getattr(getattr(zmq, "backend", None), "Socket", None)
        self._raw_send = (raw.send if raw is not None and isinstance(self.sock, raw)
                          and hasattr(raw, "send") else None)

    def send(self, topic: str, payload: bytes) -> None:
        """Send one message (topic, payload); never blocks (drops at the high-water mark).

        Small payloads are copied (cheaper than zero-copy below ~64 kB, pyzmq's advice); large
        ones (frames) are sent without a copy.  Topics are encoded once.
        """
        tb = self._topics.get(topic)
        if tb is None:
            tb = self._topics[topic] = topic.encode()
        raw = self._raw_send
        try:
            if raw is not None:
                raw(self.sock, tb, zmq.SNDMORE | zmq.NOBLOCK)
                raw(self.sock, payload, zmq.NOBLOCK, len(payload) < ZERO_COPY_BYTES)
            else:
                self.sock.send_multipart([tb, payload], flags=zmq.NOBLOCK,
                                         copy=len(payload) < ZERO_COPY_BYTES)
            self.sent += 1
        except zmq.Again:
            pass


class Subscriber(_Closing):
    """A SUB socket connected to one or more publishers.

    Parameters
    ----------
    endpoints : sequence of str
    topics : sequence of str
        Topic prefixes to subscribe to (``"dots/"``; ``""`` for everything).
    """

    def __init__(self, endpoints: Sequence[str] | str, topics: Iterable[str] = ("",),
                 hwm: int = SUB_HWM):
        if isinstance(endpoints, str):
            endpoints = [endpoints]
        self.sock = context().socket(zmq.SUB)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.RCVHWM, hwm)
        for t in topics:
            self.sock.setsockopt(zmq.SUBSCRIBE, t.encode())
        for e in endpoints:
            self.sock.connect(e)
        self.endpoints = list(endpoints)
        self.poller = zmq.Poller()
        self.poller.register(self.sock, zmq.POLLIN)

    def pending(self) -> bool:
        """True when a message is already queued for :meth:`recv` (``ZMQ_EVENTS``), without
        receiving it: a loop learns whether it will wait for the next message or whether
        that one came while it was busy."""
        return bool(self.sock.getsockopt(zmq.EVENTS) & zmq.POLLIN)

    def recv(self, timeout_ms: float = 100) -> tuple[str, bytes] | None:
        """Next ``(topic, payload)`` or None after ``timeout_ms``.

        Raises
        ------
        MessageError
            For a message that is not two frames or whose topic is not UTF-8
            (the bad message is consumed; call again for the next one).
        """
        if not self.poller.poll(timeout_ms):
            return None
        frames = self.sock.recv_multipart(flags=zmq.NOBLOCK)
        if len(frames) != 2:
            raise MessageError("frames", f"message of {len(frames)} frames, expected 2")
        try:
            return frames[0].decode(), frames[1]
        except UnicodeDecodeError:
            raise MessageError("type", "topic frame is not UTF-8") from None


class Heartbeat:
    """Counters of a node and its 1 Hz ``status/<node>`` message.

    A node calls :meth:`item` once per item processed (with its latency when
    known) and adds to ``dropped``, ``rejected`` and ``errors``; :meth:`due`
    returns the encoded status payload once per interval.
    """

    def __init__(self, node: str, role: str, interval_s: float = HEARTBEAT_INTERVAL_S,
                 window: int = 1000):
        self.node = node
        self.role = role
        self.topic = f"status/{node}"
        self.state = "starting"
        self.dropped = 0
        self.rejected = 0
        self.errors = 0
        self.last_error = ""
        self.extra: dict = {}
        self.interval_s = interval_s
        self._lat = collections.deque(maxlen=window)
        self._times = collections.deque(maxlen=window)
        self._seq = 0
        self._next = time.monotonic()

    def item(self, latency_ms: float | None = None, now: float | None = None) -> None:
        self._times.append(time.monotonic() if now is None else now)
        if latency_ms is not None:
            self._lat.append(latency_ms)

    def error(self, err: object) -> None:
        self.errors += 1
        self.last_error = str(err)[:200]

    def reject(self, err: object) -> None:
        self.rejected += 1
        self.last_error = str(err)[:200]

    def rate_hz(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        recent = [t for t in self._times if now - t <= 2.0]
        if len(recent) < 2:
            return 0.0
        span = now - recent[0]
        return (len(recent) - 1) / span if span > 0 else 0.0

    def latency(self) -> tuple[float, float]:
        if not self._lat:
            return float("nan"), float("nan")
        a = np.fromiter(self._lat, float)
        return float(np.percentile(a, 50)), float(np.percentile(a, 99))

    def payload(self) -> bytes:
        p50, p99 = self.latency()
        msg = encode("status", self.node, self._seq, time.time_ns(), role=self.role,
                     state=self.state, rate_hz=self.rate_hz(), latency_p50_ms=p50,
                     latency_p99_ms=p99, dropped=_clamp(self.dropped),
                     rejected=_clamp(self.rejected), errors=_clamp(self.errors),
                     version=__version__)
        if self.last_error or self.extra:  # extra keys are allowed by SPEC §3
            m = msgpack.unpackb(msg, raw=False)
            m["last_error"] = self.last_error
            m.update(self.extra)
            msg = msgpack.packb(m, use_bin_type=True)
        self._seq += 1
        return msg

    def is_due(self, now: float | None = None) -> bool:
        """True when :meth:`due` would return a payload (cheap: nothing is built)."""
        return (time.monotonic() if now is None else now) >= self._next

    def due(self, now: float | None = None) -> bytes | None:
        now = time.monotonic() if now is None else now
        if now < self._next:
            return None
        self._next = now + self.interval_s
        return self.payload()

    def publish_if_due(self, pub: Publisher) -> None:
        p = self.due()
        if p is not None:
            pub.send(self.topic, p)


def _clamp(n) -> int:
    """A counter as the int64 the status schema allows (a wild seq jump must not kill a node)."""
    return max(0, min(int(n), 2**63 - 1))


def install_signal_handlers() -> threading.Event:
    """An Event set on SIGINT or SIGTERM (main thread only), for a clean poll-loop exit."""
    stop = threading.Event()

    def handler(signum, frame):
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
    return stop


def request(endpoint: str, msg: dict, timeout_ms: float = REQUEST_TIMEOUT_MS) -> dict:
    """Send one msgpack request on a REQ socket and return the reply map.

    Raises TimeoutError when nothing answers within ``timeout_ms`` (the socket
    is closed with LINGER 0, as in the zguide's lazy pirate).
    """
    sock = context().socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    try:
        sock.send(msgpack.packb(msg, use_bin_type=True))
        if not sock.poll(timeout_ms, zmq.POLLIN):
            raise TimeoutError(f"no reply from {endpoint} within {timeout_ms} ms")
        reply = msgpack.unpackb(sock.recv(), raw=False)
        if not isinstance(reply, dict):
            raise MessageError("type", f"reply from {endpoint} is not a map")
        return reply
    finally:
        sock.close(0)


class Replier(_Closing):
    """A bound REP socket answering msgpack maps; the node polls it in its loop."""

    def __init__(self, endpoint: str, bind: str | None = None):
        self.sock = bound_socket(zmq.REP, endpoint, bind)

    def serve_once(self, handler, timeout_ms: float = 0) -> bool:
        """Answer one pending request with ``handler(map) -> map``; False when none waited.

        A request that is not a msgpack map, or a handler that raises, gets
        ``{"ok": false, "error": ...}``: the node keeps serving.
        """
        if not self.sock.poll(timeout_ms, zmq.POLLIN):
            return False
        raw = self.sock.recv()
        try:
            req = msgpack.unpackb(raw, raw=False)
            if not isinstance(req, dict):
                raise ValueError("request is not a map")
            reply = handler(req)
        except Exception as e:  # the reply must always be sent on a REP socket
            reply = {"ok": False, "error": f"{type(e).__name__}: {e}"}
        self.sock.send(msgpack.packb(reply, use_bin_type=True, default=_np_default))
        return True


def _np_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"cannot encode {type(o).__name__}")
