"""Sessions (SPEC §4): append-only recording, tolerant reading, replay.

A session is a directory holding ``session.toml`` and one stream file per
topic, ``<topic with / as .>.msgpack``: plain concatenated msgpack records,
each ``[topic, t_recv_ns, payload]`` with ``payload`` the message map as bin.

Durability: every record is appended with a single ``write`` on an unbuffered
file, so a recorder killed with SIGKILL loses at most the record in flight
(the kernel owns everything already written); ``fsync`` runs at most every
``fsync_interval_s`` against power cuts.  A truncated last record is ignored
on reading, never fatal.
"""
from __future__ import annotations

import heapq
import os
import shutil
import time
import tomllib
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Iterable, Iterator

import msgpack
import numpy as np
import tomli_w

from .errors import InputError
from .messages import MessageError, decode

SESSION_FILE = "session.toml"
STREAM_SUFFIX = ".msgpack"


def stream_filename(topic: str) -> str:
    """File name of a topic's stream: ``dots/cam1`` → ``dots.cam1.msgpack``."""
    if not topic or "\x00" in topic or topic.startswith(".") or ".." in topic:
        raise ValueError(f"topic {topic!r} cannot name a stream file")
    return topic.replace("/", ".") + STREAM_SUFFIX


def now_ns() -> int:
    return time.time_ns()


@dataclass(frozen=True)
class Record:
    """One recorded message: topic, the recorder's receipt time and the raw payload."""

    topic: str
    t_recv_ns: int
    payload: bytes


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


class SessionWriter:
    """Append-only writer of a session directory.

    Parameters
    ----------
    path : path-like
        Session directory; created if missing.  An existing session is
        continued: its streams are appended to and its metadata kept.
    rate_hz : float
        Studio rate recorded in ``session.toml``.
    studio : dict, optional
        The studio config used (``StudioConfig.to_dict()``), stored as ``[studio]``.
    calibration : path-like, optional
        A calibration file to copy into the session.
    fsync_interval_s : float
        Longest time between fsyncs of the stream files (0 = every record).
    """

    def __init__(self, path, rate_hz: float = 60.0, studio: dict | None = None,
                 calibration=None, fsync_interval_s: float = 1.0, extra: dict | None = None):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        meta_path = self.path / SESSION_FILE
        if meta_path.exists():
            try:
                self.meta = tomllib.loads(meta_path.read_text())
            except tomllib.TOMLDecodeError as e:
                raise InputError(f"{meta_path}: not valid TOML: {e}") from None
        else:
            self.meta = {"created": datetime.now(timezone.utc).replace(microsecond=0),
                         "rate_hz": float(rate_hz), "streams": []}
        self.meta.setdefault("streams", [])
        self.meta.setdefault("rate_hz", float(rate_hz))
        if studio is not None:
            self.meta["studio"] = _toml_safe(studio)
        if extra:
            self.meta.update(_toml_safe(extra))
        if calibration is not None:
            cal = Path(calibration)
            if not cal.is_file():
                raise InputError(f"calibration file {cal} does not exist")
            dest = self.path / "calibration.toml"
            if cal.resolve() != dest.resolve():
                shutil.copyfile(cal, dest)
            self.meta["calibration"] = dest.name
        self._files: dict[str, object] = {}
        self._fsync_interval = fsync_interval_s
        self._last_sync = time.monotonic()
        self.records_written = 0
        self._write_meta()

    def _write_meta(self) -> None:
        _atomic_write(self.path / SESSION_FILE, tomli_w.dumps(self.meta))

    def add_stream(self, topic: str) -> None:
        """Declare a topic (creating its empty stream file)."""
        if topic in self._files:
            return
        fname = stream_filename(topic)
        self._files[topic] = open(self.path / fname, "ab", buffering=0)
        if topic not in self.meta["streams"]:
            self.meta["streams"].append(topic)
            self._write_meta()

    def write(self, topic: str, payload: bytes, t_recv_ns: int | None = None) -> None:
        """Append one record (a single write system call)."""
        if topic not in self._files:
            self.add_stream(topic)
        rec = msgpack.packb([topic, now_ns() if t_recv_ns is None else int(t_recv_ns),
                             bytes(payload)], use_bin_type=True)
        self._files[topic].write(rec)
        self.records_written += 1
        if self._fsync_interval <= 0 or time.monotonic() - self._last_sync > self._fsync_interval:
            self.sync()

    def sync(self) -> None:
        for f in self._files.values():
            os.fsync(f.fileno())
        self._last_sync = time.monotonic()

    def set_meta(self, **kw) -> None:
        self.meta.update(_toml_safe(kw))
        self._write_meta()

    def close(self) -> None:
        for f in self._files.values():
            try:
                os.fsync(f.fileno())
            finally:
                f.close()
        self._files.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _toml_safe(obj):
    if isinstance(obj, dict):
        return {str(k): _toml_safe(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, (list, tuple)):
        return [_toml_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


@dataclass
class StreamIndex:
    """Receipt times and byte offsets of one stream's records."""

    topic: str
    t_recv_ns: np.ndarray
    offsets: np.ndarray
    truncated_bytes: int = 0
    bad_records: int = 0


class SessionReader:
    """Reader of a session directory.

    Tolerates a truncated last record in any stream (``truncated`` counts the
    bytes ignored per topic) and records that are not ``[str, int, bin]``
    (``bad_records``).  Unknown ``session.toml`` keys are kept in ``meta``.
    """

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.is_dir():
            raise InputError(f"session {self.path} is not a directory")
        meta_path = self.path / SESSION_FILE
        if not meta_path.is_file():
            raise InputError(f"session {self.path} has no {SESSION_FILE}")
        try:
            self.meta = tomllib.loads(meta_path.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise InputError(f"{meta_path}: not valid TOML: {e}") from None
        self.rate_hz = float(self.meta.get("rate_hz", 60.0))
        self._files: dict[str, Path] = {}
        for topic in self.meta.get("streams", []):
            p = self.path / stream_filename(topic)
            if p.exists():
                self._files[topic] = p
        for p in sorted(self.path.glob("*" + STREAM_SUFFIX)):  # streams not listed (crash)
            topic = p.name[: -len(STREAM_SUFFIX)].replace(".", "/", 1)
            if topic not in self._files and p not in self._files.values():
                self._files[topic] = p
        self.truncated: dict[str, int] = {}
        self.bad_records: dict[str, int] = {}
        self.rejected: dict[str, int] = {}
        self._index: dict[str, StreamIndex] = {}

    @property
    def topics(self) -> list[str]:
        return list(self._files)

    @property
    def calibration_path(self) -> Path | None:
        name = self.meta.get("calibration")
        return self.path / name if name else None

    @property
    def studio(self) -> dict | None:
        return self.meta.get("studio")

    def topics_of(self, kind: str) -> list[str]:
        return [t for t in self._files if t.split("/", 1)[0] == kind]

    def _iter_file(self, topic: str, with_offsets: bool = False) -> Iterator:
        path = self._files[topic]
        size = path.stat().st_size
        bad = 0
        with open(path, "rb") as f:
            unpacker = msgpack.Unpacker(f, raw=False, max_buffer_size=256 * 1024 * 1024)
            offset = 0
            while True:
                try:
                    rec = unpacker.unpack()
                except msgpack.OutOfData:
                    break
                except (msgpack.FormatError, msgpack.StackError, ValueError):
                    # garbage in the middle of a stream: nothing after it can be framed
                    bad += 1
                    break
                nxt = unpacker.tell()
                if (isinstance(rec, (list, tuple)) and len(rec) == 3 and isinstance(rec[0], str)
                        and type(rec[1]) is int and isinstance(rec[2], bytes)):
                    r = Record(rec[0], rec[1], rec[2])
                    yield (r, offset) if with_offsets else r
                else:
                    bad += 1
                offset = nxt
        self.truncated[topic] = size - offset if offset < size else 0
        self.bad_records[topic] = bad

    def records(self, topics: Iterable[str] | str | None = None) -> Iterator[Record]:
        """Records of the given topics (all by default), merged in receipt-time order."""
        if isinstance(topics, str):
            topics = [topics]
        topics = list(self._files) if topics is None else list(topics)
        for t in topics:
            if t not in self._files:
                raise InputError(f"session {self.path} has no stream {t!r} (has {self.topics})")
        if len(topics) == 1:
            yield from self._iter_file(topics[0])
            return
        yield from heapq.merge(*(self._iter_file(t) for t in topics), key=lambda r: r.t_recv_ns)

    def messages(self, topic: str, expect_kind: str | None = None) -> Iterator[dict]:
        """Decoded, validated messages of a topic; invalid ones are counted in ``rejected``."""
        self.rejected.setdefault(topic, 0)
        for r in self.records(topic):
            try:
                yield decode(r.payload, expect_kind)
            except MessageError:
                self.rejected[topic] += 1

    def index(self, topic: str) -> StreamIndex:
        """Receipt times and offsets of a topic's records (cached)."""
        if topic not in self._index:
            ts, offs = [], []
            for r, off in self._iter_file(topic, with_offsets=True):
                ts.append(r.t_recv_ns)
                offs.append(off)
            self._index[topic] = StreamIndex(topic, np.asarray(ts, np.int64),
                                             np.asarray(offs, np.int64),
                                             self.truncated.get(topic, 0),
                                             self.bad_records.get(topic, 0))
        return self._index[topic]

    def records_between(self, topic: str, t0_ns: int, t1_ns: int) -> list[Record]:
        """Records of ``topic`` received in [t0_ns, t1_ns)."""
        idx = self.index(topic)
        i0, i1 = np.searchsorted(idx.t_recv_ns, [t0_ns, t1_ns])
        if i0 >= i1:
            return []
        out = []
        with open(self._files[topic], "rb") as f:
            f.seek(int(idx.offsets[i0]))
            unpacker = msgpack.Unpacker(f, raw=False)
            for _ in range(i1 - i0):
                rec = unpacker.unpack()
                out.append(Record(rec[0], rec[1], rec[2]))
        return out

    def last_message(self, topic: str) -> dict | None:
        """The last valid message of a topic, or None."""
        last = None
        if topic in self._files:
            for m in self.messages(topic):
                last = m
        return last


def replay_records(records: Iterable[Record], send: Callable[[str, bytes], None],
                   speed: float | None = 1.0, stop=None, clock=time.monotonic,
                   sleep=time.sleep) -> int:
    """Send records through ``send(topic, payload)`` with their original timing.

    Parameters
    ----------
    speed : float or None
        1.0 replays in real time, 2.0 twice as fast; None (``max``) as fast as possible.
    stop : threading.Event, optional
        Ends the replay early when set.

    Returns
    -------
    int
        Number of records sent.
    """
    n = 0
    t0_rec = None
    t0 = clock()
    for r in records:
        if stop is not None and stop.is_set():
            break
        if speed is not None:
            if t0_rec is None:
                t0_rec = r.t_recv_ns
            due = t0 + (r.t_recv_ns - t0_rec) * 1e-9 / speed
            wait = due - clock()
            if wait > 0:
                if stop is not None:
                    if stop.wait(wait):
                        break
                else:
                    sleep(wait)
        send(r.topic, r.payload)
        n += 1
    return n
