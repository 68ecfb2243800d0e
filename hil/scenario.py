"""Scenarios: one place that decides everything the paper leaves open (DESIGN.md
point 7) and builds, from (scenario, mode, seed), the controller's and the
plant's configurations.

Modes differ *only* as the paper says: Q3 (Remark 3.6) or law (7) for TNA.
Everything random is drawn from one trial seed with common random numbers: the
robot, the noise and ŵ0 are the same for every mode of a trial.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware.core.config import (
    ControllerConfig,
    EstimatorConfig,
    Geometry,
    KinematicGains,
    Mode,
    NominalDynamics,
    RBFConfig,
    ReferenceConfig,
)
from plant_emulator.physics.params import ParameterSpread, RobotParams
from plant_emulator.physics.plant import DEFAULT_H, PlantConfig
from plant_emulator.physics.sensors import EncoderConfig
from protocol.configtools import ConfigError, check_period, check_seconds, from_mapping

TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class Scenario:
    """A documented experimental setting (docs/reproduction.md explains each choice)."""

    name: str = "paper"  #: the named scenario these values start from (paper, circle)
    seconds: float = 180.0  #: duration of a trial [s], at least one period T
    T: float = 0.05  #: sampling interval T [s] (the paper's 50 ms), 1 ms .. 1 s as --period
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    #: the robot's known start pose (x, y, φ) [m, m, rad]
    initial_pose: tuple[float, float, float] = (-0.5, -0.5, 0.0)
    spread: ParameterSpread = field(default_factory=ParameterSpread)
    #: ε_k of (5) [rad/s per step]: 0.05 is a disturbance torque of ~0.5 N·m RMS per
    #: wheel (unmodelled caster, floor, torque ripple), the size of the modelled
    #: friction; docs/reproduction.md, "Noise". (Was 0.01, ~0.1 N·m: below Coulomb.)
    eps_sigma: float = 0.05
    #: Vel_Estimate noise 0.01 turns/s: an ODrive-like PLL on an 8192-CPR encoder
    #: read at 20 Hz (docs/reproduction.md, "Noise"). (Was 0.002 turns/s.)
    encoder: EncoderConfig = field(default_factory=lambda: EncoderConfig(vel_noise=0.01))
    gains: KinematicGains = field(default_factory=KinematicGains)
    kd: float = 0.0  #: k_d of law (7), in (-1, 1): checked as [controller] kd
    q1: tuple[float, float] = (1.0, 1.0)  #: diagonal of Q1 (Def. 3.10), > 0: [controller] q1
    q2: tuple[float, float] = (1e-4, 1e-4)  #: diagonal of Q2 (Def. 3.10), >= 0: [controller] q2
    rbf: RBFConfig = field(default_factory=RBFConfig)
    p0_f: float = 0.01  #: prior variance of each RBF weight (P_0): [controller.estimator]
    p0_g: float = 0.0125  #: prior variance of ĝ1, ĝ2 (P_0): [controller.estimator]
    w0_sigma_f: float = 0.02  #: std of the random initial RBF weights ŵ0 (§IV)
    w0_sigma_g: float = 0.05  #: std of the random initial ĝ1, ĝ2 in ŵ0 (§IV)
    #: prior mean w̄0 of ĝ1, ĝ2 (ŵ0's ĝ is drawn about it); (0, 0): no prior
    #: knowledge (§IV). Another value is a prior *belief* about Ĝ, right or wrong
    g_mean: tuple[float, float] = (0.0, 0.0)
    torque_limit: float | None = None  #: clip each wheel torque to ± this [N·m]; unset: none
    #: law (7) of TNA knows the friction model's form and nominal coefficients;
    #: false: its friction terms are zero (§IV lists no nominal friction)
    tna_friction: bool = True

    def __post_init__(self) -> None:
        if not self.seconds > 0.0:
            raise ConfigError(f"seconds: expected a positive number, got {self.seconds!r}")
        check_period(self.T)  # 1 ms .. 1 s, as --period
        check_seconds(self.seconds, self.T)  # one period .. 24 h

    @property
    def steps(self) -> int:
        """Number of control steps k = 0 … steps−1 in a run."""
        return round(self.seconds / self.T)

    @property
    def R_eps(self) -> float:
        """Variance of each component of y_k's noise seen by the estimator.

        y_k = ν_k − ν_k−1 of *measured* rates: the plant's ε_k plus the difference
        of two independent velocity-estimate errors, σ_ε² + 2(2π σ_vel)².
        """
        s_v = TWO_PI * self.encoder.vel_noise
        return self.eps_sigma**2 + 2.0 * s_v * s_v


#: The paper read literally where it speaks (docs/reproduction.md, "paper-literal"):
#: TNA knows §IV's nominal values and no friction; the adaptive modes' prior is broad
#: (σ of ŵ0 a few times the physical scale of f and Ĝ) and ŵ0 is a draw from it.
PAPER_LITERAL = Scenario(
    name="paper-literal",
    tna_friction=False,
    w0_sigma_f=0.1,
    w0_sigma_g=0.3,
    p0_f=0.01002,
    p0_g=0.1,
)

SCENARIOS: dict[str, Scenario] = {
    "paper": Scenario(),
    "paper-literal": PAPER_LITERAL,
    "circle": Scenario(name="circle", reference=ReferenceConfig(shape="circle", size=5.0)),
}


def get_scenario(name: str, seconds: float | None = None, **overrides: Any) -> Scenario:
    """A named scenario, optionally with its duration and fields changed."""
    if name not in SCENARIOS:
        raise ConfigError(f"scenario: expected one of {', '.join(SCENARIOS)}, got {name!r}")
    sc = SCENARIOS[name]
    if seconds is not None:
        overrides["seconds"] = seconds
    return with_fields(sc, **overrides) if overrides else sc


def with_fields(sc: Scenario, **changes: Any) -> Scenario:
    """``sc`` with some fields changed, checked like a TOML override (keeps the rest)."""
    return from_mapping(Scenario, {**_as_mapping(sc), **changes}, "scenario")


def _as_mapping(sc: Scenario) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f in dataclasses.fields(sc):
        v = getattr(sc, f.name)
        is_instance = dataclasses.is_dataclass(v) and not isinstance(v, type)
        out[f.name] = dataclasses.asdict(v) if is_instance else v
    return out


def trial_seeds(seed: int) -> tuple[int, int, int]:
    """(robot_seed, noise_seed, w0_seed) derived from one trial seed."""
    a, b, c = np.random.SeedSequence(seed).generate_state(3)
    return int(a), int(b), int(c)


def controller_config(sc: Scenario, mode: Mode, seed: int, **overrides: Any) -> ControllerConfig:
    """The firmware's configuration for ``mode`` on trial ``seed`` of ``sc``."""
    _, _, w0_seed = trial_seeds(seed)
    nominal = RobotParams()
    cfg = ControllerConfig(
        mode=mode,
        T=sc.T,
        kd=sc.kd,
        q1=sc.q1,
        q2=sc.q2,
        torque_limit=sc.torque_limit,
        initial_pose=sc.initial_pose,
        w0_seed=w0_seed,
        geometry=Geometry(b=nominal.b, r=nominal.r),
        nominal=NominalDynamics(
            d=nominal.d,
            m_c=nominal.m_c,
            m_w=nominal.m_w,
            I_c=nominal.I_c,
            I_w=nominal.I_w,
            I_m=nominal.I_m,
            viscous=nominal.viscous_r if sc.tna_friction else 0.0,
            coulomb=nominal.coulomb_r if sc.tna_friction else 0.0,
            coulomb_speed=nominal.coulomb_speed,
        ),
        gains=sc.gains,
        rbf=sc.rbf,
        estimator=EstimatorConfig(
            p0_f=sc.p0_f,
            p0_g=sc.p0_g,
            g1_mean=sc.g_mean[0],
            g2_mean=sc.g_mean[1],
            w0_sigma_f=sc.w0_sigma_f,
            w0_sigma_g=sc.w0_sigma_g,
            R_eps=sc.R_eps,
        ),
        reference=sc.reference,
    )
    if overrides:
        cfg = from_mapping(ControllerConfig, {**_as_mapping(cfg), **overrides}, "controller")  # type: ignore[arg-type]
    return cfg


def plant_config(sc: Scenario, seed: int) -> PlantConfig:
    """The emulated robot of trial ``seed`` of ``sc`` (identical for every mode)."""
    robot_seed, noise_seed, _ = trial_seeds(seed)
    n_sub = max(1, math.ceil(sc.T / DEFAULT_H - 1e-9))  # internal steps per T, h <= 5 ms
    return PlantConfig(
        nominal=RobotParams(),
        spread=sc.spread,
        randomise=True,
        robot_seed=robot_seed,
        noise_seed=noise_seed,
        T=sc.T,
        h=sc.T / n_sub,
        eps_sigma=sc.eps_sigma,
        encoder=sc.encoder,
        initial_pose=sc.initial_pose,
    )
