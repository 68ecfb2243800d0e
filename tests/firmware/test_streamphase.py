"""The deadlines' phase locked to the drives' stream (firmware/streamphase.py), and the
fixed-rate loop started on a phase (firmware/scheduler.py).

The driven case is the cyclic cycle of the node on the fake clock, as in
test_sampling.py: a stream of period T broadcast 4 ms after the free grid's deadlines
leaves every sample stale (6 ms old, the next 4 ms away, window 2.5 ms); the same
stream, watched and locked to, makes every interval after the first regular.
"""

from __future__ import annotations

import random

import pytest
from support import FakeClock

from firmware import scheduler
from firmware.sampling import INTERVAL_REASONS, CyclicFeedback, SamplingPolicy
from firmware.scheduler import FixedRateLoop, first_deadline
from firmware.streamphase import (
    HISTORY,
    LEAD_CEILING_NS,
    PhaseDecision,
    StreamWatch,
    decide_phase,
    lead_ns,
    stream_grid,
)

MS = 1_000_000
T = 10 * MS
WINDOW = T // 4
WORK = 1 * MS


def watched(instants: list[int], skew_ns: int = 100_000) -> StreamWatch:
    """A watch fed both axes' broadcasts: axis 1 ``skew_ns`` after axis 0."""
    w = StreamWatch()
    for t in instants:
        w.received(0, t)
        w.received(1, t + skew_ns)
    return w


def test_the_period_is_the_mean_interval_when_nothing_was_lost() -> None:
    rng = random.Random(1)
    # broadcasts on a 1-ms grid, each 0..400 µs late (a sleeping twin's jitter)
    w = watched([j * MS + rng.randrange(0, 400_000) for j in range(HISTORY)])
    assert w.period_ns() == pytest.approx(MS, rel=0.2)
    grid = stream_grid(w, MS)
    assert grid is not None and grid[0] == MS and grid[1] > 0.6


def test_a_lost_broadcast_keeps_the_grid() -> None:
    grid = [j * 10 * MS for j in range(HISTORY + 1)]
    del grid[7]  # one broadcast lost: one interval of 20 ms
    w = watched(grid)
    got = stream_grid(w, 50 * MS)
    assert w.period_ns() == 10 * MS and got is not None
    assert got[0] == 10 * MS and got[1] > 0.99  # axis 1 is 100 µs after axis 0


def test_too_few_broadcasts_measure_nothing() -> None:
    w = watched([0, MS, 2 * MS])
    assert w.period_ns() is None
    d = decide_phase(w, T, WINDOW)
    assert not d.locked and d.phase_ns is None and "not measured" in d.why


def test_a_stream_slower_than_the_loop_is_said_so() -> None:
    """A 10-ms stream (ODrive's default) under a 2-ms loop: measured, but no grid of
    deadlines follows every broadcast, and the reason names both periods."""
    w = watched([j * 10 * MS for j in range(HISTORY)])
    d = decide_phase(w, 2 * MS, WINDOW)
    assert w.period_ns() == 10 * MS and not d.locked and d.phase_ns is None
    assert "not measured" not in d.why and "slower than the loop" in d.why, d.why
    assert "T = 2 ms" in d.why and "10.000 ms" in d.why


def grid_of(period_ns: int, stream_ns: int, jitter_ns: int = 0) -> tuple[int, float] | None:
    rng = random.Random(4)
    w = watched([j * stream_ns + rng.randrange(0, jitter_ns + 1) for j in range(HISTORY)])
    return stream_grid(w, period_ns)


def test_the_grid_the_broadcasts_keep() -> None:
    for T_, P, jitter in ((50 * MS, 10 * MS, 0), (10 * MS, 10 * MS, 2 * MS),
                          (50 * MS, 5 * MS, 2 * MS), (MS, MS, 400_000)):  # fmt: skip
        got = grid_of(T_, P, jitter)
        assert got is not None and got[0] == P and got[1] >= 0.6, (T_, P, got)
    # a stream 2 % off any grid T/n walks round the circle over 64 broadcasts
    for T_, P in ((50 * MS, 7 * MS), (10 * MS, 2 * MS + 100_000), (10 * MS, 3 * MS)):
        got = grid_of(T_, P)
        assert got is not None and got[1] < 0.5, (T_, P, got)
    assert grid_of(MS, 10 * MS) is None  # a stream slower than the loop: no grid


def test_a_stream_off_every_grid_is_not_locked() -> None:
    d = decide_phase(watched([j * 7 * MS for j in range(HISTORY)]), 50 * MS, WINDOW)
    assert not d.locked and "not a whole multiple" in d.why


def test_the_lead_is_half_the_window_with_a_ceiling() -> None:
    assert lead_ns(250_000) == 125_000  # T = 1 ms
    assert lead_ns(2_500_000) == LEAD_CEILING_NS  # T = 10 ms


def test_the_phase_follows_three_broadcasts_in_four() -> None:
    """Late jitter of 0..1 ms on a 10-ms grid at 3 ms: the phase is the broadcasts'
    upper quartile, not the newest one's instant, whatever that one's jitter."""
    rng = random.Random(2)
    lateness = [rng.randrange(0, MS) for _ in range(HISTORY)]
    w = watched([3 * MS + j * T + d for j, d in enumerate(lateness)], skew_ns=0)
    d = decide_phase(w, T, WINDOW)
    assert d.locked and d.stream_period_ns is not None
    assert d.phase_ns is not None
    offset = (d.phase_ns - d.lead_ns - 3 * MS) % T  # the chosen broadcast instant's offset
    late = sorted(lateness)
    assert late[HISTORY // 2] <= offset <= late[-1]
    assert sum(x <= offset for x in lateness) >= 0.75 * HISTORY


def test_first_deadline_is_on_the_phase_at_or_after_the_earliest() -> None:
    assert first_deadline(5, 10, 100) == 105
    assert first_deadline(100, 10, 100) == 100
    assert first_deadline(10_000_003, 10, 100) == 103  # a phase in the future: same grid
    assert first_deadline(-3, 10, 100) == 107


def test_the_loop_starts_on_the_given_phase(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeClock()
    monkeypatch.setattr(scheduler.time, "monotonic_ns", fake.monotonic_ns)
    monkeypatch.setattr(scheduler.time, "sleep", fake.sleep)
    phase = fake.now - 7 * T + 1_234_567  # long past: the grid keeps its phase
    with FixedRateLoop(T / 1e9, 4, spin_margin_s=0, gc_policy="off", phase_ns=phase) as loop:
        for _ in range(3):
            _, deadline, _ = loop.wait_next()
            assert (deadline - phase) % T == 0
            loop.done_cycle()
        assert loop.t0_ns >= fake.now - 3 * T  # started after the set-up, not in the past


def test_the_spin_polls_and_the_sleep_does_not(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeClock(tick_ns=10_000)
    monkeypatch.setattr(scheduler.time, "monotonic_ns", fake.monotonic_ns)
    monkeypatch.setattr(scheduler.time, "sleep", fake.sleep)
    polls: list[int] = []
    for margin, want_polls in ((200e-6, True), (0.0, False)):
        polls.clear()
        with FixedRateLoop(T / 1e9, 2, spin_margin_s=margin, gc_policy="off",
                           poll=lambda: polls.append(fake.now)) as loop:  # fmt: skip
            _, deadline, _ = loop.wait_next()
            loop.done_cycle()
        assert bool(polls) is want_polls
        assert all(deadline - round(margin * 1e9) <= t < deadline for t in polls)


def drive(fake: FakeClock, n: int, stream_after_ns: int, lock: bool) -> list[str]:
    """The node's cyclic cycle on the fake clock against a stream of period T that
    broadcasts ``stream_after_ns`` after the free grid's deadlines, up to 300 µs late;
    ``lock``: watch HISTORY broadcasts first and start the grid on the decided phase."""
    rng = random.Random(3)
    origin = fake.now + T  # where the free grid would put its first deadline
    stream = [origin + stream_after_ns + (j - HISTORY) * T + rng.randrange(0, 300_000)
              for j in range(n + HISTORY + 4)]  # fmt: skip
    decision: PhaseDecision | None = None
    if lock:
        decision = decide_phase(watched(stream[:HISTORY], skew_ns=50_000), T, WINDOW)
        assert decision.locked
    loop = FixedRateLoop(T / 1e9, n, spin_margin_s=0, gc_policy="off",
                         phase_ns=decision.phase_ns if decision else None)  # fmt: skip
    policy = SamplingPolicy(T, 0.25, n)
    cf = CyclicFeedback(WINDOW)
    sent = sorted([(t, 0) for t in stream] + [(t + 50_000, 1) for t in stream])
    reasons: list[str] = []
    with loop:
        nxt = 0
        for _ in range(n):
            k, deadline, _ = loop.wait_next()
            while nxt < len(sent) and sent[nxt][0] <= fake.now:
                cf.received(sent[nxt][1], sent[nxt][0])
                nxt += 1
            end = cf.window_end_ns(deadline)
            while not cf.fresh(deadline) and nxt < len(sent) and sent[nxt][0] <= end:
                fake.now = max(fake.now, sent[nxt][0])
                cf.received(sent[nxt][1], sent[nxt][0])
                nxt += 1
            fresh = cf.fresh(deadline)
            if not fresh:
                fake.now = max(fake.now, end)
            reasons.append(INTERVAL_REASONS[policy.classify(k, deadline, fresh, cf.sample_ns())])
            fake.advance(WORK)
            policy.sent(fake.monotonic_ns())
            loop.done_cycle()
    return reasons


def test_locking_to_the_stream_turns_stale_samples_regular(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    fake = FakeClock()
    monkeypatch.setattr(scheduler.time, "monotonic_ns", fake.monotonic_ns)
    monkeypatch.setattr(scheduler.time, "sleep", fake.sleep)
    free = drive(fake, 10, 4 * MS, lock=False)
    assert free.count("stale-sample") >= 8  # 6 ms old at the deadline, the next 4 ms away
    locked = drive(fake, 10, 4 * MS, lock=True)
    assert locked == ["first"] + ["regular"] * 9
