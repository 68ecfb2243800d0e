"""Where a lockstep run's processes run: the two nodes on one CPU, the rest on the others.

A lockstep step is a strict sequence: the emulator steps and sends the estimates, the
controller steps and sends the torques, and each waits for the other. The two never
need to run at once, so sharing one CPU costs them no parallelism, and it spares each
frame the cross-CPU wake-up (an inter-processor interrupt, dear on a VM) and the move
of a process's cache to the other core. The bus process, the recorder and the launcher
go to the other CPUs, where their work (the log, run.mcap, progress) runs beside the
chain instead of taking its CPU. docs/timing.md, "The two nodes on one CPU", has it
measured.

The nodes' CPU is the least busy of those this process may use, measured over a short
window at start-up, so that two runs started one after the other on one machine do not
put both their chains on the same CPU. Fewer than two CPUs allowed: nothing is placed.
Realtime runs are never placed here (the firmware's loop has ``[node] cpu_affinity``).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

#: [s] how long the CPUs' busy time is watched to choose the nodes' CPU
WATCH_S = 0.02
_PROC_STAT = Path("/proc/stat")


@dataclass(frozen=True)
class Layout:
    """The CPU the two nodes share and the CPUs of everything else of the run."""

    nodes: frozenset[int]
    others: frozenset[int]

    def describe(self) -> str:
        return (
            f"nodes on CPU {_cpus(self.nodes)}, bus, recorder and launcher on {_cpus(self.others)}"
        )


def _cpus(s: frozenset[int]) -> str:
    return ",".join(str(c) for c in sorted(s))


def busy_ticks(text: str) -> dict[int, int]:
    """Each CPU's busy clock ticks from ``/proc/stat`` text (all but idle and iowait)."""
    out: dict[int, int] = {}
    for line in text.splitlines():
        name, _, rest = line.partition(" ")
        if not (name.startswith("cpu") and name[3:].isdigit()):
            continue
        f = [int(x) for x in rest.split()]
        if len(f) >= 5:
            out[int(name[3:])] = sum(f) - f[3] - f[4]
    return out


def least_busy(allowed: frozenset[int], before: dict[int, int], after: dict[int, int]) -> int:
    """The allowed CPU with the fewest busy ticks between two readings (ties: highest)."""
    return min(sorted(allowed, reverse=True), key=lambda c: after.get(c, 0) - before.get(c, 0))


def lockstep_layout(watch_s: float = WATCH_S) -> Layout | None:
    """The layout for a lockstep run on this machine now; None if fewer than two CPUs
    are allowed or ``/proc/stat`` cannot be read."""
    allowed = frozenset(os.sched_getaffinity(0))
    if len(allowed) < 2:
        return None
    try:
        before = busy_ticks(_PROC_STAT.read_text())
        time.sleep(watch_s)
        after = busy_ticks(_PROC_STAT.read_text())
    except OSError:
        return None
    cpu = least_busy(allowed, before, after)
    return Layout(frozenset({cpu}), allowed - {cpu})


def place(pid: int, cpus: frozenset[int]) -> bool:
    """Every thread of process ``pid`` (0: this one) on ``cpus``; False if the process
    is gone or may not be moved (the run goes on where the scheduler puts it)."""
    tasks = Path(f"/proc/{pid or os.getpid()}/task")
    try:
        tids = [int(t.name) for t in tasks.iterdir()]
    except OSError:
        tids = [pid]
    moved = False
    for tid in tids:
        try:
            os.sched_setaffinity(tid, cpus)
            moved = True
        except OSError:
            pass
    return moved
