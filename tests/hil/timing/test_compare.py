"""hil.timing.compare: ours vs cyclictest, miss events, the work-adjusted model; the
compare report's table, plot and JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from hil.timing import compare as cmp
from hil.timing.compare import compare, to_json
from hil.timing.cyclictest import CyclictestResult
from hil.timing.plot import plot_jitter
from hil.timing.summary import summarize_ns
from hil.timing.table import format_table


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
    assert rep["acceptance"] == {"like_for_like": True}
    rep4 = compare(ours, ct(theirs), ours_misses=4)
    # 4 misses against 2 late wake-ups + 1 failed the retired rule; in deadlines 4 <= 6 + 1
    assert rep4["acceptance"] == {"like_for_like": True}
    assert compare(ours, ct(theirs), ours_misses=8)["acceptance"]["like_for_like"] is False
    assert rep["compute"]["count"] == 2


def test_compare_zero_percentile_and_missing_cyclictest() -> None:
    rep = compare([5, 6], ct([0, 0, 7]))
    assert rep["ratio"]["p50"] is None and rep["ratio"]["max"] == pytest.approx(6 / 7)
    none = compare([5, 6], None, period_ns=1000, ours_misses=0)
    assert none["cyclictest"] is None and none["acceptance"]["like_for_like"] is None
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
    doc = json.loads(json.dumps(to_json(rep)))
    assert "samples" not in doc and doc["ours"]["count"] == 3
    assert to_json({"cpus": frozenset({2, 1}), "x": math.nan}) == {"cpus": [1, 2], "x": None}
    assert "(no cyclictest)" in format_table(compare([1], None, period_ns=1000))


def test_miss_runs_of_cyclictest() -> None:
    assert cmp.miss_runs_cyclictest([0, 12, 15, 0, 11, 0], 10) == 2


def test_work_adjusted_equivalent_applies_our_skip_policy() -> None:
    T = 10
    # 25 late: skip 3; 7 late + work 4: ends at 11, one miss; 5 + 4: none; 19 + 4: skip 2
    assert cmp.work_adjusted_misses([25, 7, 5, 19], T, 4) == 3 + 1 + 0 + 2
    # without work it is the missed-deadline equivalent of hil.timing.compare
    lat = [0, 3, 10, 25, 9, 31]
    assert cmp.work_adjusted_misses(lat, T, 0) == cmp.missed_deadlines_equiv(lat, T)
