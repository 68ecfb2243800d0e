"""The fixed-rate loop's records and counters, and the stats made of them.

Its own room because it changes with what the timing studies read (hil/timing,
docs/timing.md), not with how the loop waits: the per-cycle arrays, preallocated once,
the counters that cover every cycle, and their copies and summary after the run.
:class:`firmware.scheduler.FixedRateLoop` writes them in ``done_cycle``.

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

"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from firmware.realtime import RealtimeReport

I64 = npt.NDArray[np.int64]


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


class LoopRecords:
    """The loop's per-cycle arrays (``capacity`` rows, allocated once) and counters;
    the base of :class:`firmware.scheduler.FixedRateLoop`, whose ``done_cycle``
    writes them, so the per-cycle path reaches them as its own slots."""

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
        "_cycles",
        "_gc_policy",
        "_last_compute",
        "_last_lateness",
        "_longest_run",
        "_margin_ns",
        "_missed_cycles",
        "_period_ns",
        "_realtime_report",
        "_ring",
        "_run",
        "_skipped",
        "_stalls",
        "_t0",
    )

    def _alloc_records(
        self, period_ns: int, margin_ns: int, gc_policy: str, capacity: int, ring: bool
    ) -> None:
        """The loop's settings the stats report and the record arrays, once; ``ring``:
        overwrite the oldest when full."""
        self._period_ns = period_ns
        self._margin_ns = margin_ns
        self._gc_policy = gc_policy
        self._ring = ring
        self._capacity = capacity
        self._a_k = np.zeros(capacity, np.int64)
        self._a_deadline = np.zeros(capacity, np.int64)
        self._a_wake = np.zeros(capacity, np.int64)
        self._a_lateness = np.zeros(capacity, np.int64)
        self._a_compute = np.zeros(capacity, np.int64)
        self._a_spin = np.zeros(capacity, np.int64)
        self._a_missed = np.zeros(capacity, np.bool_)
        self._a_skipped = np.zeros(capacity, np.int64)
        self._a_stall = np.zeros(capacity, np.int64)
        self._realtime_report: RealtimeReport | None = None
        self._t0 = 0
        self._reset_records()

    def _reset_records(self) -> None:
        """The counters at the start of a run (the arrays are overwritten)."""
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
