"""The node's bus with faults injected when asked: the ``[faults]`` table of a config
file, the spec a node runs with (checked before its bus is opened: a bad spec is a user
error, whatever the bus does), and the wrapping of the opened bus."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, fields

import can

from hil.faults.faultybus import FaultyBus
from hil.faults.spec import FaultSpec, parse_faults
from protocol.configtools import ConfigError

__all__ = ["FaultsTable", "check_faults_table", "node_faults", "with_faults"]


@dataclass(frozen=True)
class FaultsTable:
    """Fault injection on the node's bus; ``--faults`` on the command line wins."""

    #: a fault spec, e.g. "drop=0.05,delay=2ms,dir=recv,seed=1" (grammar: docs/faults.md)
    spec: str | None = None


def check_faults_table(path: str | None) -> str | None:
    """The ``[faults]`` table of a config file, checked: only ``spec``, a string."""
    if not path:
        return None
    from protocol.configtools import load_toml

    table = load_toml(path).get("faults", {})
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: faults: expected a table, got {table!r}")
    unknown = sorted(set(table) - {f.name for f in fields(FaultsTable)})
    if unknown:
        raise ConfigError(f"faults.{unknown[0]}: unknown key; known keys: spec")
    spec = table.get("spec")
    if spec is not None and not isinstance(spec, str):
        raise ConfigError(f'faults.spec: expected a string like "drop=0.05,dir=recv", got {spec!r}')
    return spec


def node_faults(args: argparse.Namespace, faults: str | None = None) -> FaultSpec | None:
    """The fault spec of the node's bus (``--faults``, else the config file's
    ``[faults] spec``, given as ``faults``), checked; None if neither names one.

    Call it before the bus is opened: a bad spec is a user error, whatever the bus does.
    """
    check_faults_table(getattr(args, "config", None))
    spec = args.faults if args.faults is not None else faults
    if spec is None:
        return None
    if not isinstance(spec, str):
        raise ConfigError(f"faults.spec: expected a string, got {spec!r}")
    return parse_faults(spec)


def with_faults(bus: can.BusABC, spec: FaultSpec | None) -> can.BusABC:
    """``bus`` in a :class:`FaultyBus` applying ``spec``; ``bus`` itself for none or a
    clean one."""
    if spec is not None and not spec.is_clean():
        return FaultyBus(bus, spec)
    return bus
