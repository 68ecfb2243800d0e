"""The OS realtime policy of the fixed-rate loop: CPU affinity and SCHED_FIFO.

Its own room because it changes with the operating system (Linux's
``sched_setaffinity``/``sched_setscheduler``), not with the loop's timing: applied
when the loop starts, read back, restored when it ends.

Realtime options (never required)
    ``cpu_affinity`` (``os.sched_setaffinity``) and ``sched_fifo_priority``
    (``os.sched_setscheduler`` with ``SCHED_FIFO``) apply to the calling thread for
    the duration of the loop and are restored on exit. A failure (EPERM without
    CAP_SYS_NICE, EINVAL for a CPU that does not exist, a platform without the
    call) never raises: it is reported in :class:`RealtimeReport`.

"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass

from protocol.osscheduler import read_scheduler


def _err(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


@dataclass(frozen=True)
class RealtimeReport:
    """What was requested of the scheduler, what is in force, and what failed.

    ``applied_*`` are read back from the OS after the attempt (so they describe the
    state the loop actually ran in); ``*_error`` is ``None`` when the request was
    applied or nothing was requested.
    """

    requested_affinity: frozenset[int] | None
    applied_affinity: frozenset[int] | None
    affinity_error: str | None
    requested_priority: int | None
    applied_policy: str
    applied_priority: int
    priority_error: str | None

    @property
    def ok(self) -> bool:
        return self.affinity_error is None and self.priority_error is None


class RealtimeState:
    """Previous affinity/scheduler of the calling thread, to restore on exit."""

    __slots__ = ("affinity", "policy", "priority")

    def __init__(self) -> None:
        self.affinity: set[int] | None = None
        self.policy: int | None = None
        self.priority: int = 0


def apply_realtime(
    cpu_affinity: frozenset[int] | None, priority: int | None, saved: RealtimeState
) -> RealtimeReport:
    affinity_error: str | None = None
    applied_affinity: frozenset[int] | None = None
    if cpu_affinity is not None:
        try:
            saved.affinity = os.sched_getaffinity(0)
            os.sched_setaffinity(0, cpu_affinity)
        except (OSError, ValueError, OverflowError, TypeError, AttributeError) as exc:
            affinity_error = _err(exc)
    try:
        applied_affinity = frozenset(os.sched_getaffinity(0))
    except (OSError, AttributeError):
        applied_affinity = None
    priority_error: str | None = None
    if priority is not None:
        try:
            saved.policy = os.sched_getscheduler(0)
            saved.priority = os.sched_getparam(0).sched_priority
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, ValueError, OverflowError, TypeError, AttributeError) as exc:
            priority_error = _err(exc)
            saved.policy = None
    policy_name, applied_priority = read_scheduler()
    return RealtimeReport(
        requested_affinity=cpu_affinity,
        applied_affinity=applied_affinity,
        affinity_error=affinity_error,
        requested_priority=priority,
        applied_policy=policy_name,
        applied_priority=applied_priority,
        priority_error=priority_error,
    )


def restore_realtime(saved: RealtimeState) -> None:
    if saved.policy is not None:
        with contextlib.suppress(OSError, ValueError, AttributeError):
            os.sched_setscheduler(0, saved.policy, os.sched_param(saved.priority))
        saved.policy = None
    if saved.affinity is not None:
        with contextlib.suppress(OSError, ValueError, AttributeError):
            os.sched_setaffinity(0, saved.affinity)
        saved.affinity = None
