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

Records and counters
    Per executed cycle, into arrays preallocated at construction, and counters that
    cover every cycle: :mod:`firmware.looprecords`.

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

Realtime options (never required): ``cpu_affinity``, ``sched_fifo_priority``, applied
and restored around the loop (:mod:`firmware.realtime`); a failure is reported, never
raised. Warm-up, polling and the grid's phase: the class's docstring.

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

import gc
import time
from collections.abc import Callable
from types import TracebackType
from typing import Literal

from firmware.looprecords import LoopRecords, LoopStats
from firmware.realtime import RealtimeState, apply_realtime, restore_realtime

GcPolicy = Literal["freeze", "disable", "off"]
Overflow = Literal["stop", "ring"]

#: Smallest period accepted (the Python per-cycle path costs a few µs).
MIN_PERIOD_NS = 10_000


def first_deadline(phase_ns: int, period_ns: int, earliest_ns: int) -> int:
    """The first instant ``phase_ns + m·period_ns`` (m whole, of either sign) at or after
    ``earliest_ns``: a grid on a given phase, started no earlier than ``earliest_ns``."""
    return earliest_ns + (phase_ns - earliest_ns) % period_ns


class FixedRateLoop(LoopRecords):
    """Fixed-rate loop on absolute monotonic deadlines; see the module docstring.

    ``period_s``: the period T in seconds (>= 10 µs; the firmware uses 1 ms .. 50 ms).
    ``capacity``: rows of the preallocated per-cycle records (0: record nothing).
    ``spin_margin_s``: busy-wait this long before each deadline (0: pure sleep).
    ``gc_policy``: ``"freeze"`` | ``"disable"`` | ``"off"``.
    ``overflow``: ``"stop"`` (keep the first ``capacity`` cycles) | ``"ring"``.
    ``cpu_affinity``, ``sched_fifo_priority``: optional; failures are reported in
    :attr:`realtime_report`, never raised.
    ``warm``: called once at the start of each spin (not when the wake is at or past
    the deadline): work that brings the step's data and code back into the caches.
    ``warm_lead_s``: with ``warm``, wake this much before the spin margin, so that a
    warm-up longer than the margin ends before the deadline (all of it is spin).
    ``poll``: called over and over in the spin, never in the sleep (a non-blocking read
    of the bus: what arrives is handled before the deadline). All of it counts as spin.
    ``phase_ns``: the grid's phase for ``with loop:`` (:meth:`start`'s ``t0_ns``).
    """

    __slots__ = (
        "_cpu_affinity",
        "_deadline",
        "_gc_froze",
        "_gc_was_enabled",
        "_in_cycle",
        "_k",
        "_pending_skipped",
        "_pending_stall",
        "_phase",
        "_poll",
        "_priority",
        "_rt_saved",
        "_running",
        "_spin",
        "_stop",
        "_wake",
        "_warm",
        "_warm_lead_ns",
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
        poll: Callable[[], None] | None = None,
        phase_ns: int | None = None,
        warm_lead_s: float = 0.0,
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
        self._warm = warm
        if not 0.0 <= warm_lead_s < period_s:
            raise ValueError(f"warm_lead_s must be in [0, period), got {warm_lead_s!r}")
        self._warm_lead_ns = round(warm_lead_s * 1e9)
        self._poll = poll
        self._phase = phase_ns
        self._cpu_affinity = None if cpu_affinity is None else frozenset(cpu_affinity)
        self._priority = sched_fifo_priority
        self._alloc_records(
            period_ns, round(spin_margin_s * 1e9), gc_policy, capacity, overflow == "ring"
        )
        self._running = False
        self._stop = False
        self._gc_was_enabled = True
        self._gc_froze = False
        self._rt_saved = RealtimeState()
        self._reset_counters()

    def _reset_counters(self) -> None:
        self._k = 0
        self._deadline = 0
        self._wake = 0
        self._spin = 0
        self._pending_skipped = 0
        self._pending_stall = 0
        self._in_cycle = False
        self._reset_records()

    # -- properties (cheap: usable for telemetry every cycle) -------------------------

    @property
    def stopped(self) -> bool:
        return self._stop

    # -- lifecycle ---------------------------------------------------------------------

    def start(self, t0_ns: int | None = None) -> None:
        """Apply the GC and realtime policies and fix the grid.

        ``t0_ns``: the grid's phase, an instant the grid passes through; the first
        deadline is the first ``t0_ns + m·T`` (m whole) at least one period after the
        set-up (default: one period after it, any phase; :func:`first_deadline`).
        Counters and records are reset. Pair with :meth:`close` (or use ``with loop:``).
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
                self._realtime_report = apply_realtime(
                    self._cpu_affinity, self._priority, self._rt_saved
                )
        except BaseException:
            self._restore()
            raise
        self._running = True
        earliest = time.monotonic_ns() + self._period_ns
        self._t0 = earliest if t0_ns is None else first_deadline(t0_ns, self._period_ns, earliest)

    def _restore(self) -> None:
        restore_realtime(self._rt_saved)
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
        self.start(self._phase)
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
        lead = self._warm_lead_ns if self._warm is not None else 0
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
                target = deadline - margin - lead
                while now < target:
                    sleep((target - now) * 1e-9)
                    now = mono()
                spin_start = now
                if self._warm is not None and now < deadline:
                    self._warm()  # the step's data and kernels back in cache
                    now = mono()
                poll = self._poll
                while now < deadline:
                    if poll is not None:
                        poll()  # what arrives in the spin is handled before the deadline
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
