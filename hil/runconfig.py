"""The user's TOML run configuration: ``[scenario]`` and ``[controller]`` tables.

Example::

    [scenario]
    seconds = 60
    eps_sigma = 0.02
    [scenario.spread]
    friction = 0.3

    [controller]
    q3_scale = -0.5      # only with mode = "dual"
    torque_limit = 10.0   # at most the hardware profile's (12 N·m) where drives are involved

    [node]               # the firmware node (firmware.nodeconfig.NodeConfig)
    stale_periods = 5

    [emulator]           # the emulator node (plant_emulator.config.EmulatorNodeConfig)
    watchdog_timeout = 0.5

    [faults]             # fault injection on the node's bus (hil.faults.spec grammar)
    spec = "drop=0.05,delay=2ms"

    [bus]                # dualcan bus: host, port, channel
    port = 54701

    [fuzz]               # dualcan fuzz (hil.faults.fuzzconfig.FuzzConfig)
    rate = "max"

``[scenario]`` keys are the fields of :class:`hil.scenario.Scenario`;
``[controller]`` keys are overrides of :class:`firmware.core.config.ControllerConfig`
(checked when the controller is built). Unknown tables or keys are errors.
"""

from __future__ import annotations

from typing import Any

from hil.scenario import Scenario, get_scenario
from protocol.configtools import ConfigError, check_seconds, load_toml

KNOWN_TABLES = ("scenario", "controller", "node", "emulator", "faults", "bus", "fuzz")


def _read(path: str | None) -> dict[str, Any]:
    data: dict[str, Any] = load_toml(path) if path else {}
    for key, value in data.items():
        if key not in KNOWN_TABLES:
            raise ConfigError(f"{path}: {key}: unknown table; known: {', '.join(KNOWN_TABLES)}")
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: {key}: expected a table, got {value!r}")
    return data


def load_table(path: str | None, table: str) -> dict[str, Any]:
    """The raw ``[table]`` of the file (empty if absent or no file); checked by the caller."""
    if table not in KNOWN_TABLES:  # pragma: no cover - programming error
        raise ValueError(table)
    return dict(_read(path).get(table, {}))


def load_run_config(
    path: str | None,
    scenario: str = "paper",
    seconds: float | None = None,
    period: float | None = None,
) -> tuple[Scenario, dict[str, Any]]:
    """(scenario with the file's overrides, controller overrides) from ``path``;
    ``seconds`` and ``period`` (T) from the command line win over the file."""
    data = _read(path)
    sc_over = dict(data.get("scenario", {}))
    name = sc_over.pop("name", scenario)
    if period is not None:
        sc_over["T"] = period
    if seconds is not None:  # the command line's, named as such if out of range
        rest = {k: v for k, v in sc_over.items() if k != "seconds"}
        check_seconds(seconds, get_scenario(name, **rest).T, "--seconds")
        sc_over["seconds"] = seconds
    sc = get_scenario(name, **sc_over)
    ctrl = dict(data.get("controller", {}))
    if "mode" in ctrl:
        raise ConfigError(f"{path}: controller.mode: set the mode with --mode, not in the file")
    return sc, ctrl


def check_run_config(
    path: str | None,
    scenario: str,
    mode: str,
    seed: int,
    torque_limit: float | None,
    hardware: object = None,
    period: float | None = None,
) -> float | None:
    """What the two nodes will read from the config file, checked before they start:
    ``[scenario]``, ``[controller]`` (with the mode and limit asked for, against the
    ``hardware`` profile), ``[node]`` (its timeouts at the period), ``[emulator]``.
    ``[faults]`` belongs to the fault injection and is checked by the commands that
    inject faults (``hil.faults.nodebus.check_faults_table``, then the spec's grammar).
    Otherwise a typo there would surface as a failed run. Returns the firmware's torque
    saturation [N·m] (None: none)."""
    from firmware.nodeconfig import NodeConfig, check_period_timeouts
    from hil.nodeargs import check_table, firmware_torque_limit
    from hil.scenario import controller_config, with_fields
    from plant_emulator.config import EmulatorNodeConfig

    sc, over = load_run_config(path, scenario)
    if period is not None:
        sc = with_fields(sc, T=period)
    asked = torque_limit if torque_limit is not None else over.get("torque_limit")
    over["torque_limit"] = firmware_torque_limit(hardware, asked)
    controller_config(sc, mode, seed, **over)  # type: ignore[arg-type]
    ncfg = check_table(NodeConfig, load_table(path, "node"), "node")
    check_period_timeouts(ncfg, sc.T)
    check_table(EmulatorNodeConfig, load_table(path, "emulator"), "emulator")
    limit: float | None = over["torque_limit"]
    return limit
