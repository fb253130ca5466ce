"""common.sessions: append-only writer, tolerant reader, replay timing."""
from __future__ import annotations

import datetime
import threading
import tomllib

import msgpack
import numpy as np
import pytest

from common.errors import InputError
from common.messages import encode
from common.sessions import (Record, SessionReader, SessionWriter, replay_records,
                             stream_filename)

T0 = 1_700_000_000_000_000_000


def dots(cam: str, seq: int, n: int = 3) -> bytes:
    return encode("dots", f"capture-{cam}", seq, T0 + seq * 16_666_667, cam=cam, frame=100 + seq,
                  width=640, height=480, dots=np.full((n, 3), seq, "f4"), dropped=0, trigger=-1)


def write_session(path, n=10, cams=("cam1", "cam2"), **kw):
    with SessionWriter(path, rate_hz=60.0, **kw) as w:
        for i in range(n):
            for j, c in enumerate(cams):
                w.write(f"dots/{c}", dots(c, i), T0 + i * 16_666_667 + j * 1000)
    return path


def test_stream_filename():
    assert stream_filename("dots/cam1") == "dots.cam1.msgpack"
    assert stream_filename("markers/lab") == "markers.lab.msgpack"
    for bad in ("", "../x", ".hidden", "a\x00b"):
        with pytest.raises(ValueError):
            stream_filename(bad)


def test_layout_and_metadata(tmp_path):
    cal = tmp_path / "cal.toml"
    cal.write_text('units = "m"\n')
    s = tmp_path / "S"
    write_session(s, 3, studio={"studio": {"name": "lab", "rate_hz": 60.0}}, calibration=cal)
    assert sorted(p.name for p in s.iterdir()) == ["calibration.toml", "dots.cam1.msgpack",
                                                    "dots.cam2.msgpack", "session.toml"]
    meta = tomllib.loads((s / "session.toml").read_text())
    assert isinstance(meta["created"], datetime.datetime)
    assert meta["rate_hz"] == 60.0 and meta["streams"] == ["dots/cam1", "dots/cam2"]
    assert meta["calibration"] == "calibration.toml" and meta["studio"]["studio"]["name"] == "lab"
    # plain concatenated [topic, t_recv_ns, bin] records, no length prefix
    recs = list(msgpack.Unpacker(open(s / "dots.cam1.msgpack", "rb"), raw=False))
    assert len(recs) == 3 and recs[0][0] == "dots/cam1" and isinstance(recs[0][2], bytes)
    assert recs[1][1] == T0 + 16_666_667


def test_reader_round_trip_and_merge_order(tmp_path):
    s = write_session(tmp_path / "S", 10)
    r = SessionReader(s)
    assert r.topics == ["dots/cam1", "dots/cam2"] and r.rate_hz == 60.0
    allr = list(r.records())
    assert len(allr) == 20 and all(isinstance(x, Record) for x in allr)
    ts = [x.t_recv_ns for x in allr]
    assert ts == sorted(ts)
    assert [x.topic for x in allr[:4]] == ["dots/cam1", "dots/cam2", "dots/cam1", "dots/cam2"]
    msgs = list(r.messages("dots/cam2", "dots"))
    assert [m["seq"] for m in msgs] == list(range(10)) and msgs[4]["dots"][0, 0] == 4
    assert r.last_message("dots/cam1")["seq"] == 9
    with pytest.raises(InputError, match="no stream"):
        list(r.records("dots/cam9"))


def test_index_and_time_window(tmp_path):
    s = write_session(tmp_path / "S", 10)
    r = SessionReader(s)
    idx = r.index("dots/cam1")
    assert len(idx.t_recv_ns) == 10 and idx.offsets[0] == 0
    got = r.records_between("dots/cam1", T0 + 2 * 16_666_667, T0 + 5 * 16_666_667)
    assert [msgpack.unpackb(g.payload)["seq"] for g in got] == [2, 3, 4]
    assert r.records_between("dots/cam1", T0 - 10, T0 - 5) == []


@pytest.mark.parametrize("cut", [1, 7, 30])
def test_truncated_tail_is_ignored(tmp_path, cut):
    s = write_session(tmp_path / "S", 10)
    f = s / "dots.cam1.msgpack"
    data = f.read_bytes()
    f.write_bytes(data[:-cut])
    r = SessionReader(s)
    got = list(r.records("dots/cam1"))
    assert len(got) == 9 and r.truncated["dots/cam1"] > 0
    assert len(list(r.records())) == 19


def test_invalid_records_and_messages_are_counted(tmp_path):
    s = tmp_path / "S"
    with SessionWriter(s) as w:
        w.write("dots/cam1", dots("cam1", 0), T0)
        w.write("dots/cam1", b"\x93not a message", T0 + 1)  # recorded but invalid
        w.write("dots/cam1", dots("cam1", 1), T0 + 2)
    with open(s / "dots.cam1.msgpack", "ab") as f:
        f.write(msgpack.packb([1, 2, 3]))  # not [str, int, bin]
        f.write(msgpack.packb(["dots/cam1", T0 + 3, dots("cam1", 2)], use_bin_type=True))
    r = SessionReader(s)
    assert len(list(r.records())) == 4 and r.bad_records["dots/cam1"] == 1
    assert [m["seq"] for m in r.messages("dots/cam1")] == [0, 1, 2]
    assert r.rejected["dots/cam1"] == 1


def test_existing_session_is_continued(tmp_path):
    s = write_session(tmp_path / "S", 3, cams=("cam1",))
    created = tomllib.loads((s / "session.toml").read_text())["created"]
    with SessionWriter(s) as w:
        w.write("dots/cam1", dots("cam1", 3), T0 + 10**9)
        w.write("markers/lab", encode("status", "x", 0, 0, role="r", state="s", rate_hz=0.0,
                                      latency_p50_ms=0.0, latency_p99_ms=0.0, dropped=0,
                                      rejected=0, errors=0, version="1"), T0 + 10**9)
    r = SessionReader(s)
    assert r.meta["created"] == created
    assert r.topics == ["dots/cam1", "markers/lab"]
    assert [m["seq"] for m in r.messages("dots/cam1")] == [0, 1, 2, 3]


def test_unlisted_stream_file_is_found(tmp_path):
    s = write_session(tmp_path / "S", 2, cams=("cam1",))
    (s / "dots.cam7.msgpack").write_bytes(
        msgpack.packb(["dots/cam7", T0, dots("cam7", 0)], use_bin_type=True))
    assert "dots/cam7" in SessionReader(s).topics


def test_reader_errors(tmp_path):
    with pytest.raises(InputError, match="not a directory"):
        SessionReader(tmp_path / "missing")
    (tmp_path / "E").mkdir()
    with pytest.raises(InputError, match="session.toml"):
        SessionReader(tmp_path / "E")
    (tmp_path / "E" / "session.toml").write_text("streams = [")
    with pytest.raises(InputError, match="not valid TOML"):
        SessionReader(tmp_path / "E")
    with pytest.raises(InputError, match="does not exist"):
        SessionWriter(tmp_path / "W", calibration=tmp_path / "nope.toml")


class FakeClock:
    def __init__(self):
        self.t = 100.0
        self.sleeps = []

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.sleeps.append(dt)
        self.t += dt


def recs(times_ms):
    return [Record("dots/c", T0 + int(t * 1e6), b"%d" % i) for i, t in enumerate(times_ms)]


def test_replay_keeps_original_timing():
    clk = FakeClock()
    sent = []
    n = replay_records(recs([0, 10, 30, 30, 100]), lambda t, p: sent.append((clk.t, p)),
                       speed=1.0, clock=clk, sleep=clk.sleep)
    assert n == 5
    np.testing.assert_allclose([t - 100.0 for t, _ in sent], [0, 0.01, 0.03, 0.03, 0.1])
    clk2 = FakeClock()
    sent2 = []
    replay_records(recs([0, 10, 30, 30, 100]), lambda t, p: sent2.append(clk2.t), speed=2.0,
                   clock=clk2, sleep=clk2.sleep)
    np.testing.assert_allclose(np.array(sent2) - 100.0, [0, 0.005, 0.015, 0.015, 0.05])


def test_replay_max_speed_never_sleeps_and_stop_ends_it():
    clk = FakeClock()
    sent = []
    assert replay_records(recs(range(0, 1000, 10)), lambda t, p: sent.append(p), speed=None,
                          clock=clk, sleep=clk.sleep) == 100
    assert clk.sleeps == [] and len(sent) == 100
    stop = threading.Event()
    out = []

    def send(t, p):
        out.append(p)
        if len(out) == 3:
            stop.set()

    assert replay_records(recs(range(10)), send, speed=None, stop=stop) == 3
