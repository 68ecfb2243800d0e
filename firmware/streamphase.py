"""The deadlines' phase: the realtime grid put just after the drives' broadcasts.

With the ``cyclic`` feedback source the sample of deadline k is the newest estimate
of each axis (:class:`firmware.sampling.CyclicFeedback`). An ODrive broadcasts its
estimates every ``encoder_rate_ms`` at a phase of its own; on a grid ``t0 + k·T``
started at an arbitrary instant the newest broadcast is anywhere up to a stream
period P old at the deadline, and past the sample window on most deadlines once P is
more than twice the window (docs/timing.md, "Feedback source"). At T = 1 ms the window
is 250 µs and ODrive's fastest stream is 1 ms: three deadlines in four wait for the
next broadcast, and the torque then leaves too late for a regular interval.

A SYNC-driven CAN master avoids that by sampling at a fixed offset from the drives'
instants; the firmware does the same with the grid's origin. Before the loop starts it
watches the stream (the drives broadcast in every state, from power-on), measures P
from the intervals between broadcasts, and, when T is a whole multiple of P, puts
the grid on the phase of ``s + lead``: ``s`` a broadcast instant (the later of the
two axes': both must be in), ``lead`` a margin for the frames to cross the bus and be
read; the first deadline is the first ``s + lead + m·T`` after the loop's set-up. Every
deadline then falls ``lead`` after a broadcast, and the grid stays absolute
(``t0 + k·T``, docs/timing.md "The loop's policies"): nothing moves once it runs.

That holds while the drives' clock and ours keep one rate: true of the emulator (one
host's monotonic clock). A drive's own oscillator drifts against ours (crystals are
specified to tens of ppm: 50 ppm walks the phase 50 µs a second), so on real drives
the broadcast walks across the window; the sampling rules then see stale samples
(the core coasts, counted) and the stale limit faults a run whose samples stay stale.
A slow phase correction of the grid is not built (docs/timing.md says so).

Pure: instants in, instants out (ns, one clock); no clock read, no I/O.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

#: Broadcasts remembered per axis (enough for a median of the intervals).
HISTORY = 64
#: The deadline follows this share of the remembered broadcasts (their phase's quantile).
PHASE_QUANTILE = 0.75
#: Fewest intervals per axis before the stream's period is taken as measured.
MIN_INTERVALS = 3
#: The broadcasts keep one phase on a grid if the mean of their phases as unit vectors is
#: at least this long: late jitter spread evenly over 0.6 of the grid's period still
#: gives 0.5; a grid 2 % off the stream's walks 64 broadcasts 1.3 times round (0.2).
MIN_COHERENCE = 0.5
#: A grid T/n is a candidate if the measured (median) period is within this share of it.
GRID_SPREAD = 0.25
#: The lead is half the sample window, at most this [ns]: the bus crossing and the read.
LEAD_CEILING_NS = 250_000
_NEVER = -(1 << 62)


class StreamWatch:
    """The last :data:`HISTORY` broadcast instants of each axis [ns] (preallocated)."""

    __slots__ = ("_next", "_t")

    def __init__(self) -> None:
        self._t = [[_NEVER] * HISTORY, [_NEVER] * HISTORY]
        self._next = [0, 0]

    def received(self, side: int, taken_ns: int) -> None:
        """An estimate of axis ``side`` taken (stamped on the bus) at ``taken_ns``."""
        i = self._next[side]
        self._t[side][i % HISTORY] = taken_ns
        self._next[side] = i + 1

    def seen(self, side: int) -> int:
        """How many estimates of axis ``side`` were watched."""
        return self._next[side]

    def instants(self, side: int) -> list[int]:
        """The remembered instants of axis ``side``, oldest first."""
        n = self._next[side]
        ring = self._t[side]
        return [ring[j % HISTORY] for j in range(max(0, n - HISTORY), n)]

    def reset(self) -> None:
        """Forget every broadcast (watch a steady stream afresh)."""
        self._next[0] = self._next[1] = 0

    def full(self) -> bool:
        """:data:`HISTORY` broadcasts of each axis watched."""
        return min(self._next) >= HISTORY

    def period_ns(self) -> int | None:
        """The stream's period as measured: the median interval between broadcasts of
        both axes (None before :data:`MIN_INTERVALS` intervals of each)."""
        gaps: list[int] = []
        for side in (0, 1):
            t = self.instants(side)
            if len(t) <= MIN_INTERVALS:
                return None
            gaps += [b - a for a, b in itertools.pairwise(t)]
        return sorted(gaps)[len(gaps) // 2]

    def coherence(self, grid_ns: int) -> tuple[float, int]:
        """How well every remembered broadcast keeps one phase on a grid of period
        ``grid_ns``: the length R of the mean of their phases as unit vectors (1: one
        instant of the grid each; a grid a few % off walks them round the circle over
        the remembered span, R near 0), and that mean phase as an instant [ns]."""
        ref = self.newest_pair_ns()
        if ref is None or grid_ns <= 0:
            return 0.0, 0
        c = s = 0.0
        n = 0
        for side in (0, 1):
            for t in self.instants(side):
                a = math.tau * ((t - ref) % grid_ns) / grid_ns
                c += math.cos(a)
                s += math.sin(a)
                n += 1
        mean = math.atan2(s, c) % math.tau
        return math.hypot(c, s) / n, ref + round(mean / math.tau * grid_ns)

    def phase_ns(self, grid_ns: int) -> int | None:
        """A broadcast instant of the stream's grid of period ``grid_ns``: the mean
        phase moved to the :data:`PHASE_QUANTILE` of every remembered broadcast's
        offset from it (broadcasts come late of their grid, never early: the deadline
        then follows most of them, not the mean one)."""
        r, mean = self.coherence(grid_ns)
        if r == 0.0:
            return None
        half = grid_ns // 2
        offsets = sorted(
            (t - mean + half) % grid_ns - half for side in (0, 1) for t in self.instants(side)
        )
        return mean + offsets[min(len(offsets) - 1, int(PHASE_QUANTILE * len(offsets)))]

    def newest_pair_ns(self) -> int | None:
        """The instant both axes' newest broadcasts were in: the later of the two."""
        if self._next[0] == 0 or self._next[1] == 0:
            return None
        return max(self.instants(0)[-1], self.instants(1)[-1])


def lead_ns(window_ns: int) -> int:
    """How long after a broadcast its deadline falls: half the sample window, at most
    :data:`LEAD_CEILING_NS` (the sample is then that old at the deadline)."""
    return min(window_ns // 2, LEAD_CEILING_NS)


def stream_grid(watch: StreamWatch, period_ns: int) -> tuple[int, float] | None:
    """The grid T/n (n whole, ≥ 1) the broadcasts keep best, among the whole numbers
    nearest T over the measured period, and its coherence R (None: not measured).
    Every deadline can follow a broadcast only on such a grid: T a whole multiple of
    the stream's period."""
    p = watch.period_ns()
    if p is None or p <= 0:
        return None
    n0 = round(period_ns / p)
    best: tuple[int, float] | None = None
    for n in (n0 - 1, n0, n0 + 1):
        # a grid the measured period is near (a stream slower than the loop has none)
        if n >= 1 and abs(period_ns / n - p) <= GRID_SPREAD * period_ns / n:
            r, _ = watch.coherence(period_ns // n)
            if best is None or r > best[1]:
                best = (period_ns // n, r)
    return best


@dataclass(frozen=True)
class PhaseDecision:
    """Where the grid starts and why (controller.json ``phase``)."""

    locked: bool
    why: str
    #: a deadline of the grid, ``lead`` after a broadcast (the loop starts on its phase:
    #: :meth:`firmware.scheduler.FixedRateLoop.start`); None: a free grid
    phase_ns: int | None
    stream_period_ns: int | None
    lead_ns: int


def decide_phase(watch: StreamWatch, period_ns: int, window_ns: int) -> PhaseDecision:
    """Lock the grid to the stream if its broadcasts keep one phase (coherence at least
    :data:`MIN_COHERENCE`) on a grid of T/n; otherwise a free grid, with the reason."""
    lead = lead_ns(window_ns)
    p = watch.period_ns()
    grid = stream_grid(watch, period_ns)
    if p is None:
        why = (
            f"the drives' stream was not measured ({watch.seen(0)} and {watch.seen(1)} "
            f"estimates watched, {MIN_INTERVALS + 1} of each needed)"
        )
        return PhaseDecision(False, why, None, p, lead)
    if grid is None:
        why = (
            f"T = {period_ns / 1e6:g} ms is not a whole multiple of the stream's "
            f"{p / 1e6:.3f} ms (a stream slower than the loop)"
        )
        return PhaseDecision(False, why, None, p, lead)
    grid_ns, r = grid
    if r < MIN_COHERENCE:
        why = (
            f"T = {period_ns / 1e6:g} ms is not a whole multiple of the stream's "
            f"{p / 1e6:.3f} ms (its broadcasts keep no phase on a {grid_ns / 1e6:.3f}-ms "
            f"grid: coherence {r:.2f} < {MIN_COHERENCE})"
        )
        return PhaseDecision(False, why, None, p, lead)
    phase = watch.phase_ns(grid_ns)
    if phase is None:  # pragma: no cover - coherence > 0 needs both axes seen
        return PhaseDecision(False, "no broadcast pair", None, p, lead)
    why = (
        f"deadlines {lead / 1e3:.0f} µs after the drives' broadcasts every "
        f"{grid_ns / 1e6:g} ms (measured {p / 1e6:.3f} ms, coherence {r:.2f})"
    )
    return PhaseDecision(True, why, phase + lead, p, lead)
