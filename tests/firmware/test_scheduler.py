"""FixedRateLoop: deadline grid, stall/skip accounting, miss definition, GC and
realtime policies, allocation-free cycle path.

Two kinds of tests:
- on a fake clock (the module's ``time`` replaced): exact, deterministic accounting;
- on the real monotonic clock: properties that hold on any machine, however noisy
  (no absolute speeds, no lateness bounds beyond clock resolution).
"""

from __future__ import annotations

import gc
import os
import signal
import time
import tracemalloc
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from support import FakeClock

from firmware import scheduler
from firmware.looprecords import CycleRecords
from firmware.scheduler import FixedRateLoop

MS = 1_000_000


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch) -> FakeClock:
    clock = FakeClock()
    monkeypatch.setattr(scheduler, "time", clock)
    return clock


@pytest.fixture(autouse=True)
def _gc_state_restored() -> Iterator[None]:
    enabled, frozen = gc.isenabled(), gc.get_freeze_count()
    yield
    assert gc.isenabled() == enabled
    assert gc.get_freeze_count() == frozen


def run_n(loop: FixedRateLoop, n: int, work: Callable[[int], None] | None = None) -> None:
    """Run ``n`` executed cycles; ``work(i)`` is called in the i-th executed cycle."""
    count = 0

    def step(k: int, deadline_ns: int) -> bool:
        nonlocal count
        if work is not None:
            work(count)
        count += 1
        return count < n

    loop.run(step)


def assert_on_grid(loop: FixedRateLoop, rec: CycleRecords) -> None:
    T, t0 = loop.period_ns, loop.t0_ns
    assert np.all((rec.deadline_ns - t0) % T == 0)
    assert np.array_equal(rec.deadline_ns, t0 + rec.k * T)
    assert np.array_equal(rec.lateness_ns, rec.wake_ns - rec.deadline_ns)
    # every executed cycle started less than one period late: on its own grid slot
    assert np.array_equal((rec.wake_ns - t0) // T, rec.k)
    # every grid index was either executed or skipped, exactly once
    assert np.array_equal(np.diff(rec.k), 1 + rec.skipped[1:])


def assert_accounting(loop: FixedRateLoop, rec: CycleRecords) -> None:
    s = loop.stats()
    assert s.recorded == len(rec) == s.cycles
    assert s.skipped == int(rec.skipped.sum())
    assert s.missed_cycles == int(rec.missed.sum())
    assert s.misses == s.missed_cycles + s.skipped
    assert s.stalls == int((rec.skipped > 0).sum())
    T = loop.period_ns
    # the miss definition: work finished after the next deadline
    done = rec.wake_ns + rec.compute_ns
    assert np.array_equal(rec.missed, done > rec.deadline_ns + T)
    # grid indices 0 .. k_last: each executed or skipped, exactly once
    assert int(rec.k[0]) == int(rec.skipped[0])
    assert int(rec.k[-1]) + 1 == s.cycles + s.skipped


# -- fake clock: exact accounting ------------------------------------------------------


def test_compute_stall_5ms_at_2ms_skips_two_and_stays_on_grid(fake: FakeClock) -> None:
    loop = FixedRateLoop(0.002, 100, gc_policy="off")
    run_n(loop, 40, lambda i: fake.advance(5 * MS) if i == 20 else None)
    rec = loop.records()
    assert_on_grid(loop, rec)
    assert_accounting(loop, rec)
    assert rec.missed[20] and rec.compute_ns[20] >= 5 * MS
    assert rec.k[20] == 20 and rec.k[21] == 23  # deadlines 21, 22 passed during the stall
    assert rec.skipped[21] == 2 and rec.skipped.sum() == 2
    assert rec.stall_lateness_ns[21] >= 3 * MS  # started >= 5 ms - 2 ms late
    s = loop.stats()
    assert (s.misses, s.missed_cycles, s.skipped, s.longest_miss_run) == (3, 1, 2, 3)
    assert not rec.missed[21:].any()


def test_three_period_stall_skips_three(fake: FakeClock) -> None:
    loop = FixedRateLoop(0.002, 100, gc_policy="off")
    run_n(loop, 40, lambda i: fake.advance(6 * MS) if i == 20 else None)
    rec = loop.records()
    assert_on_grid(loop, rec)
    assert_accounting(loop, rec)
    assert rec.k[21] - rec.k[20] == 4 and rec.skipped[21] == 3
    assert loop.stats().misses == 4 and loop.stats().longest_miss_run == 4


def test_sleep_overshoot_stall_skips_without_a_missed_cycle(fake: FakeClock) -> None:
    loop = FixedRateLoop(0.002, 100, spin_margin_s=200e-6, gc_policy="off")
    fake.overshoots = [0] * 10 + [7 * MS]  # the 11th sleep returns 7 ms late
    run_n(loop, 30)
    rec = loop.records()
    assert_on_grid(loop, rec)
    assert_accounting(loop, rec)
    i = int(np.flatnonzero(rec.skipped)[0])
    # woke 7 ms - 0.2 ms late for deadline j: j .. j+3 passed, resume at j+4
    assert rec.skipped[i] == 4 and rec.k[i] - rec.k[i - 1] == 5
    assert 6.7 * MS <= rec.stall_lateness_ns[i] < 7 * MS
    assert rec.lateness_ns[i] < 0.1 * MS  # then it waited for a future deadline
    assert loop.stats().missed_cycles == 0 and loop.stats().misses == 4


def test_late_within_period_runs_and_misses_iff_lateness_plus_compute_exceeds_T(
    fake: FakeClock,
) -> None:
    T = 2 * MS
    loop = FixedRateLoop(0.002, 100, spin_margin_s=0, gc_policy="off")

    def work(i: int) -> None:
        if i == 10:
            fake.advance(3 * T // 2)  # overruns into the next period: miss
        if i == 20:
            fake.advance(T // 2)  # fine on its own...

    fake.overshoots = [0] * 19 + [T // 2]  # ...but cycle 20 starts T/2 late (+ T/2 = T)
    run_n(loop, 30, work)
    rec = loop.records()
    assert_on_grid(loop, rec)
    assert_accounting(loop, rec)
    assert rec.skipped.sum() == 0
    assert rec.missed[10] and not rec.missed[11]
    assert rec.lateness_ns[11] >= T // 2  # ran immediately, late but within the period
    assert rec.lateness_ns[20] >= T // 2 and rec.missed[20]
    assert loop.stats().misses == 2 and loop.stats().longest_miss_run == 1


def test_overflow_stop_keeps_first_and_ring_keeps_last(fake: FakeClock) -> None:
    a = FixedRateLoop(0.001, 50, gc_policy="off", overflow="stop")
    b = FixedRateLoop(0.001, 50, gc_policy="off", overflow="ring")
    run_n(a, 120)
    run_n(b, 120)
    ra, rb = a.records(), b.records()
    assert a.stats().cycles == b.stats().cycles == 120
    assert len(ra) == len(rb) == 50
    assert np.array_equal(ra.k, np.arange(50))
    assert np.array_equal(rb.k, np.arange(70, 120))


def test_wake_lateness_inserts_stall_sample_before_its_cycle() -> None:
    z = np.zeros(3, np.int64)
    rec = CycleRecords(
        k=np.array([0, 1, 4]),
        deadline_ns=z,
        wake_ns=z,
        lateness_ns=np.array([10, 20, 30]),
        compute_ns=z,
        spin_ns=z,
        missed=np.zeros(3, bool),
        skipped=np.array([0, 0, 2]),
        stall_lateness_ns=np.array([0, 0, 5000]),
    )
    assert rec.wake_lateness_ns().tolist() == [10, 20, 5000, 30]


def test_wait_done_protocol_errors(fake: FakeClock) -> None:
    loop = FixedRateLoop(0.001, 10, gc_policy="off")
    with pytest.raises(RuntimeError):
        loop.wait_next()
    with loop:
        loop.wait_next()
        with pytest.raises(RuntimeError):
            loop.wait_next()
        loop.done_cycle()
        with pytest.raises(RuntimeError):
            loop.done_cycle()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"period_s": 1e-6, "capacity": 10},
        {"period_s": 0.001, "capacity": -1},
        {"period_s": 0.001, "capacity": 10, "spin_margin_s": -1e-6},
        {"period_s": 0.001, "capacity": 10, "gc_policy": "sometimes"},
        {"period_s": 0.001, "capacity": 10, "overflow": "wrap"},
    ],
)
def test_bad_arguments(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        FixedRateLoop(**kwargs)  # type: ignore[arg-type]


# -- GC and realtime policies --------------------------------------------------------


@pytest.mark.parametrize("enabled_before", [True, False])
@pytest.mark.parametrize("policy", ["freeze", "disable", "off"])
def test_gc_policy_applied_inside_and_restored(
    fake: FakeClock, policy: scheduler.GcPolicy, enabled_before: bool
) -> None:
    (gc.enable if enabled_before else gc.disable)()
    try:
        seen: list[tuple[bool, int]] = []
        loop = FixedRateLoop(0.001, 10, gc_policy=policy)
        run_n(loop, 3, lambda i: seen.append((gc.isenabled(), gc.get_freeze_count())))
        enabled, frozen = seen[0]
        assert enabled == (enabled_before if policy == "off" else False)
        assert (frozen > 0) == (policy == "freeze")
        assert gc.isenabled() == enabled_before
        assert gc.get_freeze_count() == 0
    finally:
        gc.enable()


def test_gc_state_restored_when_step_raises(fake: FakeClock) -> None:
    def boom(i: int) -> None:
        if i == 2:
            raise ZeroDivisionError

    loop = FixedRateLoop(0.001, 10)
    with pytest.raises(ZeroDivisionError):
        run_n(loop, 10, boom)
    assert gc.isenabled() and gc.get_freeze_count() == 0
    assert loop.stats().cycles == 2


def test_realtime_options_never_raise_and_are_restored(fake: FakeClock) -> None:
    before = (os.sched_getaffinity(0), os.sched_getscheduler(0), os.sched_getparam(0))
    loop = FixedRateLoop(0.001, 10, cpu_affinity={0}, sched_fifo_priority=1)
    run_n(loop, 3)
    rep = loop.realtime_report
    assert rep is not None
    assert rep.requested_affinity == frozenset({0}) and rep.requested_priority == 1
    if rep.affinity_error is None:
        assert rep.applied_affinity == frozenset({0})
    if rep.priority_error is None:
        assert rep.applied_policy == "SCHED_FIFO" and rep.applied_priority == 1
    else:
        assert rep.applied_policy != "SCHED_FIFO"
    after = (os.sched_getaffinity(0), os.sched_getscheduler(0), os.sched_getparam(0))
    assert after == before


def test_realtime_failures_are_reported(fake: FakeClock, monkeypatch: pytest.MonkeyPatch) -> None:
    def eperm(*args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", eperm)
    loop = FixedRateLoop(0.001, 10, cpu_affinity={4095}, sched_fifo_priority=50)
    run_n(loop, 2)
    rep = loop.realtime_report
    assert rep is not None and not rep.ok
    assert rep.priority_error is not None and "PermissionError" in rep.priority_error
    assert rep.affinity_error is not None  # CPU 4095 does not exist here
    assert rep.applied_policy != "SCHED_FIFO"
    assert rep.applied_affinity == frozenset(os.sched_getaffinity(0))


def test_invalid_priority_is_reported(fake: FakeClock) -> None:
    loop = FixedRateLoop(0.001, 10, sched_fifo_priority=1000)
    run_n(loop, 2)
    rep = loop.realtime_report
    assert rep is not None and rep.priority_error is not None and rep.affinity_error is None


# -- real clock -------------------------------------------------------------------------


def test_real_injected_stall_is_a_miss_and_grid_holds() -> None:
    loop = FixedRateLoop(0.002, 200)
    run_n(loop, 40, lambda i: time.sleep(0.005) if i == 20 else None)
    rec = loop.records()
    assert_on_grid(loop, rec)
    assert_accounting(loop, rec)
    assert rec.missed[20] and rec.compute_ns[20] >= 5 * MS
    assert rec.skipped[21] >= 2
    T = loop.period_ns
    # the skip decision: every deadline up to the stalled start was skipped, the
    # cycle that ran was the first deadline in the future at that moment
    first = rec.deadline_ns[20] + T
    decided = first + rec.stall_lateness_ns[21]
    assert decided >= rec.wake_ns[20] + rec.compute_ns[20]
    # the lower bound holds unless the machine stalls again before cycle 21 (then the
    # skips add up and cycle 21 lands later); the fake-clock tests pin it exactly
    assert decided < rec.deadline_ns[21]
    assert rec.deadline_ns[21] == first + rec.skipped[21] * T


def test_real_three_period_stall_skips_at_least_three() -> None:
    loop = FixedRateLoop(0.002, 200)
    run_n(loop, 40, lambda i: time.sleep(0.006) if i == 20 else None)
    rec = loop.records()
    assert_on_grid(loop, rec)
    assert_accounting(loop, rec)
    assert rec.skipped[21] >= 3
    T = loop.period_ns
    decided = rec.deadline_ns[20] + T + rec.stall_lateness_ns[21]
    # Exactly this many if the machine does not stall again before cycle 21 runs; a
    # second stall adds its skips to the count (module docstring), never fewer. The
    # grid check above pins where cycle 21 landed. (Seen once in CI: 6 against 5.)
    assert rec.skipped[21] >= (decided - (rec.deadline_ns[20] + T)) // T + 1


@pytest.mark.parametrize("margin", [200e-6, 0.0])
def test_real_lateness_never_negative_1s_at_1ms(margin: float) -> None:
    loop = FixedRateLoop(0.001, 2000, spin_margin_s=margin)
    t_end = time.monotonic_ns() + 1_000 * MS
    loop.run(lambda k, d: d < t_end)
    rec = loop.records()
    assert len(rec) > 100
    assert rec.lateness_ns.min() >= -50_000
    assert rec.wake_lateness_ns().min() >= -50_000
    assert rec.spin_ns.min() >= 0
    assert_on_grid(loop, rec)
    assert_accounting(loop, rec)


def test_real_no_drift_with_variable_work() -> None:
    """A ``next = now + T`` loop would fall behind the grid by the work every cycle."""
    rng = np.random.default_rng(1)
    work_ns = rng.integers(0, 300_000, 2000)

    def work(i: int) -> None:
        end = time.monotonic_ns() + int(work_ns[i % len(work_ns)])
        while time.monotonic_ns() < end:
            pass

    loop = FixedRateLoop(0.001, 2000)
    run_n(loop, 1500, work)
    rec = loop.records()
    assert_on_grid(loop, rec)
    assert_accounting(loop, rec)
    off = rec.wake_ns - (loop.t0_ns + rec.k * loop.period_ns)
    half = len(off) // 2
    growth = np.median(off[half:]) - np.median(off[:half])
    assert abs(growth) < 0.1 * loop.period_ns
    # the last cycle's grid index is where the wall clock says it is
    assert (rec.wake_ns[-1] - loop.t0_ns) // loop.period_ns == rec.k[-1]


def test_real_spin_margin_spins_and_pure_sleep_does_not() -> None:
    spun = {}
    for margin in (200e-6, 0.0):
        loop = FixedRateLoop(0.001, 600, spin_margin_s=margin)
        run_n(loop, 500)
        spun[margin] = float(np.median(loop.records().spin_ns))
    assert spun[200e-6] > 0
    assert spun[0.0] < spun[200e-6]


@pytest.mark.parametrize("during", ["step", "wait"])
def test_stop_from_signal_handler(during: str) -> None:
    """SIGALRM -> loop.stop(): the loop ends at the next cycle boundary.

    The signal is raised in cycle 5, either at once (handled inside the step) or
    0.3 ms later (handled during the wait for cycle 6, which is then not run).
    """
    loop = FixedRateLoop(0.001, 10)

    def step(k: int, deadline_ns: int) -> bool:
        if loop.cycles == 5:
            if during == "step":
                os.kill(os.getpid(), signal.SIGALRM)
            else:
                signal.setitimer(signal.ITIMER_REAL, 0.0003)
        return loop.cycles < 1000

    old = signal.signal(signal.SIGALRM, lambda signum, frame: loop.stop())
    try:
        stats = loop.run(step)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    assert loop.stopped
    assert stats.cycles == 6


@pytest.mark.parametrize(("capacity", "overflow"), [(10_000, "stop"), (500, "stop"), (500, "ring")])
def test_cycle_path_does_not_allocate(capacity: int, overflow: scheduler.Overflow) -> None:
    n, warm = 10_000, 1_000
    mem = np.zeros(2, np.int64)

    def step(k: int, deadline_ns: int) -> bool:
        i = loop.cycles
        if i == warm:
            mem[0] = tracemalloc.get_traced_memory()[0]
        elif i == n - 1:
            mem[1] = tracemalloc.get_traced_memory()[0]
        return i < n - 1

    loop = FixedRateLoop(0.0001, capacity, overflow=overflow)
    tracemalloc.start()
    try:
        loop.run(step)
    finally:
        tracemalloc.stop()
    assert loop.cycles == n
    # a per-cycle allocation that is kept would grow by >= 9000 x (tens of bytes)
    assert mem[1] - mem[0] < 4096, f"traced memory grew by {mem[1] - mem[0]} bytes"
