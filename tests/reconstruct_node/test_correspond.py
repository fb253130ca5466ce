"""Grouper bookkeeping: the segment table's id-indexed arrays the kernels read."""
from __future__ import annotations

import numpy as np

from reconstruct_node.correspond import SegmentTable


def test_segment_table_arrays_follow_the_dicts():
    rng = np.random.default_rng(3)
    tab = SegmentTable()
    next_id, live = 0, {0: [], 1: []}
    for t in range(200):
        for cam in (0, 1):
            keep = [s for s in live[cam] if rng.random() < 0.9]  # some segments end
            new = list(range(next_id, next_id + int(rng.integers(0, 4))))
            next_id += len(new)
            live[cam] = keep + new
            sids = np.array(rng.permutation(live[cam]), np.int64)
            tab.add(t, cam, sids, rng.normal(size=(len(sids), 2)), rng.normal(size=(len(sids), 3)))
        if t == 120:
            tab.forget_before(100)
    assert next_id > 64  # the arrays grew
    for s in tab.t0:
        assert tab.cam_a[s] == tab.cam[s]
        assert tab.t0_a[s] == tab.t0[s]
        assert tab.n_a[s] == len(tab.dirs[s])
        assert tab.t0_a[s] + tab.n_a[s] - 1 == tab.t1(s)
