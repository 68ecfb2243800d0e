"""dualcan jitter: the report's machinery on itself, and the command end to end.

Nothing here asserts a speed: the machine is shared and stalls. The checks are the
accounting (every deadline run or skipped), the grid (no drift), the definitions
(an injected stall is a miss and compute time; lateness is never negative), the
cyclictest timeline and the report's shape.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from firmware.scheduler import FixedRateLoop
from hil.timing import analysis as timing
from hil.timing import jitter
from hil.timing.analysis import CyclictestResult

ROOT = Path(__file__).resolve().parents[3]
MS = 1_000_000
CLOCK_RESOLUTION_NS = 50_000  # the lateness tolerance used by test_scheduler


# -- the cyclictest timeline -----------------------------------------------------------


def test_cyclictest_grid_follows_its_skip_policy_and_gaps() -> None:
    I = 10 * MS
    # a wake 25 ms late moves the next deadline 3 on; cycles 3 and 4 were not printed
    res = CyclictestResult(I, np.array([100, 25 * MS, 50, 70], np.int64),
                           cycle_index=np.array([0, 1, 2, 5], np.int64))  # fmt: skip
    assert timing.cyclictest_grid(res).tolist() == [0, 1, 4, 7]
    # exactly one period late: the next deadline (== now) is not skipped
    res = CyclictestResult(I, np.array([I, 0], np.int64), cycle_index=np.array([0, 1]))
    assert timing.cyclictest_grid(res).tolist() == [0, 1]


def test_cyclictest_trimmed_to_our_window_on_our_clock() -> None:
    I = 10 * MS
    lat = np.full(100, 1000, np.int64)
    lat[40] = 35 * MS  # skips 3 deadlines after sample 40
    started = 1_000 * MS
    # the last deadline is started + I + (99 + 3) * I; stopped 2 ms after it
    stopped = started + I + 102 * I + 2 * MS
    res = CyclictestResult(I, lat, cycles=100, cycle_index=np.arange(100, dtype=np.int64),
                           started_ns=started, stopped_ns=stopped)  # fmt: skip
    placed = timing.cyclictest_deadlines(res)
    assert placed is not None
    d, info = placed
    assert info["residual_ns"] == 2 * MS and info["delta_min_ns"] == 0
    assert info["delta_max_ns"] == 12 * MS and info["delta_ns"] == timing.CYCLICTEST_STARTUP_NS
    assert np.all(np.diff(d) >= I) and d[41] - d[40] == 4 * I
    # our window: deadlines 10 .. 59 of cyclictest's grid (sample 40 skipped 3 of them)
    start = started + I + 10 * I - I // 2
    end = started + I + 60 * I - I // 2
    trimmed, tinfo = timing.trim_cyclictest(res, start, end)
    assert tinfo["trimmed"] and trimmed.samples == 50 - 3
    assert tinfo["before"] == 10 and tinfo["after"] == 100 - 47 - 10
    assert any("trimmed" in n for n in trimmed.notes)
    # parsed text has no timeline: returned whole, and said so
    whole, why = timing.trim_cyclictest(dataclasses.replace(res, started_ns=None), start, end)
    assert whole.samples == 100 and why["trimmed"] is False


def test_parser_keeps_cyclictest_cycle_numbers() -> None:
    text = "       0:       0:   93120\n       0:       1:   81135\n       0:       4:  104849\n"
    res = timing.parse_cyclictest(text, 1000 * 1000)
    assert res.cycle_index is not None and res.cycle_index.tolist() == [0, 1, 4]


# -- e2e: torque -> the first estimates that reflect it ---------------------------------


def test_estimates_matched_by_payload_and_reflecting_latency() -> None:
    # emulator sent, per side, payloads 10.. with applied counts; both sides interleaved
    est_side = np.array([0, 1, 0, 1, 0, 1, 0, 1])
    est_data = np.array([10, 20, 11, 21, 12, 22, 13, 23], np.uint64)
    est_applied = np.array([1, 1, 1, 1, 2, 2, 3, 3])
    # the firmware missed (dropped) payload 21 and saw a foreign estimate (99)
    rx_side = np.array([0, 1, 0, 0, 1, 1, 0, 1])
    rx_data = np.array([10, 20, 11, 12, 99, 22, 13, 23], np.uint64)
    applied = jitter.match_estimates(rx_side, rx_data, est_side, est_data, est_applied)
    assert applied.tolist() == [1, 1, 1, 2, -1, 2, 3, 3]
    rx_t = np.array([100, 101, 200, 300, 301, 302, 400, 401], np.int64)
    # torque pair 2 sent at 250, pair 3 at 350, pair 4 at 450 (never reflected)
    lat, found = jitter.reflecting_latency([250, 350, 450], [2, 3, 4], rx_side, rx_t, applied)
    assert found.tolist() == [True, True, False]
    assert lat[:2].tolist() == [302 - 250, 401 - 350]


def test_miss_runs_in_grid_order() -> None:
    missed = np.array([False, True, False, False, True])
    skipped = np.array([0, 0, 2, 0, 0])  # the 2 skips follow the missed cycle: one run
    assert jitter.miss_runs_ours(missed, skipped) == 2
    assert jitter.miss_runs_ours(missed, skipped, trailing=3) == 2  # joins the last run
    assert jitter.miss_runs_cyclictest([0, 12, 15, 0, 11, 0], 10) == 2


def test_work_adjusted_equivalent_applies_our_skip_policy() -> None:
    T = 10
    # 25 late: skip 3; 7 late + work 4: ends at 11, one miss; 5 + 4: none; 19 + 4: skip 2
    assert jitter.work_adjusted_misses([25, 7, 5, 19], T, 4) == 3 + 1 + 0 + 2
    # without work it is the missed-deadline equivalent of hil.timing.analysis
    lat = [0, 3, 10, 25, 9, 31]
    assert jitter.work_adjusted_misses(lat, T, 0) == timing.missed_deadlines_equiv(lat, T)


# -- the loop's accounting and drift, in situ -------------------------------------------


def _records_of(loop: FixedRateLoop, core_ns: np.ndarray) -> dict[str, Any]:
    r = loop.records()
    z: dict[str, Any] = {f"loop_{f}": getattr(r, f) for f in (
        "k", "deadline_ns", "wake_ns", "lateness_ns", "compute_ns", "spin_ns", "missed",
        "skipped", "stall_lateness_ns")}  # fmt: skip
    z["wake_lateness_ns"] = r.wake_lateness_ns()
    z["core_ns"] = core_ns[: len(r)]
    return z


def test_injected_stall_is_a_miss_and_the_counts_add_up_in_process() -> None:
    T = 0.002
    loop = FixedRateLoop(T, capacity=400)
    core = np.zeros(400, np.int64)

    def step(k: int, deadline_ns: int) -> bool:
        t = time.perf_counter_ns()
        if loop.cycles == 20:
            time.sleep(0.005)
        core[loop.cycles] = time.perf_counter_ns() - t
        return loop.cycles < 150

    stats = loop.run(step)
    z = _records_of(loop, core)
    res = jitter.analyse_loop(z, dataclasses.asdict(stats))
    acc, drift = res["accounting"], res["drift"]
    assert acc["ok"], acc["checks"]
    assert acc["deadlines_elapsed"] == stats.cycles + stats.skipped == int(z["loop_k"][-1]) + 1
    assert drift["on_grid"] and not drift["accumulates"]
    inj = jitter._injected(z, {"inject_stall_at": 20, "inject_stall_s": 0.005})
    assert inj is not None and inj["missed"] and inj["core_compute_us"] >= 5000
    assert inj["skipped_after"] >= 1  # 5 ms at T = 2 ms: the next start is >= T late
    assert stats.misses >= 1 + inj["skipped_after"]
    assert (z["loop_lateness_ns"] >= 0).all()


def test_the_checks_catch_a_broken_record() -> None:
    loop = FixedRateLoop(0.002, capacity=100)
    stats = loop.run(lambda k, d: loop.cycles < 60)
    z = _records_of(loop, np.zeros(100, np.int64))
    loop_d = dataclasses.asdict(stats)
    assert jitter.analyse_loop(z, loop_d)["accounting"]["ok"]
    planned = int(z["loop_k"][-1]) + 1  # it ended on its last deadline
    assert jitter.analyse_loop(z, loop_d, planned)["accounting"]["ok"]
    deadline = z["loop_deadline_ns"].copy()
    deadline[5] += 1
    assert not jitter.analyse_loop({**z, "loop_deadline_ns": deadline}, loop_d)["drift"]["on_grid"]
    extra = {**loop_d, "skipped": loop_d["skipped"] + 1, "misses": loop_d["misses"] + 1}
    assert not jitter.analyse_loop(z, extra, planned)["accounting"]["ok"]
    assert not jitter.analyse_loop(z, loop_d, planned + 1)["accounting"]["ok"]
    late = {**z, "loop_wake_ns": z["loop_wake_ns"] + (np.arange(z["loop_k"].size) == 7) * 2 * MS}
    assert not jitter.analyse_loop(late, loop_d)["accounting"]["ok"]  # woke outside its period


# -- the command ---------------------------------------------------------------------------


def _dualcan(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True,
                          env=env, timeout=timeout, cwd=str(ROOT))  # fmt: skip


def _common_report_checks(out: Path, rep: dict[str, Any]) -> None:
    assert set(rep) == set(jitter.REPORT_KEYS), set(rep) ^ set(jitter.REPORT_KEYS)
    assert rep["schema"] == jitter.SCHEMA
    for name in jitter.METRICS:
        s = rep["metrics"][name]
        assert {"count", "p50", "p90", "p99", "p99.9", "max"} <= set(s), name
    acc = rep["accounting"]
    assert acc["ok"], acc["checks"]
    assert acc["deadlines_elapsed"] == acc["cycles"] + acc["skipped"]
    assert acc["misses"] == acc["missed_cycles"] + acc["skipped"]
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
    # a fault of the controller (not of the timing) is reported with the figures so far
    assert r.returncode == 0 or rep["run"]["fault"], r.stdout + r.stderr
    _common_report_checks(out, rep)
    assert rep["options"]["period"] == 0.01 and rep["options"]["seconds"] == 3
    assert rep["loop"]["period_ns"] == 10 * MS
    assert "per cycle [us]" in r.stdout and "accounting: deadlines" in r.stdout
    assert rep["e2e_matching"]["available"] and rep["metrics"]["e2e"]["count"] > 0
    # the strict e2e can never be shorter than the node's "first estimate after send"
    assert rep["metrics"]["e2e"]["min"] >= rep["metrics"]["e2e_first_after_send"]["min"] - 1
    ct = rep["cyclictest"]
    if timing.find_cyclictest() is None:
        assert not ct["present"] and timing.CYCLICTEST_MISSING in r.stdout
        return
    assert ct["present"] and ct["window"]["trimmed"], ct
    assert ct["window"]["samples_kept"] == ct["samples"] <= ct["window"]["samples_total"]
    assert set(rep["comparison"]["ratio"]) == set(timing.COMPARED)
    for rule in ("issue_rule", "like_for_like", "events", "work_adjusted"):
        assert rep["acceptance"][rule]["holds"] in (True, False)
    assert "ratio ours/cyclictest" in r.stdout
    # the report can be rebuilt from the run's records alone, to the same figures
    again = _dualcan("jitter", "--reanalyse", str(out), "--no-plot", timeout=60)
    assert again.returncode == 0, again.stdout + again.stderr
    rep2 = json.loads((out / "jitter.json").read_text())
    assert rep2["metrics"] == rep["metrics"] and rep2["accounting"] == rep["accounting"]
    assert rep2["comparison"] == rep["comparison"]


def test_cli_injected_stall_shows_as_miss_and_compute_without_cyclictest(tmp_path: Path) -> None:
    out = tmp_path / "s"
    r = _dualcan("jitter", "--seconds", "2", "--period", "2ms", "--inject-stall", "20:5ms",
                 "--cyclictest-binary", str(tmp_path / "no" / "cyclictest"), "--out", str(out),
                 "--no-progress")  # fmt: skip
    rep = json.loads((out / "jitter.json").read_text())
    assert r.returncode == 0 or rep["run"]["fault"], r.stdout + r.stderr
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
    assert ct["message"] == timing.CYCLICTEST_MISSING
    assert timing.CYCLICTEST_MISSING in r.stdout
    assert all(v is None for v in rep["comparison"]["ratio"].values())
    assert rep["acceptance"]["like_for_like"]["holds"] is None
    assert rep["acceptance"]["accounting_ok"] is True


def test_no_cyclictest_flag_is_reported() -> None:
    sec = jitter._cyclictest_section(None, "disabled", None)
    assert sec == {"present": False, "status": "disabled",
                   "message": "cyclictest not run (--no-cyclictest)"}  # fmt: skip


@pytest.mark.parametrize("bad", ["--period=0.5ms", "--seconds=0", "--affinity=x", "--fifo=0"])
def test_bad_options_are_usage_errors(bad: str) -> None:
    r = _dualcan("jitter", bad, timeout=60)
    assert r.returncode == 2 and "error" in r.stderr and "Traceback" not in r.stderr
