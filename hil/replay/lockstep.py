"""Lockstep replay (exact): one core step per new pair of estimates, torques bit for bit.

As :meth:`firmware.loops.Loops._run_lockstep`, a cycle runs when a new, valid
estimate of *both* axes has arrived (estimates that the node would drop, non-finite
or out of range, do not count) after both axes' heartbeats confirmed closed loop
(the drives' cyclic estimates while IDLE are no step's), on the newest values. The
torque frames that follow are that step's. A cycle whose torques are not in the log
(the log ends, or the firmware stopped first) is not a step, nor are estimates logged
after the safe stop's zero torques. Bit-identical torques are
expected: the core is pure and both sides round to float32.
"""

from __future__ import annotations

from typing import Any

from hil.replay.log import ENC, TORQUE, confirmed_at
from hil.replay.steps import ReplayResult, Step, WiredCore, run_core


def replay_lockstep(
    events: list[tuple[Any, ...]],
    start: int,
    end: int,
    stop: set[int],
    ctrl: WiredCore,
    notes: list[str],
) -> ReplayResult:
    """Replay the run in ``events[start:end]`` (``stop``: its safe-stop torques) on
    ``ctrl``; what is worth saying goes to ``notes``."""
    pos, vel = [0.0, 0.0], [0.0, 0.0]
    count, used = [0, 0], [0, 0]
    steps: list[Step] = []
    pending: Step | None = None
    unanswered = 0
    extra = 0
    k = 0
    confirmed = confirmed_at(events, start, end)
    #: the firmware's safe stop has begun: estimates after it are no cycle's (the emulator
    #: may step on the stop's zero torques and publish a pair before the IDLE request)
    stopping = min(stop, default=end)
    for i in range(end):
        e = events[i]
        code = e[0]
        if i == confirmed:  # as the node: the pre-flight's and the IDLE stream's
            used[0], used[1] = count[0], count[1]  # estimates are no step's sample
        if code == ENC:
            if not e[5] or i > stopping:
                continue
            side = e[1]
            pos[side], vel[side] = e[2], e[3]
            count[side] += 1
            if i > confirmed and count[0] > used[0] and count[1] > used[1]:
                if pending is not None:
                    unanswered += 1  # its torques are missing from the log
                used[0], used[1] = count[0], count[1]
                got, fault = run_core(ctrl, pos, vel)
                pending = Step(k, (pos[0], pos[1], vel[0], vel[1]), got, [None, None], fault=fault)
                k += 1
        elif code == TORQUE and i > start and i not in stop:
            side = e[1]
            if pending is None or pending.expected[side] is not None:
                extra += 1
                continue
            pending.expected[side] = e[2]
            if side == 0:
                pending.t = e[4]
            if pending.expected[0] is not None and pending.expected[1] is not None:
                steps.append(pending)
                pending = None
    _end_notes(pending, end < len(events), unanswered, extra, notes)
    return ReplayResult("lockstep", steps, notes, unanswered=unanswered)


def _end_notes(
    pending: Step | None, stopped: bool, unanswered: int, extra: int, notes: list[str]
) -> None:
    """What is worth saying about the cycle left open at the end and the unpaired
    frames; ``stopped``: the firmware's safe stop is in the log."""
    if pending is not None:
        # At the end of --seconds the emulator has already published the next pair
        # when the firmware stops: that cycle is not a step (nothing to say).
        if pending.fault is not None:
            notes.append(
                f"the replayed core faults at step {pending.k} ({pending.fault}); "
                + ("the firmware stopped there too" if stopped else "the log ends")
            )
        elif stopped:
            pass
        else:
            notes.append(f"the log ends before step {pending.k}'s torques: not compared")
    if unanswered:
        notes.append(
            f"{unanswered} cycle(s) have no torque frames in the log (frames lost?): "
            "step numbers after them still count every cycle"
        )
    if extra:
        notes.append(f"{extra} torque frame(s) follow no new pair of estimates: ignored")
