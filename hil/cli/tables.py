"""Every table of a config file is checked by every command that is given it.

A command reads the tables it uses and checks their values; a file shared between
commands (``dualcan bus -c run.toml``, ``dualcan sim -c run.toml``) also holds tables
the command does not read, and a typo there must not pass silently because this command
happened not to need the table. So before any command runs, each table's keys are held
against the keys its schema knows (the dataclass its reader builds), with the one line
that names a renamed key; values are checked by the command that reads the table.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from protocol.configtools import ConfigError


def _schemas() -> dict[str, tuple[set[str], str]]:
    """table -> (the keys it knows, where they are documented)."""
    from firmware.core.config import ControllerConfig
    from firmware.nodeconfig import NodeConfig
    from hil.busnode import BusFileConfig
    from hil.faults.fuzzconfig import FuzzConfig
    from hil.faults.nodebus import FaultsTable
    from hil.scenario import Scenario
    from plant_emulator.config import EmulatorNodeConfig

    def keys(cls: type) -> set[str]:
        return {f.name for f in dataclasses.fields(cls) if f.init}

    return {
        "scenario": (keys(Scenario) | {"name"}, "hil.scenario.Scenario"),
        "controller": (keys(ControllerConfig), "firmware.core.config.ControllerConfig"),
        "node": (keys(NodeConfig), "firmware.nodeconfig.NodeConfig"),
        "emulator": (keys(EmulatorNodeConfig), "plant_emulator.config.EmulatorNodeConfig"),
        "faults": (keys(FaultsTable), "hil.faults.nodebus"),
        "bus": (keys(BusFileConfig), "hil.busnode.BusFileConfig"),
        "fuzz": (keys(FuzzConfig), "hil.faults.fuzzconfig.FuzzConfig"),
    }


def check_every_table(path: str | None) -> None:
    """Refuse (ConfigError, one line) a file with an unknown table, or a table with a
    key its schema does not know; a key an older release had under another name is
    named with its new one (docs/config.md)."""
    if not path:
        return
    from hil.nodeargs import renamed_key
    from hil.runconfig import KNOWN_TABLES, load_table

    schemas = _schemas()
    for name in KNOWN_TABLES:
        table: dict[str, Any] = load_table(path, name)  # unknown tables refused here
        why = renamed_key(table, name)
        if why is not None:
            raise ConfigError(why)
        known, _ = schemas[name]
        unknown = sorted(set(table) - known)
        if unknown:
            raise ConfigError(
                f"{path}: {name}.{unknown[0]}: unknown key; known keys: {', '.join(sorted(known))}"
            )
