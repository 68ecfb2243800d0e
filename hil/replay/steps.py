"""What both replays produce: a step (the core run on one input, its torques against
the log's), the result of a replay, and the one core step they share."""

from __future__ import annotations

from dataclasses import dataclass, field

from firmware.core.controller import Controller
from hil.replay.log import bits_f32, f32_bits
from protocol.hardware import WireUnits

Inputs = tuple[float, float, float, float]


@dataclass
class Step:
    k: int  #: the step's index (0 = the first cycle)
    inputs: tuple[float, float, float, float]  #: pos_r, pos_l, vel_r, vel_l
    got: tuple[int, int]  #: f32 bits the replayed core computes
    expected: list[int | None]  #: f32 bits in the log (right, left)
    t: float = 0.0  #: log timestamp of the right torque frame
    fault: str | None = None  #: the replayed core latched a fault here
    deadline: int = -1  #: realtime: the deadline index k the core ran at
    seen_upto: int = -1  #: realtime: the node had handled the log up to this event
    reason: int = -1  #: realtime with Controller_Instant: the sampling decision applied
    #: what differs besides the torques (a decision, a missing or corrupt frame)
    why: str | None = None

    @property
    def identical(self) -> bool:
        return self.fault is None and tuple(self.expected) == self.got and self.why is None


@dataclass
class ReplayResult:
    clock: str
    steps: list[Step]
    notes: list[str] = field(default_factory=list)
    skipped_deadlines: int = 0  #: realtime: deadlines inferred as skipped
    identified: int = 0  #: realtime: steps whose input was not the first candidate
    unanswered: int = 0  #: lockstep: cycles whose torques are not in the log
    #: realtime: replayed on the firmware's Controller_Instant frames (bit-identity
    #: expected, as for lockstep); False: inferred from the frames (a comparison)
    exact: bool = False

    @property
    def mismatches(self) -> list[Step]:
        return [s for s in self.steps if not s.identical]

    def diffs(self) -> list[float]:
        out = []
        for s in self.steps:
            for side in (0, 1):
                e = s.expected[side]
                assert e is not None
                out.append(abs(bits_f32(e) - bits_f32(s.got[side])))
        return out


class WiredCore:
    """The core behind the firmware's edge: wire (motor) inputs in, the wire torques
    out (:class:`protocol.hardware.WireUnits`, the same conversion as the node)."""

    def __init__(self, ctrl: Controller, units: WireUnits) -> None:
        self.ctrl, self.units = ctrl, units

    @property
    def fault(self) -> str | None:
        return self.ctrl.fault

    def skip(self, n: int) -> None:
        self.ctrl.skip(n)

    def step(self, pr: float, pl: float, vr: float, vl: float) -> tuple[float, float]:
        w, m = self.units.wheel, self.units.motor_torque
        tau = self.ctrl.step(w(pr), w(pl), w(vr), w(vl))
        return m(tau[0]), m(tau[1])


def run_core(
    ctrl: WiredCore, pos: list[float], vel: list[float]
) -> tuple[tuple[int, int], str | None]:
    """One step of ``ctrl``: its torques as float32 bits and its latched fault (zero
    torques, and no step, once it has faulted)."""
    if ctrl.fault is not None:
        return (f32_bits(0.0), f32_bits(0.0)), ctrl.fault
    tau = ctrl.step(pos[0], pos[1], vel[0], vel[1])
    return (f32_bits(tau[0]), f32_bits(tau[1])), ctrl.fault
