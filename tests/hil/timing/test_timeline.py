"""hil.timing.timeline: cyclictest's samples placed on our clock and trimmed to our window."""

from __future__ import annotations

import dataclasses

import numpy as np

from hil.timing import timeline
from hil.timing.cyclictest import CyclictestResult

MS = 1_000_000


def test_cyclictest_grid_follows_its_skip_policy_and_gaps() -> None:
    I = 10 * MS
    # a wake 25 ms late moves the next deadline 3 on; cycles 3 and 4 were not printed
    res = CyclictestResult(I, np.array([100, 25 * MS, 50, 70], np.int64),
                           cycle_index=np.array([0, 1, 2, 5], np.int64))  # fmt: skip
    assert timeline.cyclictest_grid(res).tolist() == [0, 1, 4, 7]
    # exactly one period late: the next deadline (== now) is not skipped
    res = CyclictestResult(I, np.array([I, 0], np.int64), cycle_index=np.array([0, 1]))
    assert timeline.cyclictest_grid(res).tolist() == [0, 1]


def test_cyclictest_trimmed_to_our_window_on_our_clock() -> None:
    I = 10 * MS
    lat = np.full(100, 1000, np.int64)
    lat[40] = 35 * MS  # skips 3 deadlines after sample 40
    started = 1_000 * MS
    # the last deadline is started + I + (99 + 3) * I; stopped 2 ms after it
    stopped = started + I + 102 * I + 2 * MS
    res = CyclictestResult(I, lat, cycles=100, cycle_index=np.arange(100, dtype=np.int64),
                           started_ns=started, stopped_ns=stopped)  # fmt: skip
    placed = timeline.cyclictest_deadlines(res)
    assert placed is not None
    d, info = placed
    assert info["residual_ns"] == 2 * MS and info["delta_min_ns"] == 0
    assert info["delta_max_ns"] == 12 * MS and info["delta_ns"] == timeline.CYCLICTEST_STARTUP_NS
    assert np.all(np.diff(d) >= I) and d[41] - d[40] == 4 * I
    # our window: deadlines 10 .. 59 of cyclictest's grid (sample 40 skipped 3 of them)
    start = started + I + 10 * I - I // 2
    end = started + I + 60 * I - I // 2
    trimmed, tinfo = timeline.trim_cyclictest(res, start, end)
    assert tinfo["trimmed"] and trimmed.samples == 50 - 3
    assert tinfo["before"] == 10 and tinfo["after"] == 100 - 47 - 10
    assert any("trimmed" in n for n in trimmed.notes)
    # parsed text has no timeline: returned whole, and said so
    whole, why = timeline.trim_cyclictest(dataclasses.replace(res, started_ns=None), start, end)
    assert whole.samples == 100 and why["trimmed"] is False
