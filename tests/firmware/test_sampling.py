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
    CyclicFeedback,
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


# ------------------------------------------------ the cyclic feedback source


def test_a_cyclic_sample_is_as_old_as_its_older_axis_and_fresh_within_the_window() -> None:
    cf = CyclicFeedback(WINDOW)
    d = 50 * T
    assert not cf.fresh(d)  # nothing received yet
    cf.received(0, d - WINDOW)  # right: exactly the window before the deadline
    assert not cf.fresh(d)  # left still missing
    cf.received(1, d - 1000)
    assert cf.sample_ns() == d - WINDOW and cf.age_ns(d) == WINDOW and cf.fresh(d)
    assert not cf.fresh(d + 1)  # one ns later the right axis' estimate is too old
    cf.received(0, d - 2 * T)  # an older frame (reordered) does not replace a newer one
    assert cf.sample_ns() == d - WINDOW
    cf.received(0, d + 200_000)  # taken after the deadline: fresh, negative age
    assert cf.sample_ns() == d - 1000 and cf.window_end_ns(d) == d + WINDOW
    with pytest.raises(ValueError, match="window"):
        CyclicFeedback(0)


def cyclic_drive(
    fake: FakeClock,
    n: int,
    period_ns: int,
    phase_ns: int,
    late: dict[int, int] | None = None,
    silent_from: int | None = None,
) -> tuple[list[str], list[int]]:
    """The ``cyclic`` cycle of the node on the fake clock: two drives broadcast an
    estimate every ``period_ns`` (axis 0 at ``phase_ns`` after the grid, axis 1 100 µs
    later; estimate j of both ``late[j]`` ns late, a drive-side hiccup; axis 1 silent
    from estimate ``silent_from``). At each deadline the node takes every estimate already sent,
    and, if the sample is not fresh, listens until the next one or the window's end.
    Returns the reasons and how long each cycle listened [ns]."""
    late = late or {}
    loop = FixedRateLoop(T / 1e9, n, spin_margin_s=0, gc_policy="off")
    policy = SamplingPolicy(T, 0.25, n)
    cf = CyclicFeedback(WINDOW)
    reasons: list[str] = []
    waits: list[int] = []
    with loop:
        t0 = fake.now
        sent: list[tuple[int, int]] = []  # (instant, side) of every estimate, in time order
        for j in range(n * T // period_ns + 4):
            base = t0 + phase_ns + j * period_ns
            sent.append((base + late.get(j, 0), 0))
            if silent_from is None or j < silent_from:
                sent.append((base + late.get(j, 0) + 100_000, 1))
        sent.sort()
        nxt = 0
        for _ in range(n):
            k, deadline, _ = loop.wait_next()
            while nxt < len(sent) and sent[nxt][0] <= fake.now:  # the drain
                cf.received(sent[nxt][1], sent[nxt][0])
                nxt += 1
            start = fake.now
            end = cf.window_end_ns(deadline)
            while not cf.fresh(deadline) and nxt < len(sent) and sent[nxt][0] <= end:
                fake.now = max(fake.now, sent[nxt][0])  # listening: the next frame arrives
                cf.received(sent[nxt][1], sent[nxt][0])
                nxt += 1
            fresh = cf.fresh(deadline)
            if not fresh:
                fake.now = max(fake.now, end)  # listened to the window's end for nothing
            waits.append(fake.now - start)
            reasons.append(INTERVAL_REASONS[policy.classify(k, deadline, fresh, cf.sample_ns())])
            fake.advance(WORK)
            policy.sent(fake.monotonic_ns())
            loop.done_cycle()
    return reasons, waits


def test_a_stream_at_most_two_windows_apart_gives_a_regular_sample_every_period(
    fake: FakeClock,
) -> None:
    """Estimates every 2·window at any phase: the newest is within the window before
    the deadline, or the next arrives within the window after it."""
    for phase in (0, WINDOW // 3, WINDOW, 2 * WINDOW - 200_000):
        reasons, waits = cyclic_drive(fake, 12, 2 * WINDOW, phase)
        assert reasons == ["first"] + ["regular"] * 11, phase
        assert max(waits) <= WINDOW + 200_000


def test_a_stream_slower_than_two_windows_leaves_samples_stale(fake: FakeClock) -> None:
    """Estimates once a period, 4 ms after each deadline: the newest is 6 ms old at the
    deadline (> 2.5 ms), the next comes 4 ms after it (> 2.5 ms): every instant coasts."""
    reasons, waits = cyclic_drive(fake, 6, T, 4_000_000)
    assert reasons == ["stale-sample"] * 6
    assert all(w == pytest.approx(WINDOW, abs=2_000) for w in waits)  # listened, no request


def test_a_silent_axis_makes_the_sample_stale(fake: FakeClock) -> None:
    reasons, _ = cyclic_drive(fake, 10, 2 * WINDOW, WINDOW // 2, silent_from=8)
    assert reasons[:3] == ["first", "regular", "regular"]
    assert reasons[-3:] == ["stale-sample"] * 3  # the left axis' newest ages past the window


def test_a_late_cyclic_estimate_makes_the_spacing_irregular(fake: FakeClock) -> None:
    """Stream every T, 1 ms before each deadline; the pair of estimate 5 arrives 3.4 ms
    late (after deadline 5, inside its window): sample 5 is fresh but T+3.4 ms after
    sample 4 (tolerance 2.5 ms); and listening for it made τ_5 late, so interval 6 is
    not learnt either. Learning resumes with interval 7."""
    reasons, _ = cyclic_drive(fake, 9, T, T - 1_000_000, late={5: 3_400_000})
    assert reasons[5] == "irregular-spacing" and reasons[6] == "late-torque"
    assert reasons[:5] == ["first"] + ["regular"] * 4 and reasons[7:] == ["regular"] * 2


def test_the_summary_states_the_share_of_regular_instants() -> None:
    policy = SamplingPolicy(T, 0.25, 8)
    assert policy.summary()["regular_share"] is None  # no instant yet
    for k in range(4):  # first, then three regular intervals
        policy.classify(k, k * T, True, k * T + RTT)
        policy.sent(k * T + RTT + WORK)
    policy.classify(4, 4 * T, False, 4 * T + WINDOW + 1)  # a late reply: coasts
    s = policy.summary()
    assert (s["instants"], s["learnt"], s["coasted"]) == (5, 3, 1)
    assert s["regular_share"] == 3 / 5
