"""A designed experiment over the scenario's open choices: a map of the paper's claims.

A *design* is a set of two-level *factors*, each a pair of scenario-field settings
(low = −1, high = +1), and a full 2^k factorial or its half fraction 2^(k−1) with
the defining relation I = AB…K (the last factor's level is the product of the
others': resolution k, so with k = 6 main effects are aliased only with 5-factor
interactions and 2-factor interactions with 4-factor ones). Each *cell* is one
:class:`hil.montecarlo.campaign.Campaign` on the base scenario with the cell's settings;
every cell uses the same seeds, so trial ``i`` of every cell of every mode shares
its random numbers (common random numbers: the same uniform draws for the robot,
the same noise, the same standard-normal draws behind ŵ0).

Files in the output folder: ``design.json`` (the design, base scenario, modes,
seeds) and ``cells/<id>/`` with each cell's ``campaign.json`` and
``results.csv``, exactly the files ``dualcan montecarlo`` writes for that cell's
campaign alone (tested), so ``--resume`` and every executor work per cell.
"""

from __future__ import annotations

import dataclasses
import itertools
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.montecarlo.campaign import (
    DEFAULT_MODES,
    Campaign,
    scenario_from_mapping,
    scenario_mapping,
)
from hil.scenario import SCENARIOS, Scenario, get_scenario
from protocol.configtools import ConfigError, from_mapping
from protocol.hardware import HardwareProfile

DESIGN = "design.json"

#: Per-wheel drive torque limit [N·m] of the design's "limit" level, applied as the
#: firmware's saturation (ControllerConfig.torque_limit). A hoverboard-class hub
#: motor on an ODrive-class drive peaks near 20 N·m; it still gives this 34-kg robot
#: 2·20/0.15/34 ≈ 8 m/s² of acceleration. The one place to point at the hardware
#: profile's limit once it exists.
DRIVE_TORQUE_LIMIT = 20.0


@dataclass(frozen=True)
class Factor:
    """A two-level factor: scenario fields (dotted for nested) at level −1 and +1."""

    name: str
    low: Mapping[str, Any]
    high: Mapping[str, Any]
    low_label: str = "low"
    high_label: str = "high"

    def settings(self, level: int) -> Mapping[str, Any]:
        return self.high if level > 0 else self.low

    def label(self, level: int) -> str:
        return self.high_label if level > 0 else self.low_label


@dataclass(frozen=True)
class Design:
    """Factors and the fraction: ``half`` = 2^(k−1) with I = AB…K (resolution k)."""

    name: str
    factors: tuple[Factor, ...]
    half: bool = False
    base: str = "paper-literal"

    def __post_init__(self) -> None:
        if not self.factors:
            raise ConfigError(f"design {self.name}: no factors")
        names = [f.name for f in self.factors]
        if len(set(names)) != len(names):
            raise ConfigError(f"design {self.name}: repeated factor name in {names}")
        if self.half and len(self.factors) < 3:
            raise ConfigError(f"design {self.name}: a half fraction needs at least 3 factors")

    @property
    def resolution(self) -> int | None:
        """The design's resolution (None for a full factorial: nothing is aliased)."""
        return len(self.factors) if self.half else None

    def cells(self) -> list[tuple[int, ...]]:
        """Levels (±1 per factor) of every cell, in standard order (first factor fastest)."""
        k = len(self.factors) - (1 if self.half else 0)
        out = []
        for combo in itertools.product((-1, 1), repeat=k):
            levels = tuple(reversed(combo))
            if self.half:
                prod = 1
                for v in levels:
                    prod *= v
                levels = (*levels, prod)
            out.append(levels)
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "half": self.half,
            "base": self.base,
            "factors": [
                {
                    "name": f.name,
                    "low": dict(f.low),
                    "high": dict(f.high),
                    "low_label": f.low_label,
                    "high_label": f.high_label,
                }
                for f in self.factors
            ],
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any], where: str = "design") -> Design:
        try:
            factors = tuple(
                Factor(
                    name=str(f["name"]),
                    low=dict(f["low"]),
                    high=dict(f["high"]),
                    low_label=str(f.get("low_label", "low")),
                    high_label=str(f.get("high_label", "high")),
                )
                for f in data["factors"]
            )
            return cls(
                name=str(data.get("name", where)),
                factors=factors,
                half=bool(data.get("half", False)),
                base=str(data.get("base", "paper-literal")),
            )
        except (KeyError, TypeError, AttributeError) as exc:
            raise ConfigError(f"{where}: not a design ({type(exc).__name__}: {exc})") from None


def cell_id(levels: Sequence[int]) -> str:
    """A cell's name: one sign per factor, e.g. ``+-+--+``."""
    return "".join("+" if v > 0 else "-" for v in levels)


def _set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    node: Any = data
    parts = key.split(".")
    for i, part in enumerate(parts):
        if not isinstance(node, dict) or part not in node:
            raise ConfigError(f"design: {'.'.join(parts[: i + 1])} is not a scenario field")
        if i < len(parts) - 1:
            node = node[part]
    node[parts[-1]] = list(value) if isinstance(value, tuple) else value


def cell_scenario(design: Design, base: Scenario, levels: Sequence[int]) -> Scenario:
    """``base`` with every factor's settings at the cell's levels."""
    data = scenario_mapping(base)
    for f, v in zip(design.factors, levels, strict=True):
        for key, value in f.settings(v).items():
            _set_dotted(data, key, value)
    data["name"] = f"{base.name}[{cell_id(levels)}]"
    return scenario_from_mapping(data)


@dataclass(frozen=True)
class DesignRun:
    """What one design campaign runs: the design on a base scenario, every cell
    through the same drive limits (``hardware``; None: none, as in the paper)."""

    design: Design
    base: Scenario
    trials: int = 10
    modes: tuple[str, ...] = DEFAULT_MODES
    seed: int = 0
    hardware: HardwareProfile | None = None
    cells: tuple[tuple[int, ...], ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "cells", tuple(self.design.cells()))

    def campaign(self, levels: Sequence[int]) -> Campaign:
        """The cell's campaign: what ``dualcan montecarlo`` would run for it alone."""
        sc = cell_scenario(self.design, self.base, levels)
        return Campaign(
            scenario=sc,
            trials=self.trials,
            modes=self.modes,
            seed=self.seed,
            hardware=self.hardware,
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "design": self.design.to_json(),
            "base_scenario": scenario_mapping(self.base),
            "trials": self.trials,
            "modes": list(self.modes),
            "seed": self.seed,
            "hardware": None if self.hardware is None else dataclasses.asdict(self.hardware),
            "cells": [cell_id(c) for c in self.cells],
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> DesignRun:
        return cls(
            design=Design.from_json(data["design"]),
            base=scenario_from_mapping(data["base_scenario"]),
            trials=int(data["trials"]),
            modes=tuple(data["modes"]),
            seed=int(data["seed"]),
            hardware=None
            if data.get("hardware") is None
            else from_mapping(HardwareProfile, data["hardware"], "hardware"),
        )


def claims_design() -> Design:
    """The map of the claims: the six open choices, 2^(6−1), resolution VI (I = ABCDEF)."""
    paper, literal = SCENARIOS["paper"], SCENARIOS["paper-literal"]

    def prior(sc: Scenario) -> dict[str, Any]:
        return {k: getattr(sc, k) for k in ("w0_sigma_f", "w0_sigma_g", "p0_f", "p0_g")}

    ref0 = (0.0, 0.0, 0.7853981633974483)  # the reference's pose at t = 0 (origin, 45°)
    return Design(
        name="claims",
        half=True,
        base="paper-literal",
        factors=(
            Factor(
                "tna_friction",
                {"tna_friction": False},
                {"tna_friction": True},
                "none",
                "exact form",
            ),
            Factor("prior", prior(paper), prior(literal), "tight", "broad"),
            Factor(
                "initial_error",
                {"initial_pose": ref0},
                {"initial_pose": paper.initial_pose},
                "zero",
                "1.06",
            ),
            Factor(
                "spread",
                {"spread.mass": 0.3, "spread.inertia": 0.3},
                {"spread.mass": 0.5, "spread.inertia": 0.5},
                "±30 %",
                "±50 %",
            ),
            Factor(
                "vel_noise",
                {"encoder.vel_noise": 0.002},
                {"encoder.vel_noise": 0.01},
                "0.002",
                "0.01 turns/s",
            ),
            Factor(
                "torque_limit",
                {"torque_limit": None},
                {"torque_limit": DRIVE_TORQUE_LIMIT},
                "none",
                f"{DRIVE_TORQUE_LIMIT:g} N·m",
            ),
        ),
    )


def nominal_g(T: float = 0.05) -> tuple[float, float]:
    """g1, g2 of the nominal robot's G = T·M̄⁻¹ (10): what a right prior believes."""
    from firmware.core import tna
    from firmware.core.config import Geometry, NominalDynamics
    from plant_emulator.physics.params import RobotParams

    p = RobotParams()
    nd = NominalDynamics(d=p.d, m_c=p.m_c, m_w=p.m_w, I_c=p.I_c, I_w=p.I_w, I_m=p.I_m)
    _, G = tna.f_and_G(Geometry(b=p.b, r=p.r), nd, T, 0.0, 0.0)
    return float(G[0]), float(G[1])


#: The initial pose of the mechanism design's large initial error: 4.24 m behind the
#: reference's start (origin, 45°) on its line, heading 90° off it (error norm 4.52).
FAR_POSE = (-3.0, -3.0, -0.7853981633974483)
#: P0 of ĝ that claims to know Ĝ: 1e-6 (σ = 0.001, 1 % of g1) is 70 × below what one
#: saturated step at 12 N·m teaches, R_ε/τ² = 0.0104/144 = 7e-5.
CONFIDENT_P0_G = 1e-6


def mechanism_design() -> Design:
    """Certainty equivalence on confidently wrong estimates (docs/reproduction.md,
    "The mechanism"): the sign of the prior Ĝ, how sure the prior is, and an initial
    error that takes the wheels out of χ_f; full 2³ on ``paper-literal``."""
    g1, g2 = nominal_g(SCENARIOS["paper-literal"].T)
    return Design(
        name="mechanism",
        half=False,
        base="paper-literal",
        factors=(
            Factor(
                "g_prior",
                {"g_mean": (g1, g2)},
                {"g_mean": (-g1, -g2)},
                "nominal",
                "wrong sign",
            ),
            Factor(
                "p0_g",
                {"p0_g": 0.1, "w0_sigma_g": 0.0},
                {"p0_g": CONFIDENT_P0_G, "w0_sigma_g": 0.0},
                "honest 0.1",
                f"confident {CONFIDENT_P0_G:g}",
            ),
            Factor(
                "initial_error",
                {"initial_pose": SCENARIOS["paper-literal"].initial_pose},
                {"initial_pose": FAR_POSE},
                "1.06",
                "4.52 (leaves chi_f)",
            ),
        ),
    )


DESIGNS: dict[str, Callable[[], Design]] = {
    "claims": claims_design,
    "mechanism": mechanism_design,
}


def load_design(text: str) -> Design:
    """A built-in design by name, or a TOML file: ``name``, ``half``, ``base`` and
    ``[[factor]]`` tables with ``name``, ``low``, ``high`` (scenario fields) and labels."""
    if text in DESIGNS:
        return DESIGNS[text]()
    path = Path(text)
    if not path.is_file():
        raise ConfigError(f"--design: expected {', '.join(DESIGNS)} or a TOML file, got {text!r}")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"--design {path}: {exc}") from None
    data["factors"] = data.pop("factor", [])
    return Design.from_json(data, where=f"--design {path}")


def base_scenario(design: Design, name: str | None, seconds: float | None) -> Scenario:
    return get_scenario(name or design.base, seconds)
