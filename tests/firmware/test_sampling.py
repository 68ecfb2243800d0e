"""The irregular-sampling policy (firmware/sampling.py), step by step on a fake clock.

The driver below is the realtime node's cycle without the bus: the scheduler's
:class:`FixedRateLoop` on the fake monotonic clock, the RTR sample (a reply time,
or a window that closes without both replies), :class:`SamplingPolicy`, the core
through :func:`control_instant`, and the send. The estimator's update (12) is
spied on: each case asserts exactly which intervals it learns from, with which
torque, and which torque is sent.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest
from support import FakeClock

from firmware import scheduler
from firmware.core.controller import Controller
from firmware.sampling import (
    FIRST,
    INTERVAL_REASONS,
    LATE_TORQUE,
    REGULAR,
    SKIPPED,
    SPACING,
    STALE_PREVIOUS,
    STALE_SAMPLE,
    SamplingPolicy,
    classify_interval,
    control_instant,
)
from firmware.scheduler import FixedRateLoop
from hil.scenario import controller_config, get_scenario

T_MS = 10
T = T_MS * 1_000_000
WINDOW = T // 4  # the sample window (the node's default min(T/4, 5 ms) at 10 ms)
RTT = 500_000  # a reply 0.5 ms after the request
WORK = 1_000_000  # the core and the send: 1 ms


def test_classification_table() -> None:
    base = dict(has_previous=True, skipped=0, fresh_previous=True, fresh_now=True,
                send_delay_previous_ns=WORK, spacing_ns=T, period_ns=T, tolerance=0.25)  # fmt: skip
    assert classify_interval(**base) == REGULAR  # type: ignore[arg-type]
    cases = {
        STALE_SAMPLE: dict(fresh_now=False, skipped=3, has_previous=False),  # stale wins
        FIRST: dict(has_previous=False),
        SKIPPED: dict(skipped=1, fresh_previous=False),
        STALE_PREVIOUS: dict(fresh_previous=False, send_delay_previous_ns=T),
        LATE_TORQUE: dict(send_delay_previous_ns=T // 4 + 1),
        SPACING: dict(spacing_ns=T + T // 4 + 1),
    }
    for want, change in cases.items():
        got = classify_interval(**{**base, **change})  # type: ignore[arg-type]
        assert got == want, (INTERVAL_REASONS[got], INTERVAL_REASONS[want])
    # the tolerance is inclusive: exactly tolerance·T late / off is still regular
    assert classify_interval(**{**base, "send_delay_previous_ns": T // 4}) == REGULAR  # type: ignore[arg-type]
    assert classify_interval(**{**base, "spacing_ns": T - T // 4}) == REGULAR  # type: ignore[arg-type]


@pytest.mark.parametrize("tol", [0.0, 1.0, -0.1, float("nan")])
def test_policy_rejects_a_tolerance_outside_0_1(tol: float) -> None:
    with pytest.raises(ValueError, match="tolerance"):
        SamplingPolicy(T, tol)


@dataclass
class Event:
    """What happens in one executed cycle (by its index, not its k)."""

    late_reply: bool = False  # the replies miss the window: a stale sample
    late_torque_ns: int = 0  # extra core time before the send
    freeze_after_ns: int = 0  # the process is frozen after the send (a stall)


@dataclass
class Trace:
    k: list[int] = field(default_factory=list)
    reason: list[str] = field(default_factory=list)
    sent: list[tuple[float, float]] = field(default_factory=list)
    learnt: list[tuple[int, tuple[float, float]]] = field(default_factory=list)  # (cycle, Γ τ)


def drive(fake: FakeClock, n: int, events: dict[int, Event]) -> tuple[Trace, Controller]:
    sc = get_scenario("paper")
    ctrl = Controller(controller_config(sc, "dual", 0))
    assert ctrl.T * 1e9 != T  # the scenario's T is 50 ms; the core's T only scales (5)
    trace = Trace()
    cycle = 0
    est = ctrl.estimator
    real_update = est.update

    def spy(phi: object, tau_r: float, tau_l: float, y0: float, y1: float) -> None:
        trace.learnt.append((cycle, (tau_r, tau_l)))
        real_update(phi, tau_r, tau_l, y0, y1)  # type: ignore[arg-type]

    est.update = spy  # type: ignore[method-assign]
    loop = FixedRateLoop(T / 1e9, n, spin_margin_s=0, gc_policy="off")
    policy = SamplingPolicy(T, 0.25, n)
    last_k = -1
    with loop:
        for cycle in range(n):
            ev = events.get(cycle, Event())
            k, deadline, _ = loop.wait_next()
            if last_k >= 0 and k > last_k + 1:
                ctrl.skip(k - last_k - 1)
            last_k = k
            fake.advance(WINDOW + 1 if ev.late_reply else RTT)
            reason = policy.classify(k, deadline, not ev.late_reply, fake.monotonic_ns())
            vel = 0.5 + 0.01 * k  # turns/s; a robot speeding up slowly
            pos = 0.5 * k * T / 1e9
            tau = control_instant(ctrl, reason, pos, pos, vel, vel)
            fake.advance(WORK + ev.late_torque_ns)
            policy.sent(fake.monotonic_ns())
            fake.advance(ev.freeze_after_ns)
            loop.done_cycle()
            trace.k.append(k)
            trace.reason.append(INTERVAL_REASONS[reason])
            trace.sent.append(tau)
    assert policy.counts.sum() == n and policy.rows == n
    return trace, ctrl


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch) -> FakeClock:
    clock = FakeClock()
    monkeypatch.setattr(scheduler, "time", clock)
    return clock


def learnt_cycles(trace: Trace) -> list[int]:
    return [c for c, _ in trace.learnt]


def test_regular_run_learns_every_interval_with_the_torque_sent_before(fake: FakeClock) -> None:
    trace, ctrl = drive(fake, 8, {})
    assert trace.k == list(range(8))
    assert trace.reason == ["first"] + ["regular"] * 7
    assert learnt_cycles(trace) == list(range(1, 8))
    for c, tau in trace.learnt:  # Γ_k−1 uses the torque actually sent at k−1
        assert tau == trace.sent[c - 1]
    assert ctrl.k == 8


def test_skipped_deadline_law_runs_on_the_fresh_sample_estimator_does_not_learn(
    fake: FakeClock,
) -> None:
    # cycle 3 is frozen 2 T after its send: at deadline 4 the clock is past deadline 5,
    # so 4 and 5 are skipped (skip, don't burst) and cycle 4 runs at k = 6
    trace, ctrl = drive(fake, 8, {3: Event(freeze_after_ns=2 * T)})
    assert trace.k == [0, 1, 2, 3, 6, 7, 8, 9]
    assert trace.reason[4] == "skipped-deadline"
    assert trace.sent[4] != (0.0, 0.0)  # the law ran on current data
    assert learnt_cycles(trace) == [1, 2, 3, 5, 6, 7]  # not the interval 3 → 6
    assert trace.reason[5:] == ["regular"] * 3  # learning resumes at once
    assert ctrl.k == 10  # the reference is on the grid: last k + 1


def test_late_start_within_a_period_is_not_learnt_from(fake: FakeClock) -> None:
    # frozen 1.5 T: deadline 4 is not skipped but starts 6.5 ms late; the samples of
    # 3 and 4 are 1.65 T apart, so model (5) over T does not hold for that interval
    trace, _ = drive(fake, 7, {3: Event(freeze_after_ns=T + T // 2)})
    assert trace.k == list(range(7))
    assert trace.reason[4] == "irregular-spacing"
    # τ_4 went out 0.8 T after deadline 4: the interval 4 → 5 is late-torque (it is
    # also short, 0.35 T; the first reason counts); 5 → 6 is regular again
    assert trace.reason[5:] == ["late-torque", "regular"]
    assert learnt_cycles(trace) == [1, 2, 3, 6]


def test_late_reply_coasts_at_zero_torque_and_neither_neighbour_interval_is_learnt(
    fake: FakeClock,
) -> None:
    trace, ctrl = drive(fake, 8, {3: Event(late_reply=True)})
    assert trace.k == list(range(8))  # a late reply is not a missed deadline
    assert trace.reason[3:6] == ["stale-sample", "stale-previous", "regular"]
    assert trace.sent[3] == (0.0, 0.0)  # no dead-beat correction from stale data
    assert trace.sent[4] != (0.0, 0.0)  # the next fresh sample drives the law again
    assert learnt_cycles(trace) == [1, 2, 5, 6, 7]
    assert dict(trace.learnt)[5] == trace.sent[4]
    assert ctrl.k == 8  # the coasted instant advanced the reference


def test_stall_of_three_periods_skips_three_and_resumes_learning(fake: FakeClock) -> None:
    trace, ctrl = drive(fake, 8, {2: Event(freeze_after_ns=3 * T + T // 2)})
    assert trace.k == [0, 1, 2, 6, 7, 8, 9, 10]  # deadlines 3, 4, 5 skipped
    assert trace.reason[3] == "skipped-deadline"
    assert learnt_cycles(trace) == [1, 2, 4, 5, 6, 7]
    assert ctrl.k == 11


def test_late_torque_is_not_learnt_from(fake: FakeClock) -> None:
    # cycle 3's send is 0.3 T after its deadline (0.05 + 0.1 + 0.15 T): not in force
    # over the interval 3 → 4; the deadline is kept, so nothing is skipped
    trace, _ = drive(fake, 6, {3: Event(late_torque_ns=T * 3 // 20)})
    assert trace.k == list(range(6))
    assert trace.reason[4] == "late-torque"
    assert learnt_cycles(trace) == [1, 2, 3, 5]


def test_lockstep_path_learns_like_step(fake: FakeClock) -> None:
    """control_instant(REGULAR) is Controller.step: lockstep stays bit for bit."""
    sc = get_scenario("paper")
    a, b = (Controller(controller_config(sc, "dual", 0)) for _ in range(2))
    for k in range(30):
        v = 0.4 + 0.02 * k
        assert control_instant(a, REGULAR, v * k * 0.05, v * k * 0.05, v, v) == b.step(
            v * k * 0.05, v * k * 0.05, v, v
        )
