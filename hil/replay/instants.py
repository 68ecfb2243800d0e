"""Realtime replay on the firmware's Controller_Instant frames: exact, bit for bit.

In realtime the node decides per instant what the frames alone do not say: the
deadline k the instant ran at, the sampling decision (regular, stale, skipped, ...:
:mod:`firmware.sampling`) and which of the estimates on the bus the core ran on. It
sends them, right after the instant's torque pair, in a ``Controller_Instant`` frame
(``protocol/wmr.dbc``). Replay reads them back and applies the node's own policy,
the same functions the node calls (:func:`firmware.sampling.skip_to`,
:func:`firmware.sampling.control_instant`), so an unchanged controller reproduces
every torque bit for bit, whatever the clock did.

Per ``Controller_Instant`` (a step):

1. its torques are the last pair before it; torque pairs without one are not steps
   (the drives' watchdog keep-alive before the first deadline, the safe stop), or,
   between two instants, a step whose frame was lost (reported);
2. k is unwrapped from its 16 bits, nearest to the time since the previous instant;
3. the recorded decision is checked against what the sequence of instants decides
   (:func:`firmware.sampling.structural_reason`);
4. each axis' sample is the newest valid estimate before the torques whose payload
   has the recorded digest (:func:`protocol.telemetry.sample_digest`);
5. the core runs the instant; its torques and what it did (the frame's ``Flags``:
   the law ran or coasted, the estimator learnt, a torque was clipped) are compared.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from firmware.sampling import (
    FIRST,
    INTERVAL_REASONS,
    LATE_TORQUE,
    REGULAR,
    SPACING,
    STALE_SAMPLE,
    control_instant,
    instant_flags,
    skip_to,
    structural_reason,
)
from hil.replay.log import BAD_INSTANT, ENC, INSTANT, TORQUE, f32_bits
from hil.replay.steps import ReplayResult, Step, WiredCore
from protocol import frametable

WRAP = frametable.DEADLINE_WRAP  #: Controller_Instant's Deadline is k mod WRAP
#: decisions the clock makes (the sequence of instants allows any of them)
TIMED_REASONS = (REGULAR, LATE_TORQUE, SPACING)
FLAG_NAMES = (
    (frametable.INSTANT_LAW_RAN, "ran the law", "coasted"),
    (frametable.INSTANT_LEARNT, "learnt", "did not learn"),
    (
        frametable.INSTANT_SATURATED_RIGHT,
        "clipped the right torque",
        "did not clip the right torque",
    ),
    (frametable.INSTANT_SATURATED_LEFT, "clipped the left torque", "did not clip the left torque"),
)


@dataclass
class Instant:
    """One torque pair of the run and the Controller_Instant sent after it (if any)."""

    i_right: int  #: event index of its right torque frame
    expected: list[int | None]  #: its torque bits (right, left)
    t: float  #: its right torque frame's timestamp
    frame: tuple[Any, ...] | None = None  #: the INSTANT / BAD_INSTANT event


def has_instants(events: list[tuple[Any, ...]], start: int, end: int) -> bool:
    """True if the run holds Controller_Instant frames (the firmware sent them)."""
    return any(e[0] in (INSTANT, BAD_INSTANT) for e in events[start:end])


def replay_instants(
    events: list[tuple[Any, ...]],
    start: int,
    end: int,
    stop: set[int],
    ctrl: WiredCore,
    T: float,
    notes: list[str],
) -> ReplayResult:
    """Replay the run in ``events[start:end]`` (``stop``: its safe-stop torques) on
    ``ctrl`` (the core behind the firmware's edge) at period ``T``, instant by
    instant; what is worth saying goes to ``notes``."""
    instants, keep_alive, orphans = collect_instants(events, start, end, stop)
    if keep_alive:
        notes.append(
            f"{keep_alive} torque pair(s) before the first deadline (the drives' watchdog "
            "keep-alive) are not steps"
        )
    if orphans:
        notes.append(f"{orphans} Controller_Instant frame(s) follow no torque pair: ignored")
    run = _Run(events, ctrl, T)
    steps = [run.step(n, ins) for n, ins in enumerate(instants)]
    lost = sum(1 for ins in instants if ins.frame is None)
    if lost:
        notes.append(
            f"{lost} torque pair(s) have no Controller_Instant after them (lost, or the log "
            "was cut): their deadline and decision are guessed, and every step after the "
            "first of them may differ for that reason alone"
        )
    res = ReplayResult("realtime", steps, notes, skipped_deadlines=run.skipped)
    res.exact = True
    return res


def collect_instants(
    events: list[tuple[Any, ...]], start: int, end: int, stop: set[int]
) -> tuple[list[Instant], int, int]:
    """(the run's torque pairs that are steps, pairs before the first instant,
    instant frames without a torque pair)."""
    out: list[Instant] = []
    pending: list[Instant] = []  # torque pairs since the previous instant frame
    open_: Instant | None = None
    keep_alive = orphans = 0
    seen_instant = False
    for i in range(start + 1, end):
        e = events[i]
        code = e[0]
        if code == TORQUE and i not in stop:
            if e[1] == 0:
                open_ = Instant(i, [e[2], None], e[4])
            elif open_ is not None:
                open_.expected[1] = e[2]
                pending.append(open_)
                open_ = None
        elif code in (INSTANT, BAD_INSTANT):
            if not pending:
                orphans += 1
                continue
            pending[-1].frame = e
            if seen_instant:
                out += pending
            else:
                keep_alive += len(pending) - 1
                out.append(pending[-1])
            seen_instant = True
            pending = []
    if seen_instant:
        out += pending  # after the last instant: torques whose frame is missing
    return out, keep_alive, orphans


class _Run:
    """The replayed node's state between instants: the previous instant, the newest
    estimate it used of each axis, the deadlines skipped."""

    def __init__(self, events: list[tuple[Any, ...]], ctrl: WiredCore, T: float) -> None:
        self.events, self.ctrl, self.T = events, ctrl, T
        self.last_k = -1
        self.last_t = 0.0
        self.last_fresh = True
        self.used = [0, 0]  # event index of the estimate each axis last ran on
        self.skipped = 0

    def step(self, n: int, ins: Instant) -> Step:
        """Replay one instant; the step with what differs, if anything."""
        decoded, why = self._decode(ins)
        if decoded is None:
            k, reason, flags, digests = self._guess(ins), self._guess_reason(ins), None, None
        else:
            k, reason, flags, digests = decoded
            why = why or self._check_reason(k, reason)
        inputs, missing = self._sample(ins.i_right, reason, digests)
        why = why or missing
        ctrl, units = self.ctrl.ctrl, self.ctrl.units
        skip_to(ctrl, k, self.last_k)
        if self.last_k >= 0:
            self.skipped += k - self.last_k - 1
        w, m = units.wheel, units.motor_torque  # the node's edge: wire in, wire out
        pr, pl, vr, vl = inputs
        tau = control_instant(ctrl, reason, w(pr), w(pl), w(vr), w(vl))
        got = (f32_bits(m(tau[0])), f32_bits(m(tau[1])))
        if flags is not None:
            why = why or describe_flags(flags, instant_flags(ctrl, reason))
        self.last_k, self.last_t, self.last_fresh = k, ins.t, reason != STALE_SAMPLE
        return Step(n, inputs, got, ins.expected, ins.t, ctrl.fault, k, ins.i_right,
                    reason=reason, why=why)  # fmt: skip

    def _decode(
        self, ins: Instant
    ) -> tuple[tuple[int, int, int, tuple[int, int]] | None, str | None]:
        """(k, reason, flags, digests) of the instant's frame, or None and why not."""
        e = ins.frame
        if e is None:
            return None, "no Controller_Instant frame after its torques (lost, or the log cut)"
        if e[0] == BAD_INSTANT:
            return None, f"its Controller_Instant frame is corrupt (DLC {e[1]}, expected 8)"
        raw, reason, flags = e[1], e[2], e[3]
        if not 0 <= reason < len(INTERVAL_REASONS):
            return None, (
                f"its Controller_Instant frame is corrupt (reason code {reason} is not one "
                f"of 0..{len(INTERVAL_REASONS) - 1})"
            )
        if flags & ~frametable.INSTANT_FLAGS:
            return None, f"its Controller_Instant frame is corrupt (undefined flag bits {flags:#x})"
        k = self._unwrap(raw, e[4])
        ahead = k - self.last_k - (e[4] - self.last_t) / self.T if self.last_k >= 0 else 0.0
        if k <= self.last_k or ahead > WRAP / 4:
            return None, (
                f"its Controller_Instant frame is corrupt (deadline {k} does not follow "
                f"{self.last_k})"
            )
        return (k, reason, flags, (e[5], e[6])), None

    def _unwrap(self, raw: int, t: float) -> int:
        """k from its 16 bits: the k ≡ raw nearest to the time passed since the
        previous instant, not before it (the caller rejects one that does not follow:
        equal, or further ahead than the time allows, i.e. behind)."""
        if self.last_k < 0:
            return raw
        delta = (raw - self.last_k) % WRAP
        gap = (t - self.last_t) / self.T
        return self.last_k + delta + max(0, round((gap - delta) / WRAP)) * WRAP

    def _guess(self, ins: Instant) -> int:
        """k of an instant whose frame is missing: from the time since the previous one."""
        if self.last_k < 0:
            return 0
        return self.last_k + max(1, round((ins.t - self.last_t) / self.T))

    def _guess_reason(self, ins: Instant) -> int:
        """A decision for an instant whose frame is missing: zero torques coasted, else
        the law ran without learning (the estimator's state after it is unknown)."""
        zero = f32_bits(0.0)
        return STALE_SAMPLE if ins.expected == [zero, zero] else FIRST

    def _check_reason(self, k: int, reason: int) -> str | None:
        """Why the recorded decision is not the policy's for this sequence, or None."""
        want = structural_reason(
            has_previous=self.last_k >= 0,
            skipped=k - self.last_k - 1 if self.last_k >= 0 else 0,
            fresh_previous=self.last_fresh,
            fresh_now=reason != STALE_SAMPLE,
        )
        if (want is None and reason in TIMED_REASONS) or want == reason:
            return None
        if want is None:
            said = "a timed decision (regular, late-torque, irregular-spacing)"
        else:
            said = INTERVAL_REASONS[want]
        return (
            f"decision: the firmware classified deadline {k} as {INTERVAL_REASONS[reason]}, "
            f"this firmware's policy gives {said}"
        )

    def _sample(
        self, i_right: int, reason: int, digests: tuple[int, int] | None
    ) -> tuple[tuple[float, float, float, float], str | None]:
        """(pos_r, pos_l, vel_r, vel_l) the core ran on, and why not found if so."""
        pos, vel = [0.0, 0.0], [0.0, 0.0]
        why = None
        for side in (0, 1):
            j = self._find(i_right, side, None if digests is None else digests[side])
            if j is None and digests is not None and reason != STALE_SAMPLE:
                why = why or (
                    f"the {('right', 'left')[side]} estimate the firmware ran on (sample "
                    f"digest {digests[side]:#06x}) is not in the log"
                )
                j = self._find(i_right, side, None)
            if j is not None:
                e = self.events[j]
                pos[side], vel[side] = e[2], e[3]
                self.used[side] = j
        return (pos[0], pos[1], vel[0], vel[1]), why

    def _find(self, i_right: int, side: int, digest: int | None) -> int | None:
        """The newest valid estimate of ``side`` before ``i_right`` and not before the
        one used last, with ``digest`` (any if None)."""
        ev = self.events
        for j in range(i_right - 1, self.used[side] - 1, -1):
            e = ev[j]
            if e[0] == ENC and e[1] == side and e[5] and (digest is None or e[6] == digest):
                return j
        return None


def describe_flags(recorded: int, replayed: int) -> str | None:
    """'decision: the firmware learnt, this firmware did not learn', or None if equal."""
    diff = (recorded ^ replayed) & frametable.INSTANT_FLAGS
    if not diff:
        return None
    parts = []
    for bit, yes, no in FLAG_NAMES:
        if diff & bit:
            parts.append(
                f"the firmware {yes if recorded & bit else no}, "
                f"this firmware {yes if replayed & bit else no}"
            )
    return "decision: " + "; ".join(parts)
