"""The paper's Monte Carlo comparison (§IV, Table I) on any ``concurrent.futures`` executor.

This module holds what a campaign *is*: its trials, variants and sweeps, and its
``campaign.json`` form. The running, the statistics and the report live beside it.

A *campaign* is ``trials`` independent trials of one documented scenario
(:mod:`hil.scenario`), each run in every *variant*: the modes of (14) and TNA, or,
with a sweep, every (mode, sweep value). Trial ``i`` has seed ``seed + i`` and
common random numbers (:func:`hil.scenario.trial_seeds`): the same robot, noise
and ŵ0 for every variant, so the variants differ only as the paper says (Q3, or
law (7) for TNA) plus, for a sweep, the one swept value. ``dualcan sim --seed i``
reproduces trial ``i`` of a campaign with ``seed = 0``.

A trial that diverges (‖p_r − p‖ > :data:`hil.trial.DIVERGENCE_NORM` or
non-finite) is *kept and counted*: it is stopped there and accrues
DIVERGENCE_NORM per remaining step (its cost is *capped*); every report says how
many trials were capped. Variances are sample variances (ddof = 1).

Files in the output folder:

- ``campaign.json``: what was run (scenario, modes, sweep, seeds, code version);
- ``results.csv``: one row per (trial, variant), appended as trials finish and
  rewritten sorted at the end, so an interrupted and resumed campaign leaves the
  same file as an uninterrupted one (``wall_time`` and ``cpu_time`` aside: measured);
- ``summary.json``, ``table1.txt`` and the plots, written by :mod:`hil.montecarlo.outputs`.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from firmware.core.config import MODES
from hil.scenario import Scenario
from protocol.configtools import ConfigError, from_mapping
from protocol.hardware import HardwareProfile

DEFAULT_MODES: tuple[str, ...] = ("hce", "cautious", "dual", "tna")
#: Q3 as the sweep parameter: the dual mode with Q3 = q3_scale·Q1 for each value.
Q3_PARAM = "q3_scale"
#: Controller overrides that set Q3; they apply to the dual mode only.
_Q3_KEYS = ("q3", "q3_scale")
CAMPAIGN = "campaign.json"


# --------------------------------------------------------------------------- campaign
@dataclass(frozen=True)
class Sweep:
    """One swept scalar: ``q3_scale`` (dual mode, Q3 = value·Q1) or a scenario field.

    A scenario field may be nested with dots (``spread.friction``); the swept
    scenario is the same for every mode.
    """

    param: str
    values: tuple[float, ...]

    @property
    def is_q3(self) -> bool:
        return self.param == Q3_PARAM


def parse_sweep(text: str) -> Sweep:
    """``"name=v1,v2,…"`` -> :class:`Sweep`; a one-line :class:`ConfigError` if malformed."""
    name, sep, rest = text.partition("=")
    name = name.strip()
    if not sep or not name:
        raise ConfigError(f"--sweep: expected NAME=V1,V2,..., got {text!r}")
    try:
        values = tuple(float(v) for v in rest.split(",") if v.strip())
    except ValueError:
        raise ConfigError(f"--sweep {name}: expected numbers separated by commas") from None
    if not values:
        raise ConfigError(f"--sweep {name}: no values given")
    if len(set(values)) != len(values):
        raise ConfigError(f"--sweep {name}: repeated values in {list(values)}")
    sw = Sweep(name, values)
    if sw.is_q3:
        for v in values:
            if not -1.0 <= v <= 0.0:
                raise ConfigError(
                    f"--sweep q3_scale: {v!r} is outside [-1, 0] (Q3 = q3_scale·Q1 must lie "
                    "in [-Q1, 0], Def. 3.10)"
                )
    return sw


def scenario_mapping(sc: Scenario) -> dict[str, Any]:
    """The scenario as plain data (nested dicts, tuples as lists): JSON- and TOML-like."""
    out: dict[str, Any] = json.loads(json.dumps(dataclasses.asdict(sc)))
    return out


def scenario_from_mapping(data: Mapping[str, Any]) -> Scenario:
    return from_mapping(Scenario, data, "scenario")


def scenario_with(sc: Scenario, param: str, value: float) -> Scenario:
    """``sc`` with the scalar field ``param`` (dotted for nested) set to ``value``."""
    data = scenario_mapping(sc)
    node: Any = data
    parts = param.split(".")
    for i, part in enumerate(parts):
        if not isinstance(node, dict) or part not in node:
            where = ".".join(parts[: i + 1])
            known = ", ".join(sorted(node)) if isinstance(node, dict) else ""
            raise ConfigError(f"--sweep {param}: {where} is not a scenario field; known: {known}")
        if i < len(parts) - 1:
            node = node[part]
    old = node[parts[-1]]
    if isinstance(old, bool) or not isinstance(old, (int, float)):
        raise ConfigError(
            f"--sweep {param}: only scalar numeric fields can be swept (it is {old!r})"
        )
    node[parts[-1]] = int(value) if isinstance(old, int) and float(value).is_integer() else value
    return scenario_from_mapping(data)


@dataclass(frozen=True)
class TrialSpec:
    """Everything one trial needs; picklable, so it can travel to any executor."""

    trial: int
    seed: int
    mode: str
    sweep_param: str | None
    sweep_value: float | None
    scenario: Scenario
    overrides: dict[str, Any] = field(default_factory=dict)
    hardware: HardwareProfile | None = None  #: drive limits (None: the paper's, none)

    @property
    def key(self) -> tuple[str, int, str]:
        return (fmt_value(self.sweep_value), self.trial, self.mode)


@dataclass(frozen=True)
class Campaign:
    """What a campaign runs. ``scenario.seconds`` is the duration of every trial."""

    scenario: Scenario
    trials: int = 100
    modes: tuple[str, ...] = DEFAULT_MODES
    seed: int = 0
    controller_overrides: dict[str, Any] = field(default_factory=dict)
    sweep: Sweep | None = None
    hardware: HardwareProfile | None = None  #: drive limits (None: the paper's, none)

    def __post_init__(self) -> None:
        if self.trials < 1:
            raise ConfigError(f"--trials: expected an integer >= 1, got {self.trials!r}")
        if not self.modes:
            raise ConfigError("--modes: no modes given")
        for m in self.modes:
            if m not in MODES:
                raise ConfigError(f"--modes: expected some of {', '.join(MODES)}, got {m!r}")
        if len(set(self.modes)) != len(self.modes):
            raise ConfigError(f"--modes: repeated mode in {','.join(self.modes)}")
        if self.sweep is not None and self.sweep.is_q3:
            if any(k in self.controller_overrides for k in _Q3_KEYS):
                raise ConfigError(
                    "--sweep q3_scale: the config file's [controller] also sets Q3; remove one"
                )
        elif self.sweep is not None:
            scenario_with(self.scenario, self.sweep.param, self.sweep.values[0])  # validate

    # ------------------------------------------------------------- variants
    def variants(self) -> list[tuple[str, float | None]]:
        """(mode, sweep value) columns, in report order."""
        if self.sweep is None:
            return [(m, None) for m in self.modes]
        if self.sweep.is_q3:
            return [("dual", v) for v in self.sweep.values]
        return [(m, v) for v in self.sweep.values for m in self.modes]

    def scenario_for(self, sweep_value: float | None) -> Scenario:
        if self.sweep is None or self.sweep.is_q3 or sweep_value is None:
            return self.scenario
        return scenario_with(self.scenario, self.sweep.param, sweep_value)

    def overrides_for(self, mode: str, sweep_value: float | None) -> dict[str, Any]:
        """Controller overrides of ``mode``: Q3 settings reach the dual mode only."""
        out = dict(self.controller_overrides)
        if mode != "dual":
            for k in _Q3_KEYS:
                out.pop(k, None)
        if self.sweep is not None and self.sweep.is_q3:
            out[Q3_PARAM] = sweep_value
        return out

    def check(self) -> None:
        """Build every variant's controller configuration once, before any trial runs,
        so a bad ``[controller]`` value is one :class:`ConfigError`, not N failed trials."""
        from hil.nodeargs import firmware_torque_limit
        from hil.scenario import controller_config

        for mode, value in self.variants():
            over = self.overrides_for(mode, value)
            if self.hardware is not None:  # as hil.trial.run_trial: the scenario's own too
                asked = over.get("torque_limit", self.scenario_for(value).torque_limit)
                over["torque_limit"] = firmware_torque_limit(self.hardware, asked)
            controller_config(
                self.scenario_for(value),
                mode,  # type: ignore[arg-type]  # one of MODES, checked by the CLI
                self.seed,
                **over,
            )

    def specs(self) -> list[TrialSpec]:
        """All trials, trial-major (every variant of trial 0 first)."""
        scen = {v: self.scenario_for(v) for _, v in self.variants()}
        param = self.sweep.param if self.sweep else None
        return [
            TrialSpec(
                trial=i,
                seed=self.seed + i,
                mode=mode,
                sweep_param=param,
                sweep_value=value,
                scenario=scen[value],
                overrides=self.overrides_for(mode, value),
                hardware=self.hardware,
            )
            for i in range(self.trials)
            for mode, value in self.variants()
        ]

    # ---------------------------------------------------------- persistence
    def to_json(self) -> dict[str, Any]:
        return {
            "trials": self.trials,
            "seconds": self.scenario.seconds,
            "T": self.scenario.T,
            "modes": list(self.modes),
            "seed": self.seed,
            "sweep": None
            if self.sweep is None
            else {"param": self.sweep.param, "values": list(self.sweep.values)},
            "controller_overrides": json.loads(json.dumps(self.controller_overrides)),
            "scenario": scenario_mapping(self.scenario),
            "hardware": None if self.hardware is None else dataclasses.asdict(self.hardware),
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Campaign:
        sw = data.get("sweep")
        return cls(
            scenario=scenario_from_mapping(data["scenario"]),
            trials=int(data["trials"]),
            modes=tuple(data["modes"]),
            seed=int(data["seed"]),
            controller_overrides=dict(data.get("controller_overrides") or {}),
            sweep=None if sw is None else Sweep(sw["param"], tuple(float(v) for v in sw["values"])),
            hardware=None
            if data.get("hardware") is None
            else from_mapping(HardwareProfile, data["hardware"], "hardware"),
        )

    def identity(self) -> dict[str, Any]:
        """What must match for a resume (everything but the number of trials)."""
        d = self.to_json()
        d.pop("trials")
        return d


def fmt_value(v: float | None) -> str:
    """A sweep value as ``results.csv`` writes it: ``repr`` of the float, '' for none."""
    return "" if v is None else repr(float(v))
