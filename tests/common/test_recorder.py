"""The recorder: validation and counting in-process; real processes for SIGTERM and SIGKILL."""
from __future__ import annotations

import signal
import threading
import time

import msgpack
import numpy as np
import pytest

from common.commands import wait_for_subscribers
from common.config import load_config
from common.messages import decode, encode
from common.recorder import MAX_STREAMS, Recorder
from common.sessions import SessionReader
from common.transport import Publisher, Subscriber


def dots(cam, seq, n=4):
    return encode("dots", f"capture-{cam}", seq, time.time_ns(), cam=cam, frame=seq, width=640,
                  height=480, dots=np.full((n, 3), seq % 500, "f4"), dropped=0, trigger=-1)


def status_msgs(sub, timeout_s=0.0):
    """Every status message waiting on ``sub`` (waiting up to timeout_s for the first)."""
    out = []
    r = sub.recv(timeout_s * 1000)
    while r is not None:
        out.append(msgpack.unpackb(r[1], raw=False))
        decode(r[1], "status")
        r = sub.recv(0)
    return out


class Sender(threading.Thread):
    """Publishes dots on every camera of a config at ``rate_hz`` until stopped."""

    def __init__(self, cfg, rate_hz=400.0):
        super().__init__(daemon=True)
        self.pubs = {c.id: Publisher(c.publish) for c in cfg.cameras}
        self.rate_hz = rate_hz
        self.stop = threading.Event()
        self.sent = 0
        self.payloads = {f"dots/{c}": [] for c in self.pubs}

    def run(self):
        seq = 0
        t0 = time.monotonic()
        while not self.stop.is_set():
            for cam, p in self.pubs.items():
                payload = dots(cam, seq)
                self.payloads[f"dots/{cam}"].append(payload)
                p.send(f"dots/{cam}", payload)
            seq += 1
            self.sent = seq
            delay = t0 + seq / self.rate_hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def close(self):
        self.stop.set()
        self.join(5)
        for p in self.pubs.values():
            p.close()


def test_handle_validates_counts_and_records(tmp_path, make_studio):
    cfg = load_config(make_studio())
    rec = Recorder(cfg, tmp_path / "S", heartbeat_interval_s=0.0)
    try:
        assert rec.handle("dots/cam1", dots("cam1", 0))
        assert rec.handle("dots/cam1", dots("cam1", 3))  # a gap of 2
        assert not rec.handle("dots/cam1", b"\xc1garbage")
        assert not rec.handle("dots/cam2", dots("cam1", 4))  # camera does not match the topic
        assert not rec.handle("markers/cam1", dots("cam1", 5))  # kind does not match the topic
        assert not rec.handle("dots/../../etc", dots("cam1", 6))  # not a file-safe topic
        assert not rec.handle("dots", dots("cam1", 7))
        s = rec.summary()
        assert (s["accepted"], s["recorded"], s["rejected"], s["lost"]) == (2, 2, 5, 2)
        assert s["rejected_by_reason"] == {"msgpack": 1, "value": 1, "kind": 1, "topic": 2}
        assert s["streams"] == ["dots/cam1"]
        payload = (rec._update_extra(), rec.hb.payload())[1]
        m = msgpack.unpackb(payload, raw=False)
        assert decode(payload, "status")["rejected"] == 5 and m["accepted"] == 2
        assert m["rejected_by_reason"]["topic"] == 2 and m["src"] == "recorder"
    finally:
        rec.close()
    r = SessionReader(tmp_path / "S")
    assert [m["seq"] for m in r.messages("dots/cam1")] == [0, 3]
    assert r.meta["studio"]["studio"]["name"] == "test"


def test_stream_count_is_bounded(tmp_path, make_studio):
    cfg = load_config(make_studio())
    rec = Recorder(cfg, tmp_path / "S")
    try:
        for i in range(MAX_STREAMS):
            assert rec.handle(f"dots/c{i}", dots(f"c{i}", 0))
        assert not rec.handle("dots/one-too-many", dots("one-too-many", 0))
        assert rec.handle("dots/c0", dots("c0", 1))  # known streams go on
    finally:
        rec.close()


def test_status_port_in_use_is_an_error(tmp_path, make_studio):
    cfg = load_config(make_studio())
    with Publisher(cfg.studio.recorder_publish):
        with pytest.raises(OSError):
            Recorder(cfg, tmp_path / "S")


def start_recording(spawn_cli, cfg_path, out, wait_until, seconds=None):
    cfg = load_config(cfg_path)
    status = Subscriber(cfg.studio.recorder_publish, ("status/recorder",))
    args = ["record", "--config", cfg_path, "--out", out]
    if seconds:
        args += ["--seconds", seconds]
    proc = spawn_cli(*args)
    first = wait_until(lambda: status_msgs(status, 0.1) or proc.poll() is not None, 30,
                       what="the recorder's first heartbeat")
    assert proc.poll() is None, proc.stderr.read()
    assert first[-1]["state"] == "recording"
    return cfg, proc, status


def test_sigterm_closes_cleanly(tmp_path, make_studio, spawn_cli, wait_until):
    cfg_path = make_studio()
    cfg, proc, status = start_recording(spawn_cli, cfg_path, tmp_path / "S", wait_until)
    snd = Sender(cfg, 200)
    try:
        assert wait_for_subscribers(list(snd.pubs.values()), 10)
        snd.start()
        wait_until(lambda: any(m.get("recorded", 0) >= 100 for m in status_msgs(status, 0.2)),
                   20, what="100 recorded messages")
    finally:
        snd.close()
    time.sleep(0.3)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, err
    assert "recorded" in out
    r = SessionReader(tmp_path / "S")
    assert sorted(r.topics) == ["dots/cam1", "dots/cam2"]
    for t in r.topics:
        assert [m["seq"] for m in r.messages(t)] == list(range(snd.sent))
        assert r.truncated[t] == 0
    final = [m for m in status_msgs(status, 0.5) if m["state"] == "stopped"]
    status.close()
    assert final and final[-1]["recorded"] == 2 * snd.sent


def test_sigkill_loses_at_most_the_record_in_flight(tmp_path, make_studio, spawn_cli,
                                                    wait_until):
    cfg_path = make_studio()
    cfg, proc, status = start_recording(spawn_cli, cfg_path, tmp_path / "S", wait_until)
    snd = Sender(cfg, 500)
    try:
        assert wait_for_subscribers(list(snd.pubs.values()), 10)
        snd.start()
        seen = wait_until(lambda: [m for m in status_msgs(status, 0.2)
                                   if m.get("recorded", 0) >= 600], 30,
                          what="600 recorded messages")
        reported = seen[-1]["recorded"]
        proc.send_signal(signal.SIGKILL)  # mid-session, while messages keep coming
        proc.wait(10)
    finally:
        snd.close()
        status.close()
    assert proc.returncode == -signal.SIGKILL
    r = SessionReader(tmp_path / "S")
    assert sorted(r.topics) == ["dots/cam1", "dots/cam2"]
    total = 0
    for t in r.topics:
        recs = list(r.records(t))
        seqs = [m["seq"] for m in r.messages(t, "dots")]
        assert r.rejected[t] == 0 and r.bad_records[t] == 0
        assert len(seqs) == len(recs)
        assert seqs == list(range(len(seqs))), "a recorded stream must be a gap-free prefix"
        assert [x.payload for x in recs] == snd.payloads[t][: len(recs)]
        assert r.truncated[t] < len(recs[-1].payload) + 64  # at most one partial record
        total += len(seqs)
    # everything the recorder had reported as written before the kill reads back
    assert total >= reported
    assert total <= 2 * snd.sent
