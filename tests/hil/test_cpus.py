"""A lockstep run's CPU layout: the two nodes on the least busy CPU, the rest on the
others, the launcher back on every CPU afterwards (hil/launcher/cpus.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil.launcher import RunOptions, run_hil
from hil.launcher.cpus import Layout, busy_ticks, least_busy, lockstep_layout, place

STAT = """cpu  500 0 500 9000 100 0 0 0 0 0
cpu0 300 0 200 4000 50 10 5 0 0 0
cpu1 200 0 300 5000 50 0 0 0 0 0
intr 12345
ctxt 999
"""


def test_busy_ticks_count_all_but_idle_and_iowait() -> None:
    # user nice system idle iowait irq softirq steal ...: cpu0 300+200+10+5
    assert busy_ticks(STAT) == {0: 515, 1: 500}


def test_the_least_busy_cpu_is_chosen_ties_to_the_highest() -> None:
    before = {0: 100, 1: 100, 2: 100}
    assert least_busy(frozenset({0, 1, 2}), before, {0: 105, 1: 150, 2: 130}) == 0
    assert least_busy(frozenset({0, 1, 2}), before, {0: 110, 1: 110, 2: 110}) == 2
    # a CPU this process may not use is never chosen, however idle
    assert least_busy(frozenset({1, 2}), before, {0: 100, 1: 150, 2: 130}) == 2


def test_one_allowed_cpu_places_nothing() -> None:
    code = (
        "import os; os.sched_setaffinity(0, {min(os.sched_getaffinity(0))});"
        "from hil.launcher.cpus import lockstep_layout; print(lockstep_layout())"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "None", out.stderr


def test_place_moves_every_thread_and_says_when_it_cannot() -> None:
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        one = frozenset({min(os.sched_getaffinity(0))})
        assert place(p.pid, one)
        assert os.sched_getaffinity(p.pid) == one
    finally:
        p.kill()
        p.wait()
    assert not place(p.pid, one)  # gone: False, no exception


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="one CPU allowed: no layout")
def test_a_lockstep_run_is_placed_and_gives_the_cpus_back(tmp_path: Path) -> None:
    layout = lockstep_layout()
    assert isinstance(layout, Layout) and len(layout.nodes) == 1
    assert layout.nodes | layout.others == frozenset(os.sched_getaffinity(0))
    assert not layout.nodes & layout.others
    before = os.sched_getaffinity(0)
    code, s = run_hil(RunOptions(seconds=2, out=str(tmp_path / "a"), progress=False))
    assert code == 0 and s["cpus"] is not None and s["cpus"].startswith("nodes on CPU ")
    assert os.sched_getaffinity(0) == before  # run_hil may run again with every CPU
    code, s = run_hil(RunOptions(seconds=2, out=str(tmp_path / "b"), progress=False, pin=False))
    assert code == 0 and s["cpus"] is None
    code, s = run_hil(
        RunOptions(seconds=1, clock="realtime", out=str(tmp_path / "c"), progress=False)
    )
    assert code == 0 and s["cpus"] is None  # realtime: never placed here
