"""A paced sim: camera behaves like a real one: a reader that falls behind loses the oldest frames."""
import time

import pytest

from capture_node.sources import BUFFERS, open_source


def test_late_reader_loses_oldest_frames_and_counts_them():
    src = open_source("sim:builtin:walk?seconds=3&epoch_ns=%d" % time.time_ns(), camera="cam1",
                      paced=True)
    first = src.read()
    time.sleep(0.25)  # 15 frames at 60 Hz
    late = src.read()
    gap = late.index - first.index - 1
    assert gap >= 15 - BUFFERS - 2, gap
    assert late.dropped == gap
    nxt = src.read()  # caught up: the next frame follows without loss
    assert nxt.index == late.index + 1 and nxt.dropped == 0


def test_epoch_aligns_frame_counters_across_cameras():
    epoch = time.time_ns() - int(0.5e9)  # the scene started half a second ago
    a = open_source(f"sim:builtin:walk?seconds=3&epoch_ns={epoch}", camera="cam1", paced=True)
    b = open_source(f"sim:builtin:walk?seconds=3&epoch_ns={epoch}", camera="cam3", paced=True)
    fa, fb = a.read(), b.read()
    assert abs(fa.index - fb.index) <= 2 and fa.index >= 25
    # the same index is the same instant for every camera
    assert (fa.t_ns - epoch) == round(fa.index / 60 * 1e9)


def test_paced_sim_gives_way_when_it_renders_right_after_the_send(monkeypatch):
    """A paced sim: camera that has no quiet time left before its next frame (here: a lead
    longer than the period) yields the CPU before it renders (the render stands in for the
    camera's own work): the threads the last send woke go first, also under SCHED_FIFO.
    With the default lead it sleeps to the lead time instead."""
    import capture_node.sources as sources

    calls = []
    monkeypatch.setattr(sources, "_yield", lambda: calls.append(time.monotonic()))
    monkeypatch.setattr(sources, "RENDER_LEAD_MIN_S", 1.0)
    src = open_source("sim:builtin:walk?seconds=3&epoch_ns=%d" % time.time_ns(), camera="cam1",
                      paced=True)
    frames = [src.read() for _ in range(4)]
    assert [f.index for f in frames] == list(range(frames[0].index, frames[0].index + 4))
    assert len(calls) == 3 and src.renders_early == 0  # before each render after the first
    monkeypatch.setattr(sources, "RENDER_LEAD_MIN_S", 0.002)
    src = open_source("sim:builtin:walk?seconds=3&epoch_ns=%d" % time.time_ns(), camera="cam1",
                      paced=True)
    frames = [src.read() for _ in range(4)]
    assert [f.index for f in frames] == list(range(frames[0].index, frames[0].index + 4))
    # each render after the first either waits for its lead time or gives way (a slow first
    # render makes the lead long for a while: the fake-clock tests below pin the timing)
    assert len(calls) - 3 + src.renders_early == 3
    n = len(calls)
    offline = open_source("sim:builtin:walk?seconds=3", camera="cam1", paced=False)
    offline.read(), offline.read()
    assert len(calls) == n  # offline (lumocap detect) frames come as fast as they render


def test_paced_sim_without_epoch_keeps_going():
    """A paced sim: camera without a studio epoch (its clock starts at its first frame) goes on
    frame after frame (it ended after its first frame before: the loss of the oldest frames
    took its times for epoch times)."""
    src = open_source("sim:builtin:walk?seconds=3", camera="cam1", paced=True)
    frames = [src.read() for _ in range(5)]
    assert all(f is not None for f in frames), src.state
    assert [f.index for f in frames] == list(range(5))
    assert all(f.dropped == 0 for f in frames[1:])
    assert frames[4].t_ns - frames[0].t_ns == round(4e9 / 60, -1) or \
        abs(frames[4].t_ns - frames[0].t_ns - 4e9 / 60) <= 2


class _FakeTime:
    """A clock (ns) that only sleeps and renders move; every sleep is recorded."""

    def __init__(self, t_ns: int):
        self.t = int(t_ns)
        self.sleeps = []

    def clock_ns(self) -> int:
        return self.t

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.t += int(round(s * 1e9))


class _FakeSim:
    """Stands in for common.sim.frames.SimFrameSource under a fake clock: frame k is due at
    epoch + k / rate; rendering it takes ``render_ms(k)`` of the fake clock and is logged."""

    def __init__(self, clock: _FakeTime, epoch_ns: int, rate: float, render_ms, k0: int = 0):
        self.clock, self.t0_ns, self.rate_hz, self.render_ms = clock, epoch_ns, rate, render_ms
        self.epoch_ns = epoch_ns
        self.skip_to = None
        self.k0 = k0
        self.renders = []  # (k, start ns, end ns)

    def __iter__(self):
        import numpy as np

        k = self.k0
        while True:
            if self.skip_to is not None:
                k, self.skip_to = max(k, self.skip_to), None
            t0 = self.clock.t
            self.clock.t += int(self.render_ms(k) * 1e6)
            self.renders.append((k, t0, self.clock.t))
            yield k, self.t0_ns + int(round(k / self.rate_hz * 1e9)), np.zeros((4, 4), np.uint8)
            k += 1


def _fake_source(monkeypatch, rate, render_ms):
    import capture_node.sources as sources

    clock = _FakeTime(10**12)
    src = open_source(f"sim:builtin:walk?seconds=3&rate={rate:g}&epoch_ns={clock.t}",
                      camera="cam1", paced=True)
    src.clock_ns, src.sleep = clock.clock_ns, clock.sleep
    src.sim = _FakeSim(clock, clock.t, rate, render_ms)
    src._it = iter(src.sim)
    yields = []
    monkeypatch.setattr(sources, "_yield", lambda: yields.append(clock.t))
    return src, clock, yields


def _run(src, clock, n, work_ms):
    """Read n frames, each followed by work_ms of the node's own work (detect, send)."""
    out = []
    for _ in range(n):
        f = src.read()
        out.append((f, clock.t))  # the frame and when it was in hand
        clock.t += int(work_ms * 1e6)
    return out


@pytest.mark.parametrize("rate", [60.0, 120.0, 240.0])
def test_paced_sim_renders_its_next_frame_the_lead_time_before_it_is_due(monkeypatch, rate):
    """Fake clock: each render (0.3 ms) starts RENDER_LEAD_MIN_S (2 ms, more than 3 renders)
    before its frame is due, not right after the last send; every frame is in hand at its due
    time, none is lost, and the source does not yield when it can sleep instead."""
    from capture_node.sources import RENDER_LEAD_MIN_S

    src, clock, yields = _fake_source(monkeypatch, rate, lambda k: 0.3)
    out = _run(src, clock, 40, work_ms=0.5)
    epoch = src.sim.t0_ns
    due = [epoch + round(k * 1e9 / rate) for k in range(40)]
    assert [f.index for f, _ in out] == list(range(40))
    assert [f.dropped for f, _ in out] == [0] * 40
    assert [f.t_ns for f, _ in out] == due
    # the first frame is rendered when the source starts (at its due time here); every later
    # one is in hand at its due time: its render was done before
    assert [t for _, t in out[1:]] == due[1:]
    for k, start, end in src.sim.renders[1:]:
        assert start == pytest.approx(due[k] - RENDER_LEAD_MIN_S * 1e9, abs=2)
        assert end <= due[k]
    assert src.renders_early == 39 and yields == []


def test_paced_sim_lead_follows_slow_renders_and_never_drops_for_them(monkeypatch):
    """Fake clock, 60 Hz: a render that takes 3 ms once (the lead is 2 ms) makes that frame
    1 ms late, not lost; the lead then covers 3 x the slowest render (9 ms) and the next frames
    are on time again; renders of 8 ms (a lead longer than the period) start right after the
    last send (yielding first) and their frames are still on time."""
    from capture_node.sources import RENDER_LEAD_FACTOR, RENDER_WINDOW

    render = {10: 3.0}
    src, clock, yields = _fake_source(monkeypatch, 60.0, lambda k: render.get(k, 0.3))
    out = _run(src, clock, 20, work_ms=0.5)
    epoch = src.sim.t0_ns
    due = [epoch + round(k * 1e9 / 60) for k in range(20)]
    assert [f.index for f, _ in out] == list(range(20))
    assert all(f.dropped == 0 for f, _ in out)
    late = {k: t - due[k] for k, (f, t) in enumerate(out) if t != due[k] and k > 0}
    assert late == {10: 1_000_000}  # 3 ms render started 2 ms before: 1 ms late
    assert src.render_lead_s == pytest.approx(RENDER_LEAD_FACTOR * 3e-3)
    starts = {k: s for k, s, _ in src.sim.renders}
    assert starts[11] == pytest.approx(due[11] - 9_000_000, abs=2)
    assert starts[15] == pytest.approx(due[15] - 9_000_000, abs=2)
    # a full window of renders later the slow one is forgotten: back to 2 ms
    out = _run(src, clock, RENDER_WINDOW + 2, work_ms=0.5)
    assert src.render_lead_s == pytest.approx(0.002)
    # renders of 8 ms: a 24 ms lead, longer than the period: right after the send
    render.update({k: 8.0 for k in range(0, 10**6)})
    n0 = len(yields)
    out = _run(src, clock, 10, work_ms=0.5)
    assert [f.dropped for f, _ in out] == [0] * 10
    first = out[0][0].index
    assert [f.index for f, _ in out] == list(range(first, first + 10))
    assert all(t == f.t_ns for f, t in out[2:])  # on time once the lead is long
    assert len(yields) - n0 >= 8


def test_paced_sim_late_reader_keeps_the_buffers_semantics_under_a_fake_clock(monkeypatch):
    """Fake clock: a reader 10 frames late gets the newest BUFFERS frames (the oldest of them
    first, dropped = the frames lost), then the rest in order as they are due."""
    src, clock, _ = _fake_source(monkeypatch, 60.0, lambda k: 0.3)
    _run(src, clock, 3, work_ms=0.5)
    clock.t += int(10.2 / 60 * 1e9)  # the node stalls 10 periods
    f = src.read()
    # frames 3..12 came due while it stalled (frame 2 was in hand): it keeps 9..12
    assert f.index == 12 - BUFFERS + 1 and f.dropped == f.index - 3
    nxt = [src.read() for _ in range(BUFFERS)]
    assert [g.index for g in nxt] == list(range(f.index + 1, f.index + 1 + BUFFERS))
    assert all(g.dropped == 0 for g in nxt)
