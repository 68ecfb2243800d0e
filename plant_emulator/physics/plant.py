"""One emulated robot: true state, RK4 physics, disturbance ε_k and encoders.

The disturbance realises ε_k of (5): a torque τ_d = M̄ ε_k / T held over each
sampling interval adds, through M̄⁻¹, a velocity increment of ε_k ~ N(0, σ_ε² I)
per interval. Random streams: the robot's parameters come from ``robot_seed``;
disturbance and encoder noise from ``noise_seed``, drawn in a fixed order (two
normals per interval for ε, two per encoder reading), so a run is reproducible
whatever the transport. A reading belongs to its instant: reading the same state
again (a cyclic frame and a remote request at the same instant, the cyclic frames
of a robot that is not being stepped) returns the same values and draws nothing,
so how many frames report an instant never changes the random stream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from plant_emulator.physics.integrator import RK4, State
from plant_emulator.physics.model import ReducedDynamics
from plant_emulator.physics.params import ParameterSpread, RobotParams, sample_robot
from plant_emulator.physics.sensors import EncoderConfig, encoder_reading
from protocol.configtools import ConfigError

#: Internal RK4 step [s], chosen by the step-halving test (tests/plant_emulator/test_physics.py):
#: halving it changes the state after 10 s by < 1e-7 (measured 1.5e-8), far below
#: one encoder count (7.7e-4 rad).
DEFAULT_H = 0.005


@dataclass(frozen=True)
class PlantConfig:
    """The emulated robot. ``randomise`` False gives the nominal robot exactly."""

    nominal: RobotParams = field(default_factory=RobotParams)
    spread: ParameterSpread = field(default_factory=ParameterSpread)
    randomise: bool = True
    robot_seed: int = 0
    noise_seed: int = 1
    T: float = 0.05
    h: float = DEFAULT_H
    eps_sigma: float = 0.01
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    friction: bool = True

    def __post_init__(self) -> None:
        if not self.T > 0.0:
            raise ConfigError(f"T: expected a positive number, got {self.T!r}")
        if not 0.0 < self.h <= self.T:
            raise ConfigError(f"h: expected 0 < h <= T, got {self.h!r}")
        if abs(self.T / self.h - round(self.T / self.h)) > 1e-9:
            raise ConfigError(f"h: T = {self.T} must be a whole number of steps h = {self.h}")
        if not self.eps_sigma >= 0.0:
            raise ConfigError(f"eps_sigma: expected a number >= 0, got {self.eps_sigma!r}")


class Plant:
    """The robot in the loop. ``advance`` integrates; ``encoders`` reads the sensors."""

    def __init__(self, cfg: PlantConfig) -> None:
        self.cfg = cfg
        self.params = (
            sample_robot(cfg.nominal, cfg.spread, cfg.robot_seed) if cfg.randomise else cfg.nominal
        )
        self.dynamics = ReducedDynamics(self.params)
        self.rk4 = RK4(self.dynamics, cfg.h)
        self.rk4.friction = cfg.friction
        self._rng = np.random.default_rng(cfg.noise_seed)
        x, y, phi = cfg.initial_pose
        self.state: State = (x, y, phi, 0.0, 0.0, 0.0, 0.0)
        self.t = 0.0
        self.steps = 0  # whole h-steps integrated
        #: [s] of the current step h integrated already (realtime: up to an event inside
        #: it, :meth:`advance_piece`); 0 between whole steps
        self.part = 0.0
        self._n_per_T = round(cfg.T / cfg.h)
        self._td = (0.0, 0.0)  # disturbance torque τ_d of the current interval
        self.eps = (0.0, 0.0)  # ε of the current interval
        self._z: tuple[float, float] | None = None  # the noise draws of this state

    def _draw_disturbance(self) -> None:
        s = self.cfg.eps_sigma
        if s == 0.0:
            self.eps, self._td = (0.0, 0.0), (0.0, 0.0)
            return
        # Python floats (exact): numpy scalars would carry into every RK4 operation
        e0, e1 = (self._rng.standard_normal(2) * s).tolist()
        (m11, m12), (m21, m22) = self.dynamics.M_bar.tolist()
        T = self.cfg.T
        self.eps = (e0, e1)
        self._td = ((m11 * e0 + m12 * e1) / T, (m21 * e0 + m22 * e1) / T)

    def advance(self, tau_r: float, tau_l: float, n_steps: int | None = None) -> None:
        """Integrate ``n_steps`` internal steps (default: one interval T) holding τ."""
        n = self._n_per_T if n_steps is None else n_steps
        s, rk = self.state, self.rk4
        for _ in range(n):
            if self.steps % self._n_per_T == 0:
                self._draw_disturbance()
            s = rk.step(s, tau_r + self._td[0], tau_l + self._td[1])
            self.steps += 1
        self.state = s
        self.t = self.steps * self.cfg.h
        if n:
            self._z = None

    def advance_piece(self, tau_r: float, tau_l: float, dt: float, completes: bool) -> None:
        """Integrate ``dt`` [s] of the current internal step h holding τ: up to an event
        inside it, or (``completes``) its rest, which counts it as a step. The interval's
        disturbance is drawn where a whole step would draw it (at the start of its first
        step), so the noise stream is a whole-step integration's."""
        if self.part == 0.0 and self.steps % self._n_per_T == 0:
            self._draw_disturbance()
        self.state = self.rk4.step_by(self.state, tau_r + self._td[0], tau_l + self._td[1], dt)
        if completes:
            self.steps += 1
            self.part = 0.0
        else:
            self.part += dt
        self.t = self.steps * self.cfg.h + self.part
        self._z = None

    def encoders(self, ratio: float = 1.0, cpr: int = 0) -> tuple[float, float, float, float]:
        """(pos_r, pos_l [turns], vel_r, vel_l [turns/s]), float32-valued: the wheels'
        encoders, or through a gearbox (``ratio``, ``cpr`` per motor turn) the motors'
        (:func:`encoder_reading`). The noise of the current state is drawn once (see
        the module text), so asking again repeats the reading and the seeded noise
        stream is the same whoever asks, and how often."""
        z = self._z
        if z is None:
            z0, z1 = self._rng.standard_normal(2)
            self._z = z = (float(z0), float(z1))
        s, enc = self.state, self.cfg.encoder
        pr, vr = encoder_reading(s[3], s[5], enc, z[0], ratio, cpr)
        pl, vl = encoder_reading(s[4], s[6], enc, z[1], ratio, cpr)
        return pr, pl, vr, vl

    def stop_wheels(self) -> None:
        """Bring the wheels to rest (a tripped drive brakes). A coordinate that is no
        longer finite (an exploding integration) is set to 0: the robot is lost, and
        the drives have already faulted."""
        s = self.state
        pose = tuple(v if math.isfinite(v) else 0.0 for v in s[:5])
        self.state = (*pose, 0.0, 0.0)  # type: ignore[assignment]
        self._z = None

    @property
    def true_pose(self) -> tuple[float, float, float]:
        """True (x, y, φ) [m, m, rad] of P_o, for evaluation only."""
        return self.state[0], self.state[1], self.state[2]

    @property
    def nu(self) -> tuple[float, float]:
        """True wheel rates (ν_r, ν_l) [rad/s]."""
        return self.state[5], self.state[6]

    def kinetic_energy(self) -> float:
        """½ νᵀ M̄ ν [J]."""
        nr, nl = self.nu
        M = self.dynamics.M_bar
        return float(0.5 * (M[0, 0] * nr * nr + 2.0 * M[0, 1] * nr * nl + M[1, 1] * nl * nl))

    def is_finite(self) -> bool:
        return all(math.isfinite(v) for v in self.state)
