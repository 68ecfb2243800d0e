"""Configuration of the controller core: frozen dataclasses, checked on construction.

Symbols follow Bugeja & Fabri. Every check raises
:class:`protocol.configtools.ConfigError` naming the field and what was expected;
:func:`protocol.configtools.from_mapping` prefixes the TOML section.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from protocol.configtools import ConfigError, check_period

Mode = Literal["hce", "cautious", "dual", "tna"]
MODES: tuple[Mode, ...] = ("hce", "cautious", "dual", "tna")
#: Q3 as a multiple of Q1 for each adaptive mode (Remark 3.6, §IV).
Q3_SCALE_OF_MODE: dict[str, float] = {"hce": -1.0, "cautious": 0.0, "dual": -0.8}


def _positive(name: str, value: float) -> None:
    if not value > 0.0:
        raise ConfigError(f"{name}: expected a positive number, got {value!r}")


def _non_negative(name: str, value: float) -> None:
    if not value >= 0.0:
        raise ConfigError(f"{name}: expected a number >= 0, got {value!r}")


@dataclass(frozen=True)
class Geometry:
    """Wheel geometry known to the firmware (§II): b [m] half axle, r [m] wheel radius."""

    b: float = 0.5
    r: float = 0.15

    def __post_init__(self) -> None:
        _positive("b", self.b)
        _positive("r", self.r)


@dataclass(frozen=True)
class NominalDynamics:
    """Nominal inertial and friction parameters (§IV), used only by TNA, law (7).

    Friction per wheel: ``viscous·ν + coulomb·tanh(ν / coulomb_speed)`` [N·m].
    """

    d: float = 0.2
    m_c: float = 30.0
    m_w: float = 2.0
    I_c: float = 15.0
    I_w: float = 0.005
    I_m: float = 0.0025
    viscous: float = 0.05
    coulomb: float = 0.2
    coulomb_speed: float = 0.2

    def __post_init__(self) -> None:
        for name in ("m_c", "m_w", "I_c", "I_w", "coulomb_speed"):
            _positive(name, getattr(self, name))
        for name in ("d", "I_m", "viscous", "coulomb"):
            _non_negative(name, getattr(self, name))


@dataclass(frozen=True)
class KinematicGains:
    """Design parameters (k1, k2, k3) > 0 of the kinematic law (6)."""

    k1: float = 2.0
    k2: float = 4.0
    k3: float = 3.0

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "k3"):
            _positive(name, getattr(self, name))


@dataclass(frozen=True)
class RBFConfig:
    """Gaussian RBF network of Def. 3.1-3.4 on a square grid over χ_f.

    ``per_axis``² centres m_fi on a regular grid over χ_f = [lo, hi]² [rad/s];
    R_f = ``R_f``·I₂ [(rad/s)²].
    """

    lo: float = -5.0
    hi: float = 20.0
    per_axis: int = 7
    R_f: float = 100.0

    def __post_init__(self) -> None:
        if not self.hi > self.lo:
            raise ConfigError(f"hi: expected hi > lo, got lo={self.lo!r}, hi={self.hi!r}")
        if self.per_axis < 1:
            raise ConfigError(f"per_axis: expected an integer >= 1, got {self.per_axis!r}")
        _positive("R_f", self.R_f)

    @property
    def L_f(self) -> int:
        """Number of basis functions L_f (Def. 3.4)."""
        return self.per_axis * self.per_axis


@dataclass(frozen=True)
class EstimatorConfig:
    """Prior and noise of the Kalman weight estimator (11)-(12), Assumption 3.4.

    The prior p(w*_0) = N(w̄_0, R_w0) has mean ``w̄_0 = (0, …, 0, g1_mean, g2_mean)``
    and diagonal covariance R_w0 = P_0: ``p0_f`` for each RBF weight, ``p0_g`` for
    ĝ1, ĝ2. The initial estimate is drawn at random about the prior mean (§IV),
    ŵ_0 ~ N(w̄_0, diag(w0_sigma_f², w0_sigma_g²)); P_0 must then cover both that
    draw and the distance of w̄_0 from the truth (an honest prior):
    ``p0_* >= w0_sigma_*²`` is enforced.
    ``R_eps`` is the variance [(rad/s)²] of each component of ε_k in (5).
    ``q_drift`` ≥ 0 adds Q = q_drift·I to the (otherwise static, F = I, Q = 0)
    weight model for parameters that drift; 0 reproduces the paper.
    """

    p0_f: float = 0.01
    p0_g: float = 0.01
    g1_mean: float = 0.0
    g2_mean: float = 0.0
    w0_sigma_f: float = 0.02
    w0_sigma_g: float = 0.05
    R_eps: float = 1e-3
    q_drift: float = 0.0

    def __post_init__(self) -> None:
        _positive("p0_f", self.p0_f)
        _positive("p0_g", self.p0_g)
        _non_negative("w0_sigma_f", self.w0_sigma_f)
        _non_negative("w0_sigma_g", self.w0_sigma_g)
        for kind in ("f", "g"):
            p0, sigma = getattr(self, f"p0_{kind}"), getattr(self, f"w0_sigma_{kind}")
            if p0 < sigma * sigma:
                raise ConfigError(
                    f"p0_{kind}: the prior P0 = {p0!r} claims less uncertainty than the "
                    f"spread of the random initial weights (w0_sigma_{kind}² = {sigma * sigma!r})"
                )
        _positive("R_eps", self.R_eps)
        _non_negative("q_drift", self.q_drift)


@dataclass(frozen=True)
class ReferenceConfig:
    """The virtual vehicle (§III): a smooth closed path traversed with a speed ramp.

    ``shape``: "eight" (lemniscate of Gerono, the default paper-like scenario) or
    "circle". The path parameter θ(t) has rate Ω·(1 − e^{−t/ramp})², Ω chosen so the
    top speed along the path is ``v_max`` [m/s]; ``size`` [m] is the half-width.
    The path starts at ``origin`` (x, y) [m].
    """

    shape: Literal["eight", "circle"] = "eight"
    v_max: float = 1.8
    size: float = 6.0
    ramp: float = 4.0
    origin: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        _positive("v_max", self.v_max)
        _positive("size", self.size)
        _positive("ramp", self.ramp)


@dataclass(frozen=True)
class ControllerConfig:
    """Everything the controller core needs. Defaults reproduce the paper's setting.

    Q1, Q2, Q3 are diagonal (Def. 3.10) and given by their diagonals. Q3 is set by
    ``mode`` exactly as Remark 3.6 (HCE −Q1, cautious 0, dual −0.8·Q1); for the dual
    mode ``q3_scale`` ∈ [−1, 0] chooses another Q3 = q3_scale·Q1, or ``q3`` gives the
    diagonal directly (each element in [−q1, 0]).

    ``yd``: "consistent" (DESIGN.md point 2, y_d = ν_c,k+1 − ν_k + k_d(ν_c,k − ν_k))
    or "printed" (Definition 3.9 as printed, y_d = ν_c,k+1 − ν_c,k).
    ``torque_limit`` [N·m] saturates each wheel torque (the drives' limit of the
    hardware profile, by default, on every drive-facing command); None = no limit
    (the paper's simulation).
    ``initial_pose`` (x, y, φ) [m, m, rad] is the robot's known start pose.
    ``wire_float32`` rounds output torques to float32, as the CAN frame carries them
    (off only to check closed-loop algebra to float64 precision).
    ``w0_seed`` seeds the random initial weights ŵ0 ~ N(w̄0, R_w0) (§IV).
    """

    mode: Mode = "dual"
    T: float = 0.05
    kd: float = 0.0
    q1: tuple[float, float] = (1.0, 1.0)
    q2: tuple[float, float] = (1e-4, 1e-4)
    q3_scale: float | None = None
    q3: tuple[float, float] | None = None
    yd: Literal["consistent", "printed"] = "consistent"
    torque_limit: float | None = None
    initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    w0_seed: int = 0
    wire_float32: bool = True
    geometry: Geometry = field(default_factory=Geometry)
    nominal: NominalDynamics = field(default_factory=NominalDynamics)
    gains: KinematicGains = field(default_factory=KinematicGains)
    rbf: RBFConfig = field(default_factory=RBFConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"mode: expected one of {', '.join(MODES)}, got {self.mode!r}")
        check_period(self.T)  # 1 ms .. 1 s, as the scenario's T and --period
        if not -1.0 < self.kd < 1.0:
            raise ConfigError(f"kd: expected -1 < kd < 1 (law (7)), got {self.kd!r}")
        for i, q in enumerate(self.q1):
            if not q > 0.0:
                raise ConfigError(
                    f"q1: Q1 must be positive definite (Def. 3.10), element {i} is {q!r}"
                )
        for i, q in enumerate(self.q2):
            if not q >= 0.0:
                raise ConfigError(
                    f"q2: Q2 must be positive semi-definite (Def. 3.10), element {i} is {q!r}"
                )
        if self.mode in ("hce", "cautious") and (self.q3 is not None or self.q3_scale is not None):
            raise ConfigError(
                f"q3: Q3 is fixed by mode {self.mode!r} (Remark 3.6); "
                "use mode = 'dual' to choose Q3"
            )
        if self.q3 is not None and self.q3_scale is not None:
            raise ConfigError("q3: give either q3 or q3_scale, not both")
        if self.q3_scale is not None and not -1.0 <= self.q3_scale <= 0.0:
            raise ConfigError(
                f"q3_scale: expected a number in [-1, 0] (Q3 = q3_scale·Q1 must lie in "
                f"[-Q1, 0], Def. 3.10), got {self.q3_scale!r}"
            )
        if self.q3 is not None:
            for i, (q3, q1) in enumerate(zip(self.q3, self.q1)):
                if not -q1 <= q3 <= 0.0:
                    raise ConfigError(
                        f"q3: element {i} is {q3!r}, expected in [-q1, 0] = [{-q1}, 0] (Def. 3.10)"
                    )
        if self.torque_limit is not None:
            _positive("torque_limit", self.torque_limit)
            if not math.isfinite(self.torque_limit):
                raise ConfigError(
                    f"torque_limit: expected a finite number, got {self.torque_limit!r}"
                )
        if not all(math.isfinite(v) for v in self.initial_pose):
            raise ConfigError(f"initial_pose: expected finite numbers, got {self.initial_pose!r}")

    @property
    def Q3(self) -> tuple[float, float]:
        """Diagonal of Q3 in effect (Remark 3.6; zero for TNA, which does not use it)."""
        if self.q3 is not None:
            return self.q3
        if self.mode == "tna":
            return (0.0, 0.0)
        scale = self.q3_scale if self.q3_scale is not None else Q3_SCALE_OF_MODE[self.mode]
        return (scale * self.q1[0], scale * self.q1[1])

    @property
    def Q4(self) -> tuple[float, float]:
        """Q4 ≜ Q1 + Q3 (Def. 3.11)."""
        q3 = self.Q3
        return (self.q1[0] + q3[0], self.q1[1] + q3[1])
