"""hil.timing.emptyloop: the empty FixedRateLoop beside cyclictest, and its command."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.timing import cyclictest, emptyloop
from hil.timing.cyclictest import CyclictestRun
from hil.timing.table import format_table

needs_cyclictest = pytest.mark.skipif(
    cyclictest.find_cyclictest() is None, reason=cyclictest.CYCLICTEST_MISSING
)


def test_cyclictest_absent(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cyclictest, "find_cyclictest", lambda: None)
    assert cyclictest.run_cyclictest(0.001, 0.1) is None
    assert CyclictestRun.start(0.001) is None
    rep = emptyloop.measure_empty_loop(0.001, 0.2)
    assert rep["cyclictest"] is None and cyclictest.CYCLICTEST_MISSING in rep["meta"]["notes"]


@needs_cyclictest
def test_real_empty_loop_beside_cyclictest_2s(tmp_path: Path) -> None:
    rep = emptyloop.measure_empty_loop(0.001, 2.0)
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
        emptyloop.main(
            ["--period", "2ms", "--seconds", "0.3", "--no-cyclictest", "--json", str(out)]
        )
        == 0
    )
    assert "lateness ours" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["period_ns"] == 2_000_000 and doc["meta"]["loop"]["cycles"] > 0
