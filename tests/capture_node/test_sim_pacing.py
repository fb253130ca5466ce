"""A paced sim: camera behaves like a real one: a reader that falls behind loses the oldest frames."""
import time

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


def test_paced_sim_gives_way_before_rendering_the_next_frame(monkeypatch):
    """A paced sim: camera yields the CPU before it renders (the render stands in for the
    camera's own work): the threads the last send woke go first, also under SCHED_FIFO."""
    import capture_node.sources as sources

    calls = []
    src = open_source("sim:builtin:walk?seconds=3&epoch_ns=%d" % time.time_ns(), camera="cam1",
                      paced=True)
    monkeypatch.setattr(sources, "_yield", lambda: calls.append(time.monotonic()))
    frames = [src.read() for _ in range(4)]
    assert [f.index for f in frames] == list(range(frames[0].index, frames[0].index + 4))
    assert len(calls) == 3  # before each render after the first frame's
    offline = open_source("sim:builtin:walk?seconds=3", camera="cam1", paced=False)
    offline.read(), offline.read()
    assert len(calls) == 3  # offline (lumocap detect) frames come as fast as they render
