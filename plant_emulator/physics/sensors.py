"""Encoder model: what a motor controller (ODrive-like) reports for one wheel.

Position: the wheel angle quantised to whole encoder counts (``cpr`` counts per
turn), in turns. Velocity: the true rate plus white Gaussian noise (the
estimator's jitter), in turns/s. Both rounded to float32 as CANSimple carries them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.configtools import ConfigError

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class EncoderConfig:
    """``cpr`` counts per wheel turn; ``vel_noise`` std of the velocity estimate [turns/s]."""

    cpr: int = 8192
    vel_noise: float = 0.002

    def __post_init__(self) -> None:
        if self.cpr < 1:
            raise ConfigError(f"cpr: expected an integer >= 1, got {self.cpr!r}")
        if not self.vel_noise >= 0.0:
            raise ConfigError(f"vel_noise: expected a number >= 0, got {self.vel_noise!r}")


def f32(x: float) -> float:
    """x rounded to IEEE-754 binary32, as a Python float."""
    return float(np.float32(x))


def quantise_position(theta: float, cpr: int) -> float:
    """Wheel angle θ [rad] as whole counts, in turns, float32."""
    return f32(math.floor(theta / TWO_PI * cpr + 0.5) / cpr)


def velocity_estimate(nu: float, noise: float) -> float:
    """Velocity estimate [turns/s] from the true rate ν [rad/s] and a noise sample."""
    return f32(nu / TWO_PI + noise)


def encoder_reading(
    theta: float, nu: float, cfg: EncoderConfig, z: float, ratio: float = 1.0, cpr: int = 0
) -> tuple[float, float]:
    """(Pos_Estimate [turns], Vel_Estimate [turns/s]) for one wheel; z ~ N(0, 1).

    With a gearbox the encoder sits on the motor: ``ratio`` motor turns per wheel turn,
    ``cpr`` counts per motor turn (0: the wheel encoder's ``cfg.cpr``); the estimate is
    the motor's (turns and turns/s at the motor), its noise the wheel's times the ratio
    (the same robot seen through the gearbox). Ratio 1 is the wheel encoder exactly.
    """
    if ratio == 1.0 and cpr == 0:
        return quantise_position(theta, cfg.cpr), velocity_estimate(nu, cfg.vel_noise * z)
    pos = quantise_position(theta * ratio, cpr or cfg.cpr)
    return pos, f32(ratio * (nu / TWO_PI + cfg.vel_noise * z))
