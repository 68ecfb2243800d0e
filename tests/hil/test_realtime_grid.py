"""Real realtime runs over the default bus: results on the firmware's grid, the
irregular-sampling accounting, and an injected controller stall.

Each run is ~12 s of wall clock at T = 50 ms. Nothing here bounds a time: the
assertions are about accounting (every deadline run or skipped, every instant
classified once), the grid the cost is evaluated on, and ratios within one run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from hil.launcher import RunOptions, run_hil
from hil.stall import parse_stall
from protocol.hardware import load_profile

SECONDS = 12.0
RETRIES = 3


def _run(tmp: Path, name: str, **kw: Any) -> tuple[int, dict[str, Any]]:
    opts = RunOptions(mode="dual", seconds=SECONDS, seed=0, period=0.05, out=str(tmp / name),
                      progress=False, **kw)  # fmt: skip
    return run_hil(opts)


def _check_accounting(s: dict[str, Any]) -> None:
    c = s["controller"]
    loop = c["loop"]
    iv = c["intervals"]
    assert sum(iv["by_reason"].values()) == c["cycles"] == loop["cycles"]
    assert iv["learnt"] + iv["not_learnt"] == c["cycles"]
    assert iv["coasted"] == c["late_samples"]  # a stale sample is a coasted instant
    assert iv["by_reason"]["first"] == 1
    ev = s["evaluation"]
    assert ev["grid"].startswith("firmware deadlines")
    assert ev["steps_evaluated"] == loop["cycles"] + loop["skipped"] == s["steps"]
    assert ev["skipped_deadlines"] == loop["skipped"]
    # the emulator's truth starts before the firmware's loop (start-up handshake)
    assert ev["truth_starts_before_grid_s"] > 0


def test_realtime_without_misses_gives_the_lockstep_cost(tmp_path: Path) -> None:
    code, lock = _run(tmp_path, "lockstep")
    assert code == 0 and lock["evaluation"]["grid"].startswith("emulator steps")
    tries = []
    for i in range(RETRIES):
        code, rt = _run(tmp_path, f"realtime{i}", clock="realtime")
        c = rt["controller"] or {}
        misses = c.get("misses")
        tries.append((code, misses, rt["cost"], c.get("reason")))
        # a machine stall beyond the stale limit or the watchdog is a named safe stop
        # with missed deadlines: on this shared machine, try again (bounded)
        if code == 0:
            _check_accounting(rt)
            if misses == 0:
                break
    else:
        pytest.fail(f"no realtime run without a missed deadline (code, misses, cost, why): {tries}")
    assert rt["cost"] == pytest.approx(lock["cost"], rel=0.05), (tries, lock["cost"])


def test_injected_controller_stall_is_recorded_and_accounted(tmp_path: Path) -> None:
    limit = load_profile().torque_limit  # run's default: the hardware profile's limits
    plan = parse_stall("controller:300ms@5s")
    code, s = _run(tmp_path, "stall", clock="realtime", stall=plan)
    assert code == 0, s["processes"]
    _check_accounting(s)
    st = s["safety"]["stalls"]
    assert st["target"] == "controller" and st["requested"] == 1 and st["error"] is None
    (done,) = st["done"]
    assert done["frozen_s"] >= 0.3 and done["at_s"] >= 5.0
    loop = s["controller"]["loop"]
    # a 300-ms freeze at T = 50 ms skips at least 5 deadlines (6 periods less the one
    # the loop would have run late) in one stall event, on the grid
    assert loop["skipped"] >= 5 and loop["stalls"] >= 1
    assert s["controller"]["intervals"]["by_reason"]["skipped-deadline"] >= 1
    # the freeze is on the same monotonic clock as the firmware's grid: it falls
    # inside the loop's span
    t0 = loop["t0_ns"] * 1e-9
    assert t0 < done["stop_monotonic"] < t0 + SECONDS
    assert s["controller"]["torque_limit"] == limit
    assert s["max_torque"] <= limit and s["controller"]["max_abs_torque"] <= limit
