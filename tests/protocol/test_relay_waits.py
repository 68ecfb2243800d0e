"""The relay bus waits to the microsecond: ``recv(timeout)`` lasts about its timeout, on
both paths, and not the next whole millisecond that ``poll`` and ``epoll_wait`` count in
(docs/timing.md, "Waits to the microsecond")."""

from __future__ import annotations

import os
import resource
import select
import socket
import statistics
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from protocol.relay import Relay
from protocol.relaybus import RelayBus
from protocol.relaywait import poll_precisely, wait_readable


@pytest.fixture
def relay(sockdir: Path) -> Iterator[Relay]:
    r = Relay(sockdir / "bus.sock").start()
    try:
        yield r
    finally:
        r.stop()


def wait_spread(bus: RelayBus, short: float, long: float, rounds: int = 40) -> float:
    """Median of (a ``long`` wait − a ``short`` one) on a quiet bus [s], alternated, so
    the machine's stalls fall on both alike."""
    diffs = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        assert bus.recv(short) is None
        t1 = time.perf_counter()
        assert bus.recv(long) is None
        diffs.append((time.perf_counter() - t1) - (t1 - t0))
    return statistics.median(diffs)


@pytest.mark.parametrize(("short", "long"), [(0.0002, 0.0008), (0.0012, 0.0018)])
@pytest.mark.parametrize("direct", [True, False], ids=["direct", "relayed"])
def test_recv_waits_follow_the_timeout_to_the_microsecond(
    relay: Relay, direct: bool, short: float, long: float
) -> None:
    # 0.2 and 0.8 ms both round up to one whole millisecond in poll/epoll_wait, 1.2 and
    # 1.8 ms to two, so there each pair lasts alike; here the two differ by 0.6 ms
    # (the whole milliseconds waited in the poll, the rest in select)
    peer = RelayBus(str(relay.path))  # with a peer, the direct bus has a link to wait on
    bus = RelayBus(str(relay.path), direct=direct)
    try:
        assert bus.direct is direct
        assert wait_spread(bus, short, long) > 0.0004
    finally:
        bus.shutdown()
        peer.shutdown()


def test_poll_precisely_returns_what_the_poll_reports() -> None:
    """A frame inside the whole milliseconds is the poll's own answer (one call); on a
    quiet descriptor the poll is asked for whole milliseconds only, never more."""
    a, b = socket.socketpair()
    with a, b:
        p = select.poll()
        p.register(a.fileno(), select.POLLIN)
        asked: list[int] = []

        def poll_ms(ms: int) -> list[tuple[int, int]]:
            asked.append(ms)
            return p.poll(ms)

        assert poll_precisely(poll_ms, a.fileno(), 0.0025) == [] and asked == [2]
        b.send(b"x")
        asked.clear()
        assert poll_precisely(poll_ms, a.fileno(), 0.0025) == [(a.fileno(), select.POLLIN)]
        assert asked == [2]  # answered by the poll itself: no select, no second poll


def test_wait_readable_reports_readiness_and_times_out() -> None:
    a, b = socket.socketpair()
    with a, b:
        assert wait_readable(a.fileno(), 0.0) is False
        assert wait_readable(a.fileno(), 0.001) is False
        b.send(b"x")
        assert wait_readable(a.fileno(), None) is True
        assert wait_readable(a.fileno(), -1.0) is True  # a negative timeout asks now


def test_wait_readable_beyond_select_s_descriptors() -> None:
    """A descriptor from FD_SETSIZE (1024) on, which ``select`` cannot hold, waits in
    ``poll`` and still answers."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    high = 1500
    if hard != resource.RLIM_INFINITY and hard <= high:
        pytest.skip(f"RLIMIT_NOFILE hard limit {hard} leaves no descriptor {high}")
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, high + 1), hard))
    a, b = socket.socketpair()
    try:
        os.dup2(a.fileno(), high)
        assert wait_readable(high, 0.0) is False
        b.send(b"x")
        assert wait_readable(high, 1.0) is True
    finally:
        os.close(high)
        a.close()
        b.close()
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
