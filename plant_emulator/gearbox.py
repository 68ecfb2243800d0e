"""The gearbox between an emulated ODrive axis and its wheel, and the drive's battery.

The physics is at the wheel (rad, rad/s, N·m at the wheel); an ODrive speaks the
motor's (turns, turns/s, N·m at the motor). With ``gear_ratio`` N motor turns per
wheel turn and efficiency η (protocol.hardware):

* motor rate [turns/s] = N · ν / 2π;
* wheel torque [N·m] = η · N · motor torque;
* the encoder sits on the motor: ``encoder_cpr`` counts per motor turn
  (:meth:`plant_emulator.physics.plant.Plant.encoders` with the ratio).

Without a profile the gearbox is the identity (ratio 1, η 1, the wheel encoder):
the paper's simulation, whose wire carries wheel units. The same arithmetic runs in
the emulator node and in the in-process trial (hil.trial), so lockstep runs match
bit for bit.

The battery: a source of open-circuit voltage V₀ and internal resistance R feeding
both axes' electrical power P: I = P / V with V = V₀ − R·I, so
I = (V₀ − √(V₀² − 4RP)) / 2R (the smaller root; beyond the pack's maximum power
V₀²/4R the current is held at V₀/2R), V = V₀ − R·I.
"""

from __future__ import annotations

import math

from plant_emulator.physics.plant import Plant
from protocol.hardware import HardwareProfile

TWO_PI = 2.0 * math.pi


class Gearbox:
    """N, η and the motor encoder's counts per turn (identity without a profile)."""

    __slots__ = ("_k", "cpr", "efficiency", "ratio")

    def __init__(self, hw: HardwareProfile | None) -> None:
        self.ratio = hw.gear_ratio if hw is not None else 1.0
        self.efficiency = hw.gear_efficiency if hw is not None else 1.0
        self.cpr = hw.encoder_cpr if hw is not None else 0  # 0: the wheel encoder's
        self._k = self.efficiency * self.ratio

    def motor_rate(self, nu: float) -> float:
        """The motor's rate [turns/s] for wheel rate ``nu`` [rad/s]."""
        return self.ratio * nu / TWO_PI

    def wheel_torque(self, motor_torque: float) -> float:
        """The wheel's torque [N·m] for the motor's [N·m]: η·N·τ."""
        return self._k * motor_torque

    def encoders(self, plant: Plant) -> tuple[float, float, float, float]:
        """(pos_r, pos_l [turns], vel_r, vel_l [turns/s]) as the drives report them."""
        return plant.encoders(self.ratio, self.cpr)


def battery(hw: HardwareProfile, power: float) -> tuple[float, float]:
    """(bus voltage [V], bus current [A]) when the axes draw ``power`` [W]."""
    v0, r = hw.vbus_ocv, hw.vbus_resistance
    disc = v0 * v0 - 4.0 * r * power
    i = (v0 - math.sqrt(disc)) / (2.0 * r) if disc > 0.0 else v0 / (2.0 * r)
    return v0 - r * i, i
