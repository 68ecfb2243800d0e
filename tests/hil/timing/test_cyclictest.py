"""hil.timing.cyclictest: the cyclictest parser and runner."""

from __future__ import annotations

import numpy as np
import pytest

from hil.timing import cyclictest
from hil.timing.cyclictest import CyclictestRun, parse_cyclictest

CYCLICTEST = cyclictest.find_cyclictest()
needs_cyclictest = pytest.mark.skipif(CYCLICTEST is None, reason=cyclictest.CYCLICTEST_MISSING)

# captured: cyclictest -t 1 -i 1000 -d 0 -v -q -N (stopped with SIGINT); rt-tests 2.40
VERBOSE_NS = """\
Max CPUs = 2
Online CPUs = 2
# /dev/cpu_dma_latency set to 0us
Thread 0 Interval: 1500
       0:       0:   93120
       0:       1:   81135
       0:       2:  104849
       0:       3:   80312
       0:       4: 2080705
       0:       5:   77077
T: 0 ( 5457) P: 0 I:1000 C:      8 Min:  67339 Act:   76995 Avg:  139907 Max: 2080705
"""

# captured: cyclictest -t 1 -i 1000 -d 0 -q -h 400 -D 1 (µs), zero buckets removed
HISTOGRAM_US = """\
WARN: distance is ignored and set to 0, if histogram enabled
# /dev/cpu_dma_latency set to 0us
# Histogram
000000 000000
000018 000001
000070 000057
000071 000107
000358 000001
000399 000000
# Total: 000000186
# Min Latencies: 00018
# Avg Latencies: 00244
# Max Latencies: 54566
# Histogram Overflows: 00020
# Histogram Overflow at cycle number:
# Thread 0: 00098 00134 00135 00136 00137 00138 00139 00140 00141 00142 00143 00144
"""

# -- the parser ------------------------------------------------------------------------


def test_parse_verbose_ns() -> None:
    r = parse_cyclictest(VERBOSE_NS)
    assert r.lateness_ns.tolist() == [93120, 81135, 104849, 80312, 2080705, 77077]
    assert r.period_ns == 1_000_000  # from I:1000 (µs)
    assert (r.cycles, r.min_ns, r.avg_ns, r.max_ns, r.priority) == (8, 67339, 139907, 2080705, 0)
    assert any("2 of 8 wake-ups not printed" in n for n in r.notes)


def test_parse_verbose_us_and_thread_filter() -> None:
    text = "0: 0: 12\n1: 0: 999\n0: 1: 15\nT: 1 ( 2) P: 0 I:1500 C: 1 Min: 999\n"
    r = parse_cyclictest(text, unit_ns=1000)
    assert r.lateness_ns.tolist() == [12_000, 15_000]
    assert r.cycles is None and r.period_ns == 0  # the T: line is thread 1's
    r1 = parse_cyclictest(text, unit_ns=1000, thread=1)
    assert r1.lateness_ns.tolist() == [999_000] and r1.period_ns == 1_500_000


def test_parse_histogram_us() -> None:
    r = parse_cyclictest(HISTOGRAM_US, period_ns=1_000_000, unit_ns=1000)
    assert r.samples == 1 + 57 + 107 + 1
    assert np.bincount(r.lateness_ns // 1000).nonzero()[0].tolist() == [18, 70, 71, 358]
    assert r.overflows == 20 and r.cycles == 186
    assert (r.min_ns, r.avg_ns, r.max_ns) == (18_000, 244_000, 54_566_000)
    assert any("20 samples above the histogram range" in n for n in r.notes)


def test_parse_garbage_gives_empty_result() -> None:
    r = parse_cyclictest("Warning: something\n\nnot: a: sample: line\n", period_ns=1000)
    assert r.samples == 0 and r.period_ns == 1000 and r.notes


def test_parser_keeps_cyclictest_cycle_numbers() -> None:
    text = "       0:       0:   93120\n       0:       1:   81135\n       0:       4:  104849\n"
    res = parse_cyclictest(text, 1000 * 1000)
    assert res.cycle_index is not None and res.cycle_index.tolist() == [0, 1, 4]


# -- the runner -----------------------------------------------------------------------------


@needs_cyclictest
def test_priority_falls_back_when_not_permitted(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cyclictest, "_priority_permitted", lambda exe, prio: "EPERM")
    run = CyclictestRun.start(0.001, priority=80)
    assert run is not None
    res = run.stop()
    assert "-p" not in res.command
    assert any("not permitted" in n for n in res.notes)


@needs_cyclictest
def test_real_cyclictest_2s() -> None:
    res = cyclictest.run_cyclictest(0.001, 2.0)
    assert res is not None
    assert res.period_ns == 1_000_000 and res.samples > 10
    assert res.cycles is not None and res.cycles >= res.samples
    assert res.lateness_ns.min() >= 0
    assert res.max_ns is not None and res.max_ns >= res.lateness_ns.max()
