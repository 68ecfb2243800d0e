"""hil.timing.analysis: HdrHistogram summaries, the cyclictest parser and runner, compare()."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from hil.timing import analysis as timing
from hil.timing.analysis import (
    CyclictestResult,
    CyclictestRun,
    compare,
    format_table,
    parse_cyclictest,
    plot_jitter,
    summarize_ns,
)

CYCLICTEST = timing.find_cyclictest()
needs_cyclictest = pytest.mark.skipif(CYCLICTEST is None, reason=timing.CYCLICTEST_MISSING)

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


# -- summaries ------------------------------------------------------------------------


def test_summarize_matches_numpy_within_hdr_precision() -> None:
    rng = np.random.default_rng(7)
    v = np.concatenate([rng.integers(0, 1000, 5000), rng.lognormal(11, 2, 20_000).astype(np.int64)])
    v = np.clip(v, 0, 5 * 10**9)
    s = summarize_ns(v)
    assert s["count"] == v.size
    for key, p in timing.PERCENTILES.items():
        exact = float(np.percentile(v, p, method="inverted_cdf"))
        assert s[key] * 1e3 == pytest.approx(exact, rel=1e-3, abs=1.0), key
    assert s["max"] * 1e3 == v.max() and s["min"] * 1e3 == v.min()
    assert s["mean"] * 1e3 == pytest.approx(v.mean())
    assert s["negative"] == s["over_range"] == 0


def test_summarize_units_are_microseconds_and_clamping_is_counted() -> None:
    s = summarize_ns([1_000, 1_000, 1_000, -5, 20 * 10**9])
    assert s["p50"] == pytest.approx(1.0, rel=1e-3)
    assert s["negative"] == 1 and s["over_range"] == 1
    assert s["min"] == -0.005 and s["max"] == 20e6


def test_summarize_empty() -> None:
    s = summarize_ns([])
    assert s["count"] == 0 and math.isnan(s["p50"]) and math.isnan(s["max"])


# -- cyclictest parser ------------------------------------------------------------------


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


# -- compare ------------------------------------------------------------------------------


def ct(lateness_ns: list[int], period_ns: int = 1_000_000) -> CyclictestResult:
    return CyclictestResult(period_ns=period_ns, lateness_ns=np.asarray(lateness_ns, np.int64))


def test_compare_arithmetic() -> None:
    T = 1_000_000
    ours = [0, 100, 2_000_000, 500, 600]
    theirs = [10, 200, 1_000_000, 3_500_000, 300, 400]
    rep = compare(ours, ct(theirs), ours_misses=3, ours_compute_ns=[1000, 2000])
    assert rep["period_ns"] == T
    so, sc = summarize_ns(ours), summarize_ns(theirs)
    for key in ("p50", "p90", "p99", "p99.9", "max"):
        assert rep["ratio"][key] == pytest.approx(so[key] / sc[key])
    assert rep["ratio"]["max"] == pytest.approx(2_000_000 / 3_500_000)
    assert rep["late_wakeups"] == {"ours": 1, "cyclictest": 2}
    # 1.0 T late: deadlines j, j+1 passed (2); 3.5 T late: j .. j+3 (4)
    assert rep["missed_deadlines"] == {"ours": 3, "cyclictest": 6}
    assert rep["acceptance"] == {"issue_rule": True, "like_for_like": True}
    rep4 = compare(ours, ct(theirs), ours_misses=4)
    assert rep4["acceptance"] == {"issue_rule": False, "like_for_like": True}
    assert compare(ours, ct(theirs), ours_misses=8)["acceptance"]["like_for_like"] is False
    assert rep["compute"]["count"] == 2


def test_compare_zero_percentile_and_missing_cyclictest() -> None:
    rep = compare([5, 6], ct([0, 0, 7]))
    assert rep["ratio"]["p50"] is None and rep["ratio"]["max"] == pytest.approx(6 / 7)
    none = compare([5, 6], None, period_ns=1000, ours_misses=0)
    assert none["cyclictest"] is None and none["acceptance"]["issue_rule"] is None
    assert all(v is None for v in none["ratio"].values())
    with pytest.raises(ValueError):
        compare([1], None)


def test_table_plot_and_json(tmp_path: Path) -> None:
    rep = compare(
        [0, 100, 2_000_000], ct([10, 200, 1_500_000]), ours_misses=2, ours_compute_ns=[900, 1200]
    )
    text = format_table(rep)
    for needle in ("lateness ours", "lateness cyclictest", "ratio ours/cyclictest", "PASS"):
        assert needle in text
    png = plot_jitter(rep, tmp_path / "j.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    plot_jitter(compare([1, 2], None, period_ns=1000), tmp_path / "k.png")
    doc = json.loads(json.dumps(timing.to_json(rep)))
    assert "samples" not in doc and doc["ours"]["count"] == 3
    assert timing.to_json({"cpus": frozenset({2, 1}), "x": math.nan}) == {"cpus": [1, 2], "x": None}
    assert "(no cyclictest)" in format_table(compare([1], None, period_ns=1000))


def test_parse_duration() -> None:
    assert timing.parse_duration("1ms") == pytest.approx(1e-3)
    assert timing.parse_duration("500us") == pytest.approx(5e-4)
    assert timing.parse_duration("0.01") == pytest.approx(0.01)
    with pytest.raises(ValueError):
        timing.parse_duration("fast")


# -- the runner -----------------------------------------------------------------------------


def test_cyclictest_absent(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(timing, "find_cyclictest", lambda: None)
    assert timing.run_cyclictest(0.001, 0.1) is None
    assert CyclictestRun.start(0.001) is None
    rep = timing.measure_empty_loop(0.001, 0.2)
    assert rep["cyclictest"] is None and timing.CYCLICTEST_MISSING in rep["meta"]["notes"]


@needs_cyclictest
def test_priority_falls_back_when_not_permitted(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(timing, "_priority_permitted", lambda exe, prio: "EPERM")
    run = CyclictestRun.start(0.001, priority=80)
    assert run is not None
    res = run.stop()
    assert "-p" not in res.command
    assert any("not permitted" in n for n in res.notes)


@needs_cyclictest
def test_real_cyclictest_2s() -> None:
    res = timing.run_cyclictest(0.001, 2.0)
    assert res is not None
    assert res.period_ns == 1_000_000 and res.samples > 10
    assert res.cycles is not None and res.cycles >= res.samples
    assert res.lateness_ns.min() >= 0
    assert res.max_ns is not None and res.max_ns >= res.lateness_ns.max()


@needs_cyclictest
def test_real_empty_loop_beside_cyclictest_2s(tmp_path: Path) -> None:
    rep = timing.measure_empty_loop(0.001, 2.0)
    loop = rep["meta"]["loop"]
    assert rep["cyclictest"] is not None and rep["cyclictest"]["count"] > 10
    # our samples: one per executed cycle plus one per stalled start
    assert rep["ours"]["count"] == loop["cycles"] + loop["stalls"]
    assert rep["missed_deadlines"]["ours"] == loop["misses"]
    assert loop["misses"] == loop["missed_cycles"] + loop["skipped"]
    assert rep["late_wakeups"]["ours"] == loop["stalls"]
    assert rep["ours"]["min"] >= -0.05  # µs: clock resolution
    assert set(rep["ratio"]) == {"p50", "p90", "p99", "p99.9", "max"}
    assert "ratio ours/cyclictest" in format_table(rep)


def test_main_without_cyclictest(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "r.json"
    assert (
        timing.main(["--period", "2ms", "--seconds", "0.3", "--no-cyclictest", "--json", str(out)])
        == 0
    )
    assert "lateness ours" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["period_ns"] == 2_000_000 and doc["meta"]["loop"]["cycles"] > 0
