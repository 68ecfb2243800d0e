"""The twin's SCHED_FIFO on the realtime clock (plant_emulator.schedule).

What the OS permits decides the outcome (SCHED_FIFO needs CAP_SYS_NICE), so each test
first asks the OS itself, in a thread of its own, and then checks the branch that
applies: applied and read back while it runs and restored after, or refused and
reported with the reason. Either branch asserts; neither is skipped.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from hil.timing.jitter import twin_priority
from hil.timing.options import JitterOptions
from plant_emulator.config import EmulatorNodeConfig
from plant_emulator.schedule import fifo
from protocol.configtools import ConfigError
from protocol.osscheduler import read_scheduler
from tests.support import Nodes


def _in_thread(fn: Any) -> Any:
    """``fn()`` in a new thread (a policy set there leaves pytest's thread alone)."""
    out: list[Any] = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join(10)
    return out[0]


def _fifo_permitted() -> bool:
    def probe() -> bool:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except (OSError, AttributeError):
            return False
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return True

    return bool(_in_thread(probe))


def test_fifo_applies_reads_back_and_restores_or_says_why_not() -> None:
    def body() -> tuple[Any, tuple[str, int], tuple[str, int]]:
        before = read_scheduler()
        with fifo(7) as rep:
            inside = read_scheduler()
        return rep, inside, (before, read_scheduler())

    rep, inside, (before, after) = _in_thread(body)
    assert before == ("SCHED_OTHER", 0) and after == before  # restored either way
    assert rep.requested_priority == 7
    if _fifo_permitted():
        assert rep.error is None and (rep.policy, rep.priority) == ("SCHED_FIFO", 7)
        assert inside == ("SCHED_FIFO", 7)
    else:
        assert rep.error and "Error" in rep.error  # e.g. "PermissionError: …"
        assert inside == ("SCHED_OTHER", 0) and rep.policy == "SCHED_OTHER"


def test_no_priority_changes_nothing() -> None:
    def body() -> Any:
        with fifo(None) as rep:
            return rep, read_scheduler()

    rep, inside = _in_thread(body)
    assert rep.requested_priority is None and rep.error is None
    assert inside == ("SCHED_OTHER", 0) == (rep.policy, rep.priority)


@pytest.mark.parametrize("bad", [0, 100, -1, True, 1.5, "80"])
def test_the_priority_is_a_whole_number_1_to_99(bad: object) -> None:
    with pytest.raises(ConfigError, match="sched_fifo_priority"):
        EmulatorNodeConfig(sched_fifo_priority=bad)  # type: ignore[arg-type]
    assert EmulatorNodeConfig(sched_fifo_priority=1).sched_fifo_priority == 1
    assert EmulatorNodeConfig().sched_fifo_priority is None


def test_jitter_puts_the_twin_one_below_the_loop_unless_the_config_decides(
    tmp_path: Path,
) -> None:
    assert twin_priority(JitterOptions(fifo=80)) == 79
    assert twin_priority(JitterOptions(fifo=1)) == 1  # never 0: that is not SCHED_FIFO
    assert twin_priority(JitterOptions()) is None
    cfg = tmp_path / "c.toml"
    cfg.write_text("[emulator]\nsched_fifo_priority = 5\n")
    assert twin_priority(JitterOptions(fifo=80, config=str(cfg))) is None  # the file's 5


def _summary_when_idle(nodes: Nodes, tmp_path: Path, name: str, clock: str) -> dict[str, Any]:
    url = nodes.remote_url()
    out = tmp_path / f"{name}.json"
    p = nodes.spawn(name, "emulator", "--interface", "remote", "--channel", url,
                    "--clock", clock, "--fifo", "3", "--idle-exit", "1s",
                    "--summary", str(out))  # fmt: skip
    seen: set[tuple[int, int]] = set()
    end = time.monotonic() + 60
    while p.poll() is None and time.monotonic() < end:  # its main thread, from outside
        try:
            seen.add((os.sched_getscheduler(p.pid), os.sched_getparam(p.pid).sched_priority))
        except OSError:
            break  # exited between the poll and the read
        time.sleep(0.02)
    p.wait(30)
    s: dict[str, Any] = json.loads(out.read_text())
    s["_seen"] = seen
    return s


def test_the_realtime_twin_runs_fifo_and_lockstep_never(nodes: Nodes, tmp_path: Path) -> None:
    nodes.spawn("bus", "bus", "--port", "0")
    rt = _summary_when_idle(nodes, tmp_path, "rt", "realtime")
    ls = _summary_when_idle(nodes, tmp_path, "ls", "lockstep")
    assert ls["scheduler"] is None and (os.SCHED_FIFO, 3) not in ls["_seen"]
    sch = rt["scheduler"]
    assert sch["requested_priority"] == 3
    if _fifo_permitted():
        assert (sch["policy"], sch["priority"], sch["error"]) == ("SCHED_FIFO", 3, None)
        assert (os.SCHED_FIFO, 3) in rt["_seen"]  # while it ran
    else:
        assert sch["error"] and sch["policy"] == "SCHED_OTHER"
        assert "SCHED_FIFO not applied" in nodes.text("rt")


def test_the_jitter_table_names_the_twins_policy() -> None:
    from hil.timing.table import _loop_line

    loop = {"policy": "SCHED_FIFO", "priority": 80, "affinity": [0, 1]}
    rt: dict[str, Any] = {"spin_margin_ns": 200_000, "gc_policy": "freeze", "errors": []}
    rt["applied"] = loop
    assert _loop_line({**rt, "twin": None}).endswith("SCHED_FIFO 80, CPUs [0, 1]")
    applied = {"requested_priority": 79, "policy": "SCHED_FIFO", "priority": 79, "error": None}
    assert _loop_line({**rt, "twin": applied}).endswith("; twin: SCHED_FIFO 79")
    refused = {**applied, "policy": "SCHED_OTHER", "priority": 0, "error": "PermissionError: x"}
    assert _loop_line({**rt, "twin": refused}).endswith(
        "; twin: NOT SCHED_FIFO 79: PermissionError: x"
    )
