"""Irregular sampling: which intervals satisfy model (5), and what the loop does.

Model (5), ν_k = ν_k−1 + f(ν_k−1) + G τ_k−1 + ε_k, holds for an interval of exactly
T with τ_k−1 in force over it. On a realtime clock that is a property of each
interval, measured by the node (docs/architecture.md, "Irregular sampling"):

* the **sample** of deadline k is *fresh* if it was taken within the sample window
  of the deadline: with the ``rtr`` feedback source, the RTR replies of both axes
  to this deadline's request arrived within the window after it (otherwise the
  newest estimate predates the request); with the ``cyclic`` source, the newest
  cyclic estimate of each axis was taken at most the window before the deadline,
  or arrives at most the window after it (:class:`CyclicFeedback`); otherwise it is
  *stale*. The sample's instant is when both replies were in (``rtr``) or the older
  of the two estimates' bus times (``cyclic``);
* the interval k−1 → k is **regular** only if the loop ran at k−1 and at k with no
  deadline skipped between, both samples are fresh, τ_k−1 was handed to the bus
  within ``tolerance``·T of deadline k−1, and the two samples are T apart to
  within ``tolerance``·T.

What the node does with each (:func:`control_instant`): on a regular interval the
core steps and the estimator (12) learns; on any other interval with a fresh sample
the law (14)/(7) runs on the fresh (current) data but the estimator does not learn;
on a stale sample the core *coasts*: zero torque for the period (it still feeds the
drives' watchdogs), the reference advances as for a skipped instant, and the stale
limit faults the run if staleness persists. :func:`classify_interval` is pure;
:class:`SamplingPolicy` keeps the previous instant and the counts (preallocated).

Each decision, with the deadline k and what the core did (:func:`instant_flags`),
goes on the bus in the node's Controller_Instant frame, and ``dualcan replay`` runs
a realtime log through :func:`skip_to` and :func:`control_instant` as the node does.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from protocol import frametable

if TYPE_CHECKING:  # the launcher imports the node's config: not filterpy with it
    from firmware.core.controller import Controller

#: Why an interval k−1 → k is what it is; index into ``SamplingPolicy.counts``.
#: The first reason that applies is the one counted, in this order.
INTERVAL_REASONS = (
    "regular",
    "first",  # no previous instant: k = first executed cycle
    "stale-sample",  # this deadline's replies did not arrive in the window: coast
    "skipped-deadline",  # deadlines skipped between k−1 and k (a stall)
    "stale-previous",  # the sample of k−1 was stale (its instant coasted)
    "late-torque",  # τ_k−1 was sent later than tolerance·T after deadline k−1
    "irregular-spacing",  # the samples were not T apart to within tolerance·T
)
REGULAR, FIRST, STALE_SAMPLE, SKIPPED, STALE_PREVIOUS, LATE_TORQUE, SPACING = range(7)
DEFAULT_TOLERANCE = 0.25  #: fraction of T; the sample window is at most T/4 too
#: Where the realtime loop's feedback comes from (``[node] feedback``); ``auto`` is
#: resolved to one of the other two before the loop starts (firmware.loops).
FEEDBACK_SOURCES = ("rtr", "cyclic", "auto")
_NEVER = -(1 << 62)  # [ns]: no estimate yet


class CyclicFeedback:
    """The ``cyclic`` feedback source: the newest cyclic estimate of each axis, and
    whether it makes a fresh sample at a deadline (one clock, ns; no I/O).

    An ODrive broadcasts Get_Encoder_Estimates every ``encoder_rate_ms`` at a phase
    of its own; the firmware's deadline falls anywhere between two of them. The
    sample of a deadline is the newest estimate of each axis; its instant is the
    older of the two (the sample is as old as its older half). It is **fresh** if
    that instant lies no earlier than ``window_ns`` before the deadline: the same
    window an RTR reply has after it, so both sources put the sample within the
    window of the deadline. A stream at most twice the window apart always gives a
    fresh sample: the newest estimate is within the window before the deadline,
    or the next one arrives within the window after it (the node listens, it sends
    nothing). Regularity then follows :func:`classify_interval` on the instants,
    as for the ``rtr`` source: two samples T apart to within ``tolerance``·T.
    """

    def __init__(self, window_ns: int) -> None:
        if not window_ns > 0:
            raise ValueError(f"the sample window must be positive, got {window_ns!r} ns")
        self.window_ns = window_ns
        self.taken_ns = [_NEVER, _NEVER]  # instant of each axis' newest estimate

    def received(self, side: int, taken_ns: int) -> None:
        """An estimate of axis ``side`` taken (stamped on the bus) at ``taken_ns``."""
        if taken_ns > self.taken_ns[side]:
            self.taken_ns[side] = taken_ns

    def sample_ns(self) -> int:
        """The instant of the sample the newest estimates make (the older axis')."""
        a, b = self.taken_ns
        return a if a < b else b

    def fresh(self, deadline_ns: int) -> bool:
        """Taken no earlier than the window before ``deadline_ns``."""
        return self.sample_ns() >= deadline_ns - self.window_ns

    def window_end_ns(self, deadline_ns: int) -> int:
        """Until when a sample of this deadline may still arrive."""
        return deadline_ns + self.window_ns

    def age_ns(self, deadline_ns: int) -> int:
        """How old the sample is at the deadline (negative: taken after it)."""
        return deadline_ns - self.sample_ns()


def classify_interval(
    *,
    has_previous: bool,
    skipped: int,
    fresh_previous: bool,
    fresh_now: bool,
    send_delay_previous_ns: int,
    spacing_ns: int,
    period_ns: int,
    tolerance: float,
) -> int:
    """The reason code (``INTERVAL_REASONS``) of the interval ending at this sample.

    ``send_delay_previous_ns``: τ_k−1 handed to the bus minus deadline k−1;
    ``spacing_ns``: sample time at k minus sample time at k−1 (monotonic).
    """
    reason = structural_reason(
        has_previous=has_previous,
        skipped=skipped,
        fresh_previous=fresh_previous,
        fresh_now=fresh_now,
    )
    if reason is not None:
        return reason
    slack = tolerance * period_ns
    if send_delay_previous_ns > slack:
        return LATE_TORQUE
    if abs(spacing_ns - period_ns) > slack:
        return SPACING
    return REGULAR


def structural_reason(
    *, has_previous: bool, skipped: int, fresh_previous: bool, fresh_now: bool
) -> int | None:
    """The reason the sequence of instants alone decides (the first four rules of
    :func:`classify_interval`), or None when the clock decides (regular, late torque,
    irregular spacing). Replay checks a recorded decision with it."""
    if not fresh_now:
        return STALE_SAMPLE
    if not has_previous:
        return FIRST
    if skipped > 0:
        return SKIPPED
    if not fresh_previous:
        return STALE_PREVIOUS
    return None


def skip_to(ctrl: Controller, k: int, last_k: int) -> None:
    """Before instant k: move the core over the deadlines skipped since ``last_k``
    (the previous executed instant; −1 before the first, so deadlines skipped before
    it count too) with :meth:`Controller.skip`. The core's k is then the loop's k,
    and the reference is sampled at k·T."""
    if k > last_k + 1:
        ctrl.skip(k - last_k - 1)


def instant_flags(ctrl: Controller, reason: int) -> int:
    """What the core did at the instant just run (Controller_Instant ``Flags``): the
    law ran or coasted, the estimator learnt, each wheel's torque was clipped."""
    r, l_ = ctrl.clipped
    return (
        (frametable.INSTANT_LAW_RAN if reason != STALE_SAMPLE else 0)
        | (frametable.INSTANT_LEARNT if ctrl.learnt else 0)
        | (frametable.INSTANT_SATURATED_RIGHT if r else 0)
        | (frametable.INSTANT_SATURATED_LEFT if l_ else 0)
    )


def control_instant(
    ctrl: Controller, reason: int, pos_r: float, pos_l: float, vel_r: float, vel_l: float
) -> tuple[float, float]:
    """Run the core for one instant under the policy; return the torques to send [N·m].

    Stale sample: :meth:`Controller.coast` (zero torque, no learning). Otherwise
    :meth:`Controller.step` on the sample, learning only if the interval is regular.
    """
    if reason == STALE_SAMPLE:
        return ctrl.coast()
    return ctrl.step(pos_r, pos_l, vel_r, vel_l, learn=reason == REGULAR)


class SamplingPolicy:
    """The previous instant, the counts by reason and (optionally) a per-cycle record.

    Per instant: :meth:`classify` when the sample is in (before the core runs),
    :meth:`sent` when the torques have been handed to the bus. Times are monotonic
    ns. Nothing is allocated per instant.
    """

    def __init__(self, period_ns: int, tolerance: float, capacity: int = 0) -> None:
        if not 0.0 < tolerance < 1.0:
            raise ValueError(f"tolerance must be a fraction of T in (0, 1), got {tolerance!r}")
        self.period_ns = period_ns
        self.tolerance = tolerance
        self.counts: npt.NDArray[np.int64] = np.zeros(len(INTERVAL_REASONS), dtype=np.int64)
        self.reasons: npt.NDArray[np.int8] = np.zeros(capacity, dtype=np.int8)
        self.rows = 0
        self._has_prev = False
        self._k_prev = 0
        self._fresh_prev = False
        self._deadline_prev = 0
        self._sample_prev = 0
        self._send_prev = 0

    def classify(self, k: int, deadline_ns: int, fresh: bool, sample_ns: int) -> int:
        """Classify the interval that ends with the sample of deadline k; count it."""
        reason = classify_interval(
            has_previous=self._has_prev,
            skipped=k - self._k_prev - 1 if self._has_prev else 0,
            fresh_previous=self._fresh_prev,
            fresh_now=fresh,
            send_delay_previous_ns=self._send_prev - self._deadline_prev,
            spacing_ns=sample_ns - self._sample_prev,
            period_ns=self.period_ns,
            tolerance=self.tolerance,
        )
        self.counts[reason] += 1
        i = self.rows
        if i < self.reasons.shape[0]:
            self.reasons[i] = reason
            self.rows = i + 1
        self._has_prev = True
        self._k_prev, self._fresh_prev = k, fresh
        self._deadline_prev = deadline_ns
        self._sample_prev = sample_ns
        self._send_prev = deadline_ns + 2 * self.period_ns  # "late" until sent()
        return reason

    def sent(self, send_ns: int) -> None:
        """The torques of the instant just classified were handed to the bus."""
        self._send_prev = send_ns

    def summary(self) -> dict[str, object]:
        """Counts by reason, the learning intervals, the coasted instants, and the share
        of instants on which the law ran on a regular sample (None before any)."""
        by = {r: int(n) for r, n in zip(INTERVAL_REASONS, self.counts)}
        instants = int(self.counts.sum())
        return {
            "tolerance": self.tolerance,
            "by_reason": by,
            "instants": instants,
            "learnt": by["regular"],
            "not_learnt": instants - by["regular"],
            "coasted": by["stale-sample"],
            "regular_share": regular_share(by["regular"], instants),
        }


def regular_share(regular: int, instants: int) -> float | None:
    """The share of instants whose interval was regular: the law ran on a fresh sample
    T after the previous one and the estimator (12) learnt (None: no instant yet)."""
    return regular / instants if instants > 0 else None
