"""dualcan jitter end to end: the command, its report (hil.timing.report) and reanalyse.

Nothing here asserts a speed: the machine is shared and stalls. The checks are the
accounting (every deadline run or skipped), the grid (no drift), the definitions
(an injected stall is a miss and compute time; lateness is never negative), the
cyclictest window and the report's shape. The report's parts are tested on
themselves beside their modules (test_loop, test_e2e, test_timeline, test_compare).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.timing import report
from hil.timing.compare import failed_rules
from hil.timing.cyclictest import CYCLICTEST_MISSING, find_cyclictest
from hil.timing.summary import COMPARED

ROOT = Path(__file__).resolve().parents[3]
MS = 1_000_000
CLOCK_RESOLUTION_NS = 50_000  # the lateness tolerance used by test_scheduler


# -- the command ---------------------------------------------------------------------------


def _dualcan(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True,
                          env=env, timeout=timeout, cwd=str(ROOT))  # fmt: skip


def _common_report_checks(out: Path, rep: dict[str, Any]) -> None:
    assert set(rep) == set(report.REPORT_KEYS), set(rep) ^ set(report.REPORT_KEYS)
    assert rep["schema"] == report.SCHEMA
    for name in report.METRICS:
        s = rep["metrics"][name]
        assert {"count", "p50", "p90", "p99", "p99.9", "max"} <= set(s), name
    acc = rep["accounting"]
    assert acc["ok"], acc["checks"]
    assert acc["deadlines_elapsed"] == acc["cycles"] + acc["skipped"]
    assert acc["misses"] == acc["missed_cycles"] + acc["skipped"]
    sm = rep["sampling"]  # every executed cycle is one classified instant
    assert sm["instants"] == acc["cycles"] == sum(sm["by_reason"].values())
    assert rep["acceptance"]["regular_samples"]["ours"] == sm["regular"] / sm["instants"]
    assert rep["drift"]["on_grid"] and rep["drift"]["grid_error_max_ns"] == 0
    with np.load(out / "timing.npz") as z:
        lateness = z["loop_lateness_ns"]
        wake_lateness = z["wake_lateness_ns"]
        k = z["loop_k"]
    assert lateness.min() >= -CLOCK_RESOLUTION_NS and wake_lateness.min() >= -CLOCK_RESOLUTION_NS
    assert rep["metrics"]["lateness"]["negative"] == 0
    assert acc["cycles"] == k.size and acc["last_k"] == int(k[-1])
    if rep["run"]["ok"]:  # the run reached its last deadline
        assert acc["deadlines_elapsed"] >= acc["deadlines_planned"]
    png = out / "jitter.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and rep["files"]["png"] == str(png)


def test_cli_jitter_10ms_3s_writes_the_documented_report(tmp_path: Path) -> None:
    out = tmp_path / "j"
    r = _dualcan("jitter", "--seconds", "3", "--period", "10ms", "--out", str(out),
                 "--no-progress")  # fmt: skip
    rep = json.loads((out / "jitter.json").read_text())
    # a fault of the controller (not of the timing) is reported with the figures so far;
    # a failed acceptance rule (this machine under load) is exit 1, named
    failed = failed_rules(rep["acceptance"])
    assert r.returncode == (1 if failed else 0) or rep["run"]["fault"], r.stdout + r.stderr
    assert bool(failed) == ("acceptance failed: " in r.stderr), r.stderr
    _common_report_checks(out, rep)
    assert rep["options"]["period"] == 0.01 and rep["options"]["seconds"] == 3
    assert rep["loop"]["period_ns"] == 10 * MS
    # RTR feedback: a free grid, by choice; the shadow's warm-up 400 µs before the spin
    assert rep["phase"] == {"deadlines": None, "warm_lead_s": 400e-6}
    assert "per cycle [us]" in r.stdout and "accounting: deadlines" in r.stdout
    assert rep["e2e_matching"]["available"] and rep["metrics"]["e2e"]["count"] > 0
    # the strict e2e can never be shorter than the node's "first estimate after send"
    assert rep["metrics"]["e2e"]["min"] >= rep["metrics"]["e2e_first_after_send"]["min"] - 1
    ct = rep["cyclictest"]
    if find_cyclictest() is None:
        assert not ct["present"] and CYCLICTEST_MISSING in r.stdout
        return
    assert ct["present"] and ct["window"]["trimmed"], ct
    assert ct["window"]["samples_kept"] == ct["samples"] <= ct["window"]["samples_total"]
    assert set(rep["comparison"]["ratio"]) == set(COMPARED)
    for rule in ("like_for_like", "events", "work_adjusted"):
        assert rep["acceptance"][rule]["holds"] in (True, False)
    assert "issue_rule" not in rep["acceptance"]  # misses <= late wake-ups + 1: retired
    assert "ratio ours/cyclictest" in r.stdout
    # the report can be rebuilt from the run's records alone, to the same figures
    again = _dualcan("jitter", "--reanalyse", str(out), "--no-plot", timeout=60)
    assert again.returncode == (1 if failed else 0), again.stdout + again.stderr
    rep2 = json.loads((out / "jitter.json").read_text())
    assert rep2["metrics"] == rep["metrics"] and rep2["accounting"] == rep["accounting"]
    assert rep2["comparison"] == rep["comparison"]


def test_cli_injected_stall_shows_as_miss_and_compute_without_cyclictest(tmp_path: Path) -> None:
    out = tmp_path / "s"
    r = _dualcan("jitter", "--seconds", "2", "--period", "2ms", "--inject-stall", "20:5ms",
                 "--cyclictest-binary", str(tmp_path / "no" / "cyclictest"), "--out", str(out),
                 "--no-progress")  # fmt: skip
    rep = json.loads((out / "jitter.json").read_text())
    # no cyclictest: the comparisons have no verdict; the share of regular samples
    # still has one (at 2 ms with a 5-ms stall, under load, it may fail: exit 1, named)
    failed = failed_rules(rep["acceptance"])
    assert r.returncode == (1 if failed else 0) or rep["run"]["fault"], r.stdout + r.stderr
    assert all(f.startswith("regular_samples") for f in failed), failed
    _common_report_checks(out, rep)
    inj = rep["injected_stall"]
    assert inj["recorded"] and inj["cycle"] == 20, inj
    assert inj["core_compute_us"] >= 5000 and inj["cycle_work_us"] >= inj["core_compute_us"]
    assert inj["missed"] and inj["skipped_after"] >= 1  # 5 ms at T = 2 ms
    assert rep["accounting"]["misses"] >= 1 + inj["skipped_after"]
    assert rep["metrics"]["core_compute"]["max"] >= 5000
    # cyclictest absent: said so, our side only
    ct = rep["cyclictest"]
    assert not ct["present"] and ct["status"] == "missing"
    assert ct["message"] == CYCLICTEST_MISSING
    assert CYCLICTEST_MISSING in r.stdout
    assert all(v is None for v in rep["comparison"]["ratio"].values())
    assert rep["acceptance"]["like_for_like"]["holds"] is None
    assert rep["acceptance"]["accounting_ok"] is True


def test_no_cyclictest_flag_is_reported() -> None:
    sec = report._cyclictest_section(None, "disabled", None)
    assert sec == {"present": False, "status": "disabled",
                   "message": "cyclictest not run (--no-cyclictest)"}  # fmt: skip


@pytest.mark.parametrize("bad", ["--period=0.5ms", "--seconds=0", "--affinity=x", "--fifo=0"])
def test_bad_options_are_usage_errors(bad: str) -> None:
    r = _dualcan("jitter", bad, timeout=60)
    assert r.returncode == 2 and "error" in r.stderr and "Traceback" not in r.stderr


def test_cyclictest_follows_a_loop_pinned_to_one_cpu() -> None:
    from hil.timing.jitter import cyclictest_cpu
    from hil.timing.options import JitterOptions

    assert cyclictest_cpu(JitterOptions()) is None  # neither pinned: both float
    assert cyclictest_cpu(JitterOptions(affinity=(1,))) == 1  # the loop's CPU
    assert cyclictest_cpu(JitterOptions(affinity=(0, 1))) is None  # no one CPU to share
    assert cyclictest_cpu(JitterOptions(affinity=(1,), cyclictest_cpu=0)) == 0  # as asked
