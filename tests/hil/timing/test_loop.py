"""hil.timing.loop: the loop's accounting and drift from its records, in situ."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from firmware.scheduler import FixedRateLoop
from hil.timing import loop as loop_analysis

MS = 1_000_000


def test_miss_runs_in_grid_order() -> None:
    missed = np.array([False, True, False, False, True])
    skipped = np.array([0, 0, 2, 0, 0])  # the 2 skips follow the missed cycle: one run
    assert loop_analysis.miss_runs_ours(missed, skipped) == 2
    assert loop_analysis.miss_runs_ours(missed, skipped, trailing=3) == 2  # joins the last run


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
    res = loop_analysis.analyse_loop(z, dataclasses.asdict(stats))
    acc, drift = res["accounting"], res["drift"]
    assert acc["ok"], acc["checks"]
    assert acc["deadlines_elapsed"] == stats.cycles + stats.skipped == int(z["loop_k"][-1]) + 1
    assert drift["on_grid"] and not drift["accumulates"]
    inj = loop_analysis.injected_stall(z, {"inject_stall_at": 20, "inject_stall_s": 0.005})
    assert inj is not None and inj["missed"] and inj["core_compute_us"] >= 5000
    assert inj["skipped_after"] >= 1  # 5 ms at T = 2 ms: the next start is >= T late
    assert stats.misses >= 1 + inj["skipped_after"]
    assert (z["loop_lateness_ns"] >= 0).all()


def test_the_checks_catch_a_broken_record() -> None:
    loop = FixedRateLoop(0.002, capacity=100)
    stats = loop.run(lambda k, d: loop.cycles < 60)
    z = _records_of(loop, np.zeros(100, np.int64))
    loop_d = dataclasses.asdict(stats)
    assert loop_analysis.analyse_loop(z, loop_d)["accounting"]["ok"]
    planned = int(z["loop_k"][-1]) + 1  # it ended on its last deadline
    assert loop_analysis.analyse_loop(z, loop_d, planned)["accounting"]["ok"]
    deadline = z["loop_deadline_ns"].copy()
    deadline[5] += 1
    assert not loop_analysis.analyse_loop({**z, "loop_deadline_ns": deadline}, loop_d)["drift"][
        "on_grid"
    ]
    extra = {**loop_d, "skipped": loop_d["skipped"] + 1, "misses": loop_d["misses"] + 1}
    assert not loop_analysis.analyse_loop(z, extra, planned)["accounting"]["ok"]
    assert not loop_analysis.analyse_loop(z, loop_d, planned + 1)["accounting"]["ok"]
    late = {**z, "loop_wake_ns": z["loop_wake_ns"] + (np.arange(z["loop_k"].size) == 7) * 2 * MS}
    assert not loop_analysis.analyse_loop(late, loop_d)["accounting"][
        "ok"
    ]  # woke outside its period
