"""The recorder node: every stream of a studio into a session (SPEC §2 ``lumocap record``).

The recorder connects a SUB socket to every publishing endpoint of the studio
config (:meth:`common.config.StudioConfig.endpoints`), validates each message
with :func:`common.messages.decode` and appends the valid ones, as received,
to a :class:`common.sessions.SessionWriter`.  A bad message (not two frames,
a topic that is not ``<kind>/<id>`` of its kind, a payload that breaks the
schema) is counted, logged (rate-limited) and dropped; the recorder keeps
serving.  Its own 1 Hz heartbeat ``status/recorder`` goes out on
``[studio] recorder_publish`` and carries, beyond SPEC's keys, ``accepted``,
``recorded``, ``streams`` and ``rejected_by_reason`` (a map reason → count).

Durability is the session writer's: one ``write`` per record on an
unbuffered file, so a recorder killed with SIGKILL loses at most the record in
flight.  SIGINT/SIGTERM end the loop and close the session cleanly.
"""
from __future__ import annotations

import logging
import re
import threading
import time
from pathlib import Path

from .config import StudioConfig
from .messages import Counters, MessageError, decode
from .sessions import SessionWriter, now_ns
from .transport import Heartbeat, Publisher, Subscriber

log = logging.getLogger(__name__)

#: Topics the recorder accepts: ``<kind>/<id>``; the id names a file, so no dots.
TOPIC_RE = re.compile(r"^([a-z_]+)/([A-Za-z0-9_-]{1,64})$")
#: Most distinct streams one session may hold (a flood of invented topics is rejected).
MAX_STREAMS = 256
#: Longest interval between two logged rejections.
LOG_EVERY_S = 1.0


def check_record_topic(topic: str, msg: dict) -> None:
    """Reject a topic that is not ``<kind>/<id>`` of the message's kind (``cam`` = id)."""
    m = TOPIC_RE.match(topic)
    if m is None:
        raise MessageError("topic", f"topic {topic[:80]!r} is not <kind>/<id> "
                           "with id in [A-Za-z0-9_-]", "topic")
    kind, ident = m.groups()
    if kind != msg["kind"]:
        raise MessageError("kind", f"topic {topic!r} carries a {msg['kind']!r} message", "kind")
    if "cam" in msg and msg["cam"] != ident:
        raise MessageError("value", f"topic {topic!r} carries camera {msg['cam']!r}", "cam")


class Recorder:
    """Subscribe to a studio and record a session.

    Parameters
    ----------
    config : StudioConfig
    out : path-like
        Session directory (created; an existing session is continued).
    publish : str, optional
        Status endpoint; default ``config.studio.recorder_publish``.
    node : str
        Node id (``status/<node>``, ``src`` of the heartbeat).
    endpoints : list of str, optional
        Endpoints to subscribe to; default every endpoint of ``config``.
    calibration : path-like, optional
        Calibration file copied into the session.
    """

    def __init__(self, config: StudioConfig, out, publish: str | None = None,
                 node: str = "recorder", endpoints: list[str] | None = None,
                 calibration=None, fsync_interval_s: float = 1.0,
                 heartbeat_interval_s: float = 1.0):
        self.config = config
        self.out = Path(out)
        self.endpoints = list(endpoints) if endpoints is not None else \
            sorted(set(config.endpoints().values()))
        self.publish = publish or config.studio.recorder_publish
        self.writer = SessionWriter(self.out, rate_hz=config.studio.rate_hz,
                                    studio=config.to_dict(), calibration=calibration,
                                    fsync_interval_s=fsync_interval_s)
        self.sub = Subscriber(self.endpoints, ("",))
        try:
            self.pub = Publisher(self.publish)
        except OSError:
            self.sub.close()
            self.writer.close()
            raise
        self.hb = Heartbeat(node, "recorder", interval_s=heartbeat_interval_s)
        self.counters = Counters()
        self.by_reason: dict[str, int] = {}
        self.streams: set[str] = set(self.writer.meta.get("streams", []))
        self._last_log = 0.0
        self._suppressed = 0
        self.hb.state = "recording"
        self._update_extra()

    # -- one message ---------------------------------------------------------
    def _reject(self, err: MessageError, topic: str | None) -> None:
        self.hb.reject(err)
        self.counters.reject(err)
        reason = getattr(err, "reason", "value")
        self.by_reason[reason] = self.by_reason.get(reason, 0) + 1
        now = time.monotonic()
        if now - self._last_log >= LOG_EVERY_S:
            more = f" (+{self._suppressed} more since the last report)" if self._suppressed else ""
            log.warning("rejected a message on %r: %s%s", (topic or "?")[:80], err, more)
            self._last_log = now
            self._suppressed = 0
        else:
            self._suppressed += 1

    def handle(self, topic: str, payload: bytes, t_recv_ns: int | None = None) -> bool:
        """Validate and record one message; False when it was rejected."""
        t_recv_ns = now_ns() if t_recv_ns is None else t_recv_ns
        try:
            msg = decode(payload)
            check_record_topic(topic, msg)
            if topic not in self.streams and len(self.streams) >= MAX_STREAMS:
                raise MessageError("size", f"more than {MAX_STREAMS} streams; {topic!r} refused",
                                   "topic")
        except MessageError as e:
            self._reject(e, topic)
            return False
        except Exception as e:  # a validator bug must not stop the recorder: count, log
            self.hb.error(e)
            log.exception("internal error validating a message on %r", topic[:80])
            return False
        try:
            self.writer.write(topic, payload, t_recv_ns)
        except OSError as e:  # disk full, ...: count, log, keep serving
            self.hb.error(e)
            log.error("cannot write %s: %s", topic, e)
            return False
        self.streams.add(topic)
        restarts = self.counters.restarts
        gap = self.counters.accept(msg)
        if self.counters.restarts != restarts:
            log.warning("%s: seq jumped to %d; taken as a restarted stream", topic, msg["seq"])
        self.hb.dropped += gap
        self.hb.item((t_recv_ns - msg["t_ns"]) * 1e-6)
        return True

    def _update_extra(self) -> None:
        self.hb.extra = {"accepted": self.counters.accepted,
                         "recorded": self.writer.records_written,
                         "streams": len(self.streams),
                         "rejected_by_reason": dict(self.by_reason),
                         "session": str(self.out)}

    def beat(self) -> None:
        """Publish the heartbeat if due."""
        self._update_extra()
        self.hb.publish_if_due(self.pub)

    # -- loop ----------------------------------------------------------------
    def run(self, stop: threading.Event | None = None, seconds: float | None = None,
            progress=None) -> dict:
        """Serve until ``stop`` is set or ``seconds`` have passed; returns a summary."""
        stop = stop or threading.Event()
        t0 = time.monotonic()
        t_end = None if seconds is None else t0 + seconds
        next_progress = t0 + 5.0
        while not stop.is_set():
            now = time.monotonic()
            if t_end is not None and now >= t_end:
                break
            try:
                got = self.sub.recv(50)
            except MessageError as e:
                self._reject(e, None)
                got = None
            if got is not None:
                self.handle(*got)
                # drain what is queued without polling the clock each time
                for _ in range(256):
                    try:
                        got = self.sub.recv(0)
                    except MessageError as e:
                        self._reject(e, None)
                        continue
                    if got is None:
                        break
                    self.handle(*got)
            self.beat()
            if progress is not None and now >= next_progress:
                progress(self.summary(time.monotonic() - t0))
                next_progress = now + 5.0
        return self.summary(time.monotonic() - t0)

    def summary(self, elapsed_s: float = 0.0) -> dict:
        return {"session": str(self.out), "seconds": round(elapsed_s, 3),
                "endpoints": self.endpoints, "status_endpoint": self.publish,
                "accepted": self.counters.accepted, "recorded": self.writer.records_written,
                "rejected": self.hb.rejected, "rejected_by_reason": dict(self.by_reason),
                "lost": self.counters.lost, "errors": self.hb.errors,
                "streams": sorted(self.streams)}

    def close(self) -> None:
        """Send a last heartbeat (state ``stopped``), close sockets and the session."""
        self.hb.state = "stopped"
        self._update_extra()
        try:
            self.pub.send(self.hb.topic, self.hb.payload())
        except Exception:  # never let a farewell heartbeat lose the session
            pass
        self.sub.close()
        self.pub.sock.close(linger=500)  # let the farewell heartbeat leave
        self.writer.close()
