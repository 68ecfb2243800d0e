"""Options shared by the node subcommands: the bus, durations, faults, signals."""

from __future__ import annotations

import argparse
import re
import signal
from collections.abc import Callable
from typing import Any

import can

from protocol.bus import open_bus
from protocol.configtools import ConfigError

_DURATION = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(us|µs|ms|s)?\s*$")
_UNIT = {"us": 1e-6, "µs": 1e-6, "ms": 1e-3, "s": 1.0, None: 1.0}


def duration(text: str) -> float:
    """'50ms', '2s', '250us' or a bare number of seconds → seconds (argparse type)."""
    m = _DURATION.match(text)
    if not m:
        raise argparse.ArgumentTypeError(f"not a duration: {text!r} (e.g. 50ms, 0.05, 2s)")
    value = float(m.group(1)) * _UNIT[m.group(2)]
    if not value > 0:
        raise argparse.ArgumentTypeError(f"duration must be > 0, got {text!r}")
    return value


def period(text: str) -> float:
    """A control period: a duration between 1 ms and 1 s."""
    value = duration(text)
    if not 1e-3 - 1e-12 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"period must be between 1ms and 1s, got {text!r}")
    return value


def add_bus_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "bus",
        "Which CAN bus. Nothing given: python-can's own config/env (CAN_INTERFACE, ...), "
        "else the embedded default (ws://127.0.0.1:54701/, started by 'dualcan bus').",
    )
    g.add_argument(
        "--interface", "-i", help="python-can interface: remote, socketcan, virtual, ..."
    )
    g.add_argument(
        "--channel", "-c", help="channel: ws://HOST:PORT/ for remote, vcan0 for socketcan"
    )
    g.add_argument("--bus-config", metavar="FILE", help="python-can config file (can.ini style)")
    g.add_argument(
        "--faults",
        metavar="SPEC",
        help="inject faults on this node's bus, e.g. drop=0.05,delay=2ms,dir=recv,seed=1 "
        "(see docs/faults.md)",
    )


def open_node_bus(args: argparse.Namespace, faults: str | None = None) -> can.BusABC:
    """Open the bus the options name, wrapped in fault injection if asked for."""
    bus = open_bus(args.interface, args.channel, args.bus_config)
    spec = args.faults if args.faults is not None else faults
    if spec:
        from hil.faults import FaultyBus, parse_faults

        parsed = parse_faults(spec)
        if not parsed.is_clean():
            return FaultyBus(bus, parsed)
    return bus


def install_stop_handlers(stop: Callable[[str], Any]) -> None:
    """SIGTERM and SIGINT ask ``stop(reason)``: a clean stop, reasons recorded."""

    def handler(signum: int, _frame: object) -> None:
        stop(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def check_table(cls: type, data: dict[str, Any], where: str) -> Any:
    from protocol.configtools import from_mapping

    if not isinstance(data, dict):  # pragma: no cover - load_table checked it
        raise ConfigError(f"{where}: expected a table")
    return from_mapping(cls, data, where)
