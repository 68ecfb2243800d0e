"""Physical parameters of the differential-drive robot (§II, Fig. 1) and their spread.

Nominal values are those of §IV. Friction is not given by the paper; ours is per
wheel, viscous plus a Coulomb term smoothed near zero speed:
F̄_i(ν_i) = viscous_i·ν_i + coulomb_i·tanh(ν_i / coulomb_speed) [N·m].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.configtools import ConfigError


@dataclass(frozen=True)
class RobotParams:
    """One robot. Lengths [m], masses [kg], inertias [kg·m²], friction [N·m, N·m·s/rad]."""

    b: float = 0.5
    r: float = 0.15
    d: float = 0.2
    m_c: float = 30.0
    m_w: float = 2.0
    I_c: float = 15.0
    I_w: float = 0.005
    I_m: float = 0.0025
    viscous_r: float = 0.05
    viscous_l: float = 0.05
    coulomb_r: float = 0.2
    coulomb_l: float = 0.2
    coulomb_speed: float = 0.2

    def __post_init__(self) -> None:
        for name in ("b", "r", "m_c", "m_w", "I_c", "I_w", "coulomb_speed"):
            if not getattr(self, name) > 0.0:
                raise ConfigError(
                    f"{name}: expected a positive number, got {getattr(self, name)!r}"
                )
        for name in ("d", "I_m", "viscous_r", "viscous_l", "coulomb_r", "coulomb_l"):
            if not getattr(self, name) >= 0.0:
                raise ConfigError(f"{name}: expected a number >= 0, got {getattr(self, name)!r}")

    @property
    def m(self) -> float:
        """m = m_c + 2 m_w (§II-B)."""
        return self.m_c + 2.0 * self.m_w

    @property
    def I(self) -> float:
        """I = (I_c + m_c d²) + 2(I_m + m_w b²) (§II-B)."""
        return (self.I_c + self.m_c * self.d**2) + 2.0 * (self.I_m + self.m_w * self.b**2)


@dataclass(frozen=True)
class ParameterSpread:
    """Relative spread of a trial's robot about nominal (§IV: "allowed to vary
    realistically"). Each parameter of a group is multiplied by an independent
    factor 1 + spread·u, u ~ U(−1, 1). Geometry (b, r) is not varied by default:
    the firmware is told the wheel geometry.
    """

    mass: float = 0.3
    inertia: float = 0.3
    friction: float = 0.5
    com_offset: float = 0.5
    geometry: float = 0.0

    def __post_init__(self) -> None:
        for name in ("mass", "inertia", "friction", "com_offset", "geometry"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ConfigError(f"{name}: expected a relative spread in [0, 1), got {v!r}")


def sample_robot(nominal: RobotParams, spread: ParameterSpread, seed: int) -> RobotParams:
    """A randomised robot about ``nominal``: the same seed gives the same robot."""
    rng = np.random.default_rng(seed)

    def f(s: float) -> float:
        return float(1.0 + s * rng.uniform(-1.0, 1.0))

    return RobotParams(
        b=nominal.b * f(spread.geometry),
        r=nominal.r * f(spread.geometry),
        d=nominal.d * f(spread.com_offset),
        m_c=nominal.m_c * f(spread.mass),
        m_w=nominal.m_w * f(spread.mass),
        I_c=nominal.I_c * f(spread.inertia),
        I_w=nominal.I_w * f(spread.inertia),
        I_m=nominal.I_m * f(spread.inertia),
        viscous_r=nominal.viscous_r * f(spread.friction),
        viscous_l=nominal.viscous_l * f(spread.friction),
        coulomb_r=nominal.coulomb_r * f(spread.friction),
        coulomb_l=nominal.coulomb_l * f(spread.friction),
        coulomb_speed=nominal.coulomb_speed,
    )
