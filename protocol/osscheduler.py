"""The calling thread's OS scheduling policy, read back by name.

Both nodes' realtime loops may ask for SCHED_FIFO (``firmware.realtime``,
``plant_emulator.schedule``) and report what they ran under; neither may import the
other, so the read-back lives here, beside the other edges both nodes share (status
files, strict JSON).
"""

from __future__ import annotations

import os

__all__ = ["read_scheduler"]

_POLICY_NAMES = {
    getattr(os, name): name
    for name in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
    if hasattr(os, name)
}


def read_scheduler() -> tuple[str, int]:
    """(policy name, priority) of the calling thread, e.g. ("SCHED_FIFO", 80); a policy
    without a name is its number, and an unreadable one ("unknown (…)", 0)."""
    try:
        policy = os.sched_getscheduler(0)
        priority = os.sched_getparam(0).sched_priority
    except (OSError, AttributeError) as exc:
        return f"unknown ({type(exc).__name__}: {exc})", 0
    return _POLICY_NAMES.get(policy, str(policy)), int(priority)
