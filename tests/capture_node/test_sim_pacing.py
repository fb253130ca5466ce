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
