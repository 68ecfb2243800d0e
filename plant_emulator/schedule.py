"""The twin's OS scheduling on the realtime clock: SCHED_FIFO when asked.

A drive sends its cyclic messages from its own timer on its own processor: nothing the
controller's host runs delays them. The twin shares that host with the firmware under
test, and a firmware loop run SCHED_FIFO (``dualcan jitter --fifo``) takes the CPU from
a SCHED_OTHER twin whenever they meet on one, so the twin's broadcasts, not the
firmware, would be what came late (docs/timing.md, "The twin's broadcasts under
``--fifo``"). ``[emulator] sched_fifo_priority`` runs the twin's loop SCHED_FIFO for the
realtime run and restores the policy after it.

Its own room because it changes with the operating system, not with the drives; the
firmware has its own (``firmware.realtime``), which the emulator may not import; both
read the policy back with :func:`protocol.osscheduler.read_scheduler`. A
failure (EPERM without CAP_SYS_NICE, a platform without the call) never raises: it is
reported in :class:`SchedulerReport`, and the run goes on as SCHED_OTHER.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass

from protocol.osscheduler import read_scheduler


@dataclass(frozen=True)
class SchedulerReport:
    """What was asked of the scheduler and what the loop ran under (read back)."""

    requested_priority: int | None
    policy: str  #: "SCHED_FIFO", "SCHED_OTHER", …, as read back after the attempt
    priority: int
    error: str | None  #: why the request was not applied; None if it was or none was made

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


@contextlib.contextmanager
def fifo(priority: int | None) -> Iterator[SchedulerReport]:
    """The calling thread SCHED_FIFO at ``priority`` for the ``with`` block (None:
    unchanged), its previous policy restored after it; yields what is in force."""
    if priority is None:
        policy, prio = read_scheduler()
        yield SchedulerReport(None, policy, prio, None)
        return
    error: str | None = None
    saved: tuple[int, int] | None = None
    try:
        saved = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        error = f"{type(exc).__name__}: {exc}"
    policy, prio = read_scheduler()
    try:
        yield SchedulerReport(priority, policy, prio, error)
    finally:
        if error is None and saved is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, saved[0], os.sched_param(saved[1]))
