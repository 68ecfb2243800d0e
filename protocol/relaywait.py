"""Waits on the relay bus's descriptors, to the microsecond.

``poll`` and ``epoll_wait`` count whole milliseconds, and Python rounds a timeout up to
the next one; ``select`` takes microseconds. The relay bus's clients
(:mod:`protocol.relaybus`, :mod:`protocol.relaydirect`) and the relay with a wire
(:mod:`protocol.arbitration`) wait here. Its own room because both sides of the relay
use it and neither belongs to the other.
"""

from __future__ import annotations

import select
import time
from collections.abc import Callable
from typing import Final

__all__ = ["poll_precisely", "wait_readable"]

_FD_SETSIZE: Final = 1024  #: glibc's: ``select`` holds descriptors below it


def wait_readable(fd: int, timeout: float | None) -> bool:
    """Wait until ``fd`` (a socket, or an epoll: readable when any of its descriptors is)
    is readable, at most ``timeout`` seconds (None: for ever); True if it is.

    To the microsecond: ``poll`` and ``epoll_wait`` count whole milliseconds and Python
    rounds a timeout up to the next one, so a 0.1-ms wait there lasts 1.1 ms and a 5.3-ms
    one 6.1 ms (docs/timing.md, "Waits to the microsecond"); ``select`` takes
    microseconds. A descriptor ``select`` cannot hold (from FD_SETSIZE on) waits in
    ``poll``."""
    if timeout is not None:
        timeout = max(timeout, 0.0)
    if fd < _FD_SETSIZE:
        return bool(select.select((fd,), (), (), timeout)[0])
    p = select.poll()
    p.register(fd, select.POLLIN)
    return bool(p.poll(None if timeout is None else timeout * 1000.0))


def poll_precisely(
    poll_ms: Callable[[int], list[tuple[int, int]]], fd: int, timeout: float
) -> list[tuple[int, int]]:
    """What ``poll_ms(ms)`` (a poll or an epoll of ``fd``, waiting whole milliseconds)
    reports within ``timeout`` seconds, waited to the microsecond: the whole
    milliseconds in the poll itself (a frame that comes meanwhile costs one call), the
    rest in :func:`wait_readable`, then the poll asked at once."""
    deadline = time.monotonic() + timeout
    whole = int(timeout * 1000.0)  # never past the deadline
    if whole >= 1:
        events = poll_ms(whole)
        if events:
            return events
    if wait_readable(fd, deadline - time.monotonic()):
        return poll_ms(0)
    return []
