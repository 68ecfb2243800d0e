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
from dataclasses import dataclass

#: Broadcasts remembered per axis (enough for a median of the intervals).
HISTORY = 16
#: The deadline follows this share of the remembered broadcasts (their phase's quantile).
PHASE_QUANTILE = 0.75
#: Fewest intervals per axis before the stream's period is taken as measured.
MIN_INTERVALS = 3
#: T is a whole multiple of P if T/P is within this of a whole number: the stream's
#: phase then moves at most this share of P from one deadline to the next, were P
#: measured exactly (a jittery stream's P is measured to about 1 %).
MULTIPLE_TOLERANCE = 0.1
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
        """The stream's period P as measured (None before :data:`MIN_INTERVALS`
        intervals of each axis): the remembered span over the periods it holds, each
        interval counted as the whole number of median intervals nearest to it (a
        broadcast lost, or skipped in a stall, makes one interval two), so P is good
        to the broadcasts' jitter divided by the count."""
        gaps: list[int] = []
        for side in (0, 1):
            t = self.instants(side)
            if len(t) <= MIN_INTERVALS:
                return None
            gaps += [b - a for a, b in itertools.pairwise(t)]
        median = sorted(gaps)[len(gaps) // 2]
        if median <= 0:
            return None
        periods = sum(max(1, round(g / median)) for g in gaps)
        return round(sum(gaps) / periods)

    def phase_ns(self, period_ns: int) -> int | None:
        """A broadcast instant of the stream's grid of period ``period_ns``: the newest
        pair's instant moved to the :data:`PHASE_QUANTILE` of every remembered
        broadcast's offset from it (broadcasts come late of their grid, never early:
        the deadline then follows most of them, not the median one)."""
        ref = self.newest_pair_ns()
        if ref is None:
            return None
        half = period_ns // 2
        offsets = sorted(
            (t - ref + half) % period_ns - half for side in (0, 1) for t in self.instants(side)
        )
        return ref + offsets[min(len(offsets) - 1, int(PHASE_QUANTILE * len(offsets)))]

    def newest_pair_ns(self) -> int | None:
        """The instant both axes' newest broadcasts were in: the later of the two."""
        if self._next[0] == 0 or self._next[1] == 0:
            return None
        return max(self.instants(0)[-1], self.instants(1)[-1])


def lead_ns(window_ns: int) -> int:
    """How long after a broadcast its deadline falls: half the sample window, at most
    :data:`LEAD_CEILING_NS` (the sample is then that old at the deadline)."""
    return min(window_ns // 2, LEAD_CEILING_NS)


def whole_multiple(period_ns: int, stream_ns: int) -> bool:
    """T is a whole multiple of the stream's period P (T/P within
    :data:`MULTIPLE_TOLERANCE` of a whole number): every deadline can follow a broadcast."""
    if stream_ns <= 0:
        return False
    ratio = period_ns / stream_ns
    n = round(ratio)
    return n >= 1 and abs(ratio - n) <= MULTIPLE_TOLERANCE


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
    """Lock the grid to the stream if it was measured and T is a whole multiple of
    its period; otherwise a free grid, with the reason."""
    lead = lead_ns(window_ns)
    p = watch.period_ns()
    if p is None or watch.newest_pair_ns() is None:
        why = (
            f"the drives' stream was not measured ({watch.seen(0)} and {watch.seen(1)} "
            f"estimates watched, {MIN_INTERVALS + 1} of each needed)"
        )
        return PhaseDecision(False, why, None, p, lead)
    if not whole_multiple(period_ns, p):
        why = f"T = {period_ns / 1e6:g} ms is not a whole multiple of the stream's {p / 1e6:.3f} ms"
        return PhaseDecision(False, why, None, p, lead)
    # the broadcasts' grid is taken as T/n exactly (n whole): the measured median is
    # only good to the broadcasts' jitter, and the offsets are taken modulo the grid
    pair = watch.phase_ns(period_ns // round(period_ns / p))
    if pair is None:  # pragma: no cover - period_ns() needs both axes seen
        return PhaseDecision(False, "no broadcast pair", None, p, lead)
    why = f"deadlines {lead / 1e3:.0f} µs after the drives' {p / 1e6:.3f}-ms broadcasts"
    return PhaseDecision(True, why, pair + lead, p, lead)
