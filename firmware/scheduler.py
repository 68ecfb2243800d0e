"""The firmware's fixed-rate loop: absolute deadlines on the monotonic clock.

This is the "realtime" clock of the design (``docs/timing.md``): the firmware runs
one cycle per period ``T`` on the grid ``deadline_k = t0 + k*T`` (integers, ns, on
:func:`time.monotonic_ns`). The next deadline is never computed as ``now + T``, so
a late cycle does not shift the ones after it and the period error never
accumulates.

Waiting (sleep-then-spin)
    The loop sleeps with :func:`time.sleep` until ``deadline - spin_margin`` and then
    busy-waits on the clock until ``deadline``. The margin absorbs the usual sleep
    overshoot (timer slack, scheduler wake-up latency); ``spin_margin_s=0`` is a
    pure sleep. How long each wake actually spun is recorded (``spin_ns``). A wake
    is never early: the cycle starts at the first clock reading ``>= deadline``.

Lateness
    ``lateness_k = wake_k - deadline_k`` where ``wake_k`` is the clock reading at
    which cycle ``k`` starts (after the wait). It is ``>= 0`` by construction.

Deadline miss (precise)
    An executed cycle ``k`` *misses* if its work finished after the next deadline,
    ``done_k > deadline_{k+1}``, i.e. ``lateness_k + compute_k > T``. A *skipped*
    deadline (see below) is also a miss. ``misses = missed_cycles + skipped``.

Overrun policy (stalls): skip, never burst
    If, when the loop is about to start cycle ``j``, the clock is already at or past
    ``deadline_{j+1}`` (the cycle would start one period late or more: a stall, by
    a long sleep overshoot or by the previous cycle's overrun), cycle ``j`` is not
    run and no catch-up burst follows. Every deadline up to ``now`` is skipped
    (``j .. m-1`` where ``deadline_m`` is the first deadline in the future), each
    counted as a miss, and the loop waits for ``deadline_m``: it resumes on the
    ORIGINAL grid. The cycle that then runs has grid index ``m`` (``k`` passed to
    the step jumps by ``1 + skipped``), carries ``skipped = m - j`` and
    ``stall_lateness_ns = now - deadline_j`` (how late the stalled start was; if a
    stall repeats before a cycle runs, the first stall's lateness is kept and the
    skip counts add up). A cycle that starts late but less than one period late runs
    immediately; it is a miss if it finishes after the next deadline.

Records
    Per executed cycle, into numpy arrays preallocated at construction
    (``capacity`` rows; nothing is allocated per cycle): ``k``, ``deadline_ns``,
    ``wake_ns``, ``lateness_ns``, ``compute_ns`` (work duration: from the wake to
    :meth:`FixedRateLoop.done_cycle`, which in :meth:`FixedRateLoop.run` is the
    time around the user's step), ``spin_ns``, ``missed``, ``skipped``,
    ``stall_lateness_ns``. When the arrays are full, ``overflow="stop"`` (default)
    stops recording (the first ``capacity`` cycles are kept) and
    ``overflow="ring"`` overwrites the oldest (the last ``capacity`` are kept). The
    counters (cycles, misses, skipped, longest run of consecutive missed deadlines)
    always cover every cycle.

GC policy
    ``"freeze"`` (default): ``gc.collect(); gc.freeze(); gc.disable()`` before the
    loop. A generation-2 collection inside the loop walks every live object and
    costs milliseconds, several periods at 1 ms; the collect starts the loop with
    a clean heap, the freeze moves every start-up object into the permanent
    generation so that any collection that still happens (a library calling
    ``gc.collect()``) only walks objects born in the loop, and the disable stops
    automatic collections. The per-cycle path creates no reference cycles, so
    nothing leaks while the collector is off. ``"disable"``: only
    ``gc.disable()``. ``"off"``: leave the collector alone. On exit (also on an
    exception) the previous state is restored: the collector is re-enabled if it
    was enabled, and the freeze is undone (``gc.unfreeze()``) unless objects were
    already frozen before the loop started (then someone else owns the freeze).

Realtime options (never required)
    ``cpu_affinity`` (``os.sched_setaffinity``) and ``sched_fifo_priority``
    (``os.sched_setscheduler`` with ``SCHED_FIFO``) apply to the calling thread for
    the duration of the loop and are restored on exit. A failure (EPERM without
    CAP_SYS_NICE, EINVAL for a CPU that does not exist, a platform without the
    call) never raises: it is reported in :class:`RealtimeReport`.

Usage::

    loop = FixedRateLoop(0.001, capacity=60_000)
    stats = loop.run(step)  # step(k, deadline_ns) -> bool; False stops

    with FixedRateLoop(0.001, capacity=60_000) as loop:  # interleaved I/O
        while not loop.stopped:
            k, deadline_ns, lateness_ns = loop.wait_next()
            ...  # read feedback, compute, send
            loop.done_cycle()

:meth:`FixedRateLoop.stop` only sets a flag and is safe from a signal handler; the
loop stops at the next cycle boundary (a wait already in progress still completes,
but its cycle is not run).
"""

from __future__ import annotations

import contextlib
import gc
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Literal

import numpy as np
import numpy.typing as npt

GcPolicy = Literal["freeze", "disable", "off"]
Overflow = Literal["stop", "ring"]

I64 = npt.NDArray[np.int64]

#: Smallest period accepted (the Python per-cycle path costs a few µs).
MIN_PERIOD_NS = 10_000


def _err(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


_POLICY_NAMES = {
    getattr(os, name): name
    for name in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
    if hasattr(os, name)
}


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


class _RealtimeState:
    """Previous affinity/scheduler of the calling thread, to restore on exit."""

    __slots__ = ("affinity", "policy", "priority")

    def __init__(self) -> None:
        self.affinity: set[int] | None = None
        self.policy: int | None = None
        self.priority: int = 0


def _read_scheduler() -> tuple[str, int]:
    try:
        policy = os.sched_getscheduler(0)
        priority = os.sched_getparam(0).sched_priority
    except (OSError, AttributeError) as exc:
        return f"unknown ({_err(exc)})", 0
    return _POLICY_NAMES.get(policy, str(policy)), int(priority)


def _apply_realtime(
    cpu_affinity: frozenset[int] | None, priority: int | None, saved: _RealtimeState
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
    policy_name, applied_priority = _read_scheduler()
    return RealtimeReport(
        requested_affinity=cpu_affinity,
        applied_affinity=applied_affinity,
        affinity_error=affinity_error,
        requested_priority=priority,
        applied_policy=policy_name,
        applied_priority=applied_priority,
        priority_error=priority_error,
    )


def _restore_realtime(saved: _RealtimeState) -> None:
    if saved.policy is not None:
        with contextlib.suppress(OSError, ValueError, AttributeError):
            os.sched_setscheduler(0, saved.policy, os.sched_param(saved.priority))
        saved.policy = None
    if saved.affinity is not None:
        with contextlib.suppress(OSError, ValueError, AttributeError):
            os.sched_setaffinity(0, saved.affinity)
        saved.affinity = None


@dataclass(frozen=True)
class CycleRecords:
    """Recorded cycles, oldest first (copies of the loop's arrays). Times in ns."""

    k: I64
    deadline_ns: I64
    wake_ns: I64
    lateness_ns: I64
    compute_ns: I64
    spin_ns: I64
    missed: npt.NDArray[np.bool_]
    skipped: I64
    stall_lateness_ns: I64

    def __len__(self) -> int:
        return len(self.k)

    def wake_lateness_ns(self) -> I64:
        """Lateness of every start attempt, in time order: what cyclictest measures.

        Each executed cycle contributes its ``lateness_ns``; a cycle preceded by a
        stall also contributes, just before it, the stalled start's
        ``stall_lateness_ns`` (``>= T``). cyclictest likewise records one sample
        for a late wake-up and then resumes on its grid.
        """
        stalled = np.flatnonzero(self.skipped > 0)
        return np.insert(self.lateness_ns, stalled, self.stall_lateness_ns[stalled])


@dataclass(frozen=True)
class LoopStats:
    """Summary of a run. Counters cover every cycle; distributions the recorded ones."""

    period_ns: int
    t0_ns: int
    spin_margin_ns: int
    gc_policy: str
    cycles: int  #: executed cycles
    recorded: int  #: rows held in the records
    misses: int  #: missed_cycles + skipped
    missed_cycles: int  #: executed cycles that finished after the next deadline
    skipped: int  #: deadlines skipped by the stall policy
    stalls: int  #: stall events (runs of skipped deadlines)
    longest_miss_run: int  #: most consecutive missed deadlines (executed or skipped)
    lateness_p50_ns: int
    lateness_p99_ns: int
    lateness_max_ns: int
    compute_p50_ns: int
    compute_p99_ns: int
    compute_max_ns: int
    spin_mean_ns: int
    realtime: RealtimeReport | None


class FixedRateLoop:
    """Fixed-rate loop on absolute monotonic deadlines; see the module docstring.

    ``period_s``: the period T in seconds (>= 10 µs; the firmware uses 1 ms .. 50 ms).
    ``capacity``: rows of the preallocated per-cycle records (0: record nothing).
    ``spin_margin_s``: busy-wait this long before each deadline (0: pure sleep).
    ``gc_policy``: ``"freeze"`` | ``"disable"`` | ``"off"``.
    ``overflow``: ``"stop"`` (keep the first ``capacity`` cycles) | ``"ring"``.
    ``cpu_affinity``, ``sched_fifo_priority``: optional; failures are reported in
    :attr:`realtime_report`, never raised.
    ``warm``: called once at the start of each spin (never when the wake is already at
    or past the deadline): read-only work that brings the step's data and code back
    into the caches after the sleep; its time counts as spin.
    """

    __slots__ = (
        "_a_compute",
        "_a_deadline",
        "_a_k",
        "_a_lateness",
        "_a_missed",
        "_a_skipped",
        "_a_spin",
        "_a_stall",
        "_a_wake",
        "_capacity",
        "_cpu_affinity",
        "_cycles",
        "_deadline",
        "_gc_froze",
        "_gc_policy",
        "_gc_was_enabled",
        "_in_cycle",
        "_k",
        "_last_compute",
        "_last_lateness",
        "_longest_run",
        "_margin_ns",
        "_missed_cycles",
        "_pending_skipped",
        "_pending_stall",
        "_period_ns",
        "_priority",
        "_realtime_report",
        "_ring",
        "_rt_saved",
        "_run",
        "_running",
        "_skipped",
        "_spin",
        "_stalls",
        "_stop",
        "_t0",
        "_wake",
        "_warm",
    )

    def __init__(
        self,
        period_s: float,
        capacity: int,
        *,
        spin_margin_s: float = 200e-6,
        gc_policy: GcPolicy = "freeze",
        overflow: Overflow = "stop",
        cpu_affinity: set[int] | frozenset[int] | None = None,
        sched_fifo_priority: int | None = None,
        warm: Callable[[], None] | None = None,
    ) -> None:
        period_ns = round(period_s * 1e9)
        if period_ns < MIN_PERIOD_NS:
            raise ValueError(f"period_s must be >= {MIN_PERIOD_NS / 1e9:g} s, got {period_s!r}")
        if capacity < 0:
            raise ValueError(f"capacity must be >= 0, got {capacity!r}")
        if spin_margin_s < 0:
            raise ValueError(f"spin_margin_s must be >= 0, got {spin_margin_s!r}")
        if gc_policy not in ("freeze", "disable", "off"):
            raise ValueError(f"gc_policy must be 'freeze', 'disable' or 'off', got {gc_policy!r}")
        if overflow not in ("stop", "ring"):
            raise ValueError(f"overflow must be 'stop' or 'ring', got {overflow!r}")
        self._period_ns = period_ns
        self._margin_ns = round(spin_margin_s * 1e9)
        self._warm = warm
        self._gc_policy: GcPolicy = gc_policy
        self._ring = overflow == "ring"
        self._capacity = capacity
        self._cpu_affinity = None if cpu_affinity is None else frozenset(cpu_affinity)
        self._priority = sched_fifo_priority
        self._a_k = np.zeros(capacity, np.int64)
        self._a_deadline = np.zeros(capacity, np.int64)
        self._a_wake = np.zeros(capacity, np.int64)
        self._a_lateness = np.zeros(capacity, np.int64)
        self._a_compute = np.zeros(capacity, np.int64)
        self._a_spin = np.zeros(capacity, np.int64)
        self._a_missed = np.zeros(capacity, np.bool_)
        self._a_skipped = np.zeros(capacity, np.int64)
        self._a_stall = np.zeros(capacity, np.int64)
        self._running = False
        self._stop = False
        self._gc_was_enabled = True
        self._gc_froze = False
        self._rt_saved = _RealtimeState()
        self._realtime_report: RealtimeReport | None = None
        self._t0 = 0
        self._reset_counters()

    def _reset_counters(self) -> None:
        self._k = 0
        self._deadline = 0
        self._wake = 0
        self._spin = 0
        self._pending_skipped = 0
        self._pending_stall = 0
        self._in_cycle = False
        self._cycles = 0
        self._missed_cycles = 0
        self._skipped = 0
        self._stalls = 0
        self._run = 0
        self._longest_run = 0
        self._last_lateness = 0
        self._last_compute = 0

    # -- properties (cheap: usable for telemetry every cycle) -------------------------

    @property
    def period_ns(self) -> int:
        return self._period_ns

    @property
    def t0_ns(self) -> int:
        """Deadline of grid index 0 (valid after :meth:`start`)."""
        return self._t0

    @property
    def stopped(self) -> bool:
        return self._stop

    @property
    def cycles(self) -> int:
        return self._cycles

    @property
    def misses(self) -> int:
        return self._missed_cycles + self._skipped

    @property
    def skipped(self) -> int:
        return self._skipped

    @property
    def last_lateness_ns(self) -> int:
        return self._last_lateness

    @property
    def last_compute_ns(self) -> int:
        return self._last_compute

    @property
    def realtime_report(self) -> RealtimeReport | None:
        """Set by :meth:`start` when a realtime option was requested."""
        return self._realtime_report

    # -- lifecycle ---------------------------------------------------------------------

    def start(self, t0_ns: int | None = None) -> None:
        """Apply the GC and realtime policies and fix the grid.

        ``t0_ns`` is the first deadline (default: one period from now). Counters and
        records are reset. Pair with :meth:`close` (or use ``with loop:``).
        """
        if self._running:
            raise RuntimeError("FixedRateLoop already started")
        self._reset_counters()
        self._stop = False
        self._gc_was_enabled = gc.isenabled()
        self._gc_froze = False
        try:
            if self._gc_policy == "freeze":
                gc.collect()
                if gc.get_freeze_count() == 0:
                    self._gc_froze = True
                gc.freeze()
                gc.disable()
            elif self._gc_policy == "disable":
                gc.disable()
            if self._cpu_affinity is not None or self._priority is not None:
                self._realtime_report = _apply_realtime(
                    self._cpu_affinity, self._priority, self._rt_saved
                )
        except BaseException:
            self._restore()
            raise
        self._running = True
        self._t0 = time.monotonic_ns() + self._period_ns if t0_ns is None else int(t0_ns)

    def _restore(self) -> None:
        _restore_realtime(self._rt_saved)
        if self._gc_froze:
            gc.unfreeze()
            self._gc_froze = False
        if self._gc_was_enabled:
            gc.enable()

    def close(self) -> None:
        """Restore the GC and scheduler state saved by :meth:`start`. Idempotent."""
        if not self._running:
            return
        self._running = False
        if self._in_cycle:  # abandoned mid-cycle (exception or stop): keep the skip count
            self.cancel_cycle()
        self._restore()

    def __enter__(self) -> FixedRateLoop:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def stop(self) -> None:
        """Ask the loop to stop at the next cycle boundary. Safe in a signal handler."""
        self._stop = True

    # -- the per-cycle path (allocation-free) -------------------------------------------

    def wait_next(self) -> tuple[int, int, int]:
        """Wait for the next deadline; return ``(k, deadline_ns, lateness_ns)``.

        Applies the stall policy (module docstring). Must be followed by
        :meth:`done_cycle` when the cycle's work is finished.
        """
        if not self._running:
            raise RuntimeError("FixedRateLoop not started: call start() or use 'with loop:'")
        if self._in_cycle:
            raise RuntimeError("done_cycle() was not called for the previous cycle")
        T = self._period_ns
        t0 = self._t0
        margin = self._margin_ns
        k = self._k
        deadline = t0 + k * T
        mono = time.monotonic_ns
        sleep = time.sleep
        skipped = 0
        stall = 0
        spin = 0
        now = mono()
        while True:
            if now < deadline:
                target = deadline - margin
                while now < target:
                    sleep((target - now) * 1e-9)
                    now = mono()
                spin_start = now
                if self._warm is not None and now < deadline:
                    self._warm()  # the step's data and kernels back in cache
                    now = mono()
                while now < deadline:
                    now = mono()
                spin = now - spin_start
            late = now - deadline
            if late < T:
                break
            # Stall: do not run cycle k late; skip every deadline up to now and
            # resume on the original grid at the first deadline in the future.
            if skipped == 0:
                stall = late
            nxt = (now - t0) // T + 1
            skipped += nxt - k
            k = nxt
            deadline = t0 + k * T
            spin = 0
        self._k = k
        self._deadline = deadline
        self._wake = now
        self._spin = spin
        self._pending_skipped = skipped
        self._pending_stall = stall
        self._last_lateness = late
        self._in_cycle = True
        return k, deadline, late

    def done_cycle(self) -> bool:
        """Close the current cycle (its work is done); record it. Returns ``missed``."""
        done = time.monotonic_ns()
        if not self._in_cycle:
            raise RuntimeError("done_cycle() without wait_next()")
        wake = self._wake
        deadline = self._deadline
        compute = done - wake
        missed = done > deadline + self._period_ns
        n = self._cycles
        cap = self._capacity
        if cap and (n < cap or self._ring):
            i = n % cap
            self._a_k[i] = self._k
            self._a_deadline[i] = deadline
            self._a_wake[i] = wake
            self._a_lateness[i] = wake - deadline
            self._a_compute[i] = compute
            self._a_spin[i] = self._spin
            self._a_missed[i] = missed
            self._a_skipped[i] = self._pending_skipped
            self._a_stall[i] = self._pending_stall
        self._cycles = n + 1
        self._last_compute = compute
        run = self._run
        skipped = self._pending_skipped
        if skipped:
            self._skipped += skipped
            self._stalls += 1
            run += skipped
        if missed:
            self._missed_cycles += 1
            run += 1
        if run > self._longest_run:
            self._longest_run = run
        self._run = run if missed else 0
        self._k += 1
        self._in_cycle = False
        return missed

    def cancel_cycle(self) -> None:
        """Drop a cycle that was waited for but not run; its skipped deadlines count."""
        skipped = self._pending_skipped
        if skipped:
            self._skipped += skipped
            self._stalls += 1
            self._run += skipped
            self._longest_run = max(self._longest_run, self._run)
        self._in_cycle = False

    def run(self, step: Callable[[int, int], bool]) -> LoopStats:
        """Run ``step(k, deadline_ns)`` once per cycle until it returns False or
        :meth:`stop` is called. Applies and restores the policies; returns the stats.

        ``compute_ns`` is the duration of the step call. If ``step`` raises, the
        exception propagates (after the policies are restored) and that cycle is not
        recorded.
        """
        with self:
            while not self._stop:
                k, deadline, _ = self.wait_next()
                if self._stop:
                    self.cancel_cycle()
                    break
                cont = step(k, deadline)
                self.done_cycle()
                if not cont:
                    break
        return self.stats()

    # -- results -------------------------------------------------------------------------

    def records(self) -> CycleRecords:
        """Copies of the recorded cycles, oldest first."""
        n = min(self._cycles, self._capacity)
        if self._ring and self._cycles > self._capacity:
            order = np.roll(np.arange(self._capacity), -(self._cycles % self._capacity))
        else:
            order = np.arange(n)
        return CycleRecords(
            k=self._a_k[order],
            deadline_ns=self._a_deadline[order],
            wake_ns=self._a_wake[order],
            lateness_ns=self._a_lateness[order],
            compute_ns=self._a_compute[order],
            spin_ns=self._a_spin[order],
            missed=self._a_missed[order],
            skipped=self._a_skipped[order],
            stall_lateness_ns=self._a_stall[order],
        )

    def stats(self) -> LoopStats:
        n = min(self._cycles, self._capacity)

        def pct(a: I64, q: float) -> int:
            return int(np.percentile(a[:n], q)) if n else 0

        def mx(a: I64) -> int:
            return int(a[:n].max()) if n else 0

        return LoopStats(
            period_ns=self._period_ns,
            t0_ns=self._t0,
            spin_margin_ns=self._margin_ns,
            gc_policy=self._gc_policy,
            cycles=self._cycles,
            recorded=n,
            misses=self.misses,
            missed_cycles=self._missed_cycles,
            skipped=self._skipped,
            stalls=self._stalls,
            longest_miss_run=self._longest_run,
            lateness_p50_ns=pct(self._a_lateness, 50),
            lateness_p99_ns=pct(self._a_lateness, 99),
            lateness_max_ns=mx(self._a_lateness),
            compute_p50_ns=pct(self._a_compute, 50),
            compute_p99_ns=pct(self._a_compute, 99),
            compute_max_ns=mx(self._a_compute),
            spin_mean_ns=int(self._a_spin[:n].mean()) if n else 0,
            realtime=self._realtime_report,
        )
