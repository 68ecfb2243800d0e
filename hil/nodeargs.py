"""What the node subcommands share besides their options (those are :mod:`hil.cliargs`):
the values' types (durations, periods), the bus's checks and opening, signals, tables."""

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


def duration_or_zero(text: str) -> float:
    """A duration that may be 0 (e.g. a spin margin: 0 = pure sleep)."""
    m = _DURATION.match(text)
    if not m:
        raise argparse.ArgumentTypeError(f"not a duration: {text!r} (e.g. 200us, 0)")
    return float(m.group(1)) * _UNIT[m.group(2)]


def period(text: str) -> float:
    """A control period: a duration between 1 ms and 1 s, the bound a config file's
    ``[scenario] T`` meets too (:func:`protocol.configtools.check_period`)."""
    from protocol.configtools import check_period

    value = duration(text)
    try:
        return check_period(value)
    except ConfigError:
        m = _DURATION.match(text)
        if m is not None and m.group(2) is None and value > 1.0:  # 50 meant 50ms?
            raise argparse.ArgumentTypeError(
                f"{text.strip()}: a period needs a unit (50ms) or seconds (0.05)"
            ) from None
        raise argparse.ArgumentTypeError(
            f"period must be between 1ms and 1s, got {text!r}"
        ) from None


def live_port(port: int | None) -> int | None:
    """``--live [PORT]`` checked: a port 0..65535 and the viz extra installed (exit 2)."""
    if port is None:
        return None
    from hil.recording import viz_available

    why = None if 0 <= port <= 65535 else f"expected a port 0..65535, got {port}"
    why = why or viz_available()
    if why is not None:  # named by the command (exit 2, one line)
        raise ConfigError(f"--live: {why}")
    return port


def check_bus_arguments(args: argparse.Namespace) -> None:
    """Fail fast, before anything starts, on a bus the options cannot name."""
    if args.interface == "socketcan" and not args.channel:
        raise ConfigError("--interface socketcan needs --channel (e.g. vcan0)")
    from protocol.bus import IN_PROCESS_ONLY, resolve_bus

    iface = args.interface
    if iface is None and args.channel:  # a bare channel: python-can's config may name one
        iface = resolve_bus(None, args.channel)[0]
    if iface in IN_PROCESS_ONLY:
        raise ConfigError(
            f"--interface {iface}: python-can's {iface} bus only works inside one process, "
            "and the nodes are processes (use the embedded default bus, or socketcan on vcan0)"
        )


def open_node_bus(
    args: argparse.Namespace,
    accept: list[int] | None = None,
    filters: list[dict[str, int | bool]] | None = None,
) -> can.BusABC:
    """Open the bus the options name (fault injection is the caller's:
    :mod:`hil.faults.nodebus`, whose spec is checked before this opens the bus).

    ``accept``: the ids the node consumes, installed as acceptance filters unless
    ``--no-filters`` was given (then the node sees, counts and drops everything);
    ``filters``: python-can ``can_filters`` to install instead (same rule). The bus
    never hands the node its own frames (:func:`protocol.onemaster.node_bus_options`).
    """
    from protocol.onemaster import node_bus_options

    kw: dict[str, Any] = node_bus_options()  # never its own frames back: any is another's
    if (accept is not None or filters is not None) and not getattr(args, "no_filters", False):
        from protocol.framekinds import acceptance_filters

        kw["can_filters"] = filters if filters is not None else acceptance_filters(accept or [])
    return open_bus(args.interface, args.channel, args.bus_config, **kw)


def install_stop_handlers(stop: Callable[[str], Any]) -> None:
    """SIGTERM and SIGINT ask ``stop(reason)``: a clean stop, reasons recorded. A SIGTERM
    after the launcher's death (hil.lifeline) also bounds the stop: the node has
    ``lifeline.NODE_GRACE`` seconds for its safe stop and summary."""
    from hil import lifeline

    def handler(signum: int, _frame: object) -> None:
        if signum == signal.SIGTERM:
            lifeline.bound_if_orphaned(lifeline.NODE_GRACE)
        stop(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def save_npz(path: str, arrays: dict[str, Any], compressed: bool = False) -> None:
    """``numpy.savez`` of named arrays (one place for numpy's awkward ``**kwds`` typing)."""
    import numpy as np

    save = np.savez_compressed if compressed else np.savez
    save(path, **arrays)


def check_table(cls: type, data: dict[str, Any], where: str) -> Any:
    from protocol.configtools import from_mapping

    if not isinstance(data, dict):  # pragma: no cover - load_table checked it
        raise ConfigError(f"{where}: expected a table")
    why = renamed_key(data, where)
    if why is not None:
        raise ConfigError(why)
    return from_mapping(cls, data, where)


def renamed_key(table: dict[str, Any], where: str) -> str | None:
    """A key of the ``[node]`` or ``[emulator]`` table that an older release had under
    another name: the one line that names the new key (None if there is none)."""
    if where == "emulator":
        from plant_emulator.cyclic import RENAMED_KEYS
    elif where == "node":
        from firmware.nodeconfig import RENAMED_KEYS
    else:
        return None
    old = next((k for k in RENAMED_KEYS if k in table), None)
    return None if old is None else f"{where}.{old}: {RENAMED_KEYS[old]}"


def hardware_profile(args: argparse.Namespace, drive_facing: bool) -> Any:
    """The :class:`protocol.hardware.HardwareProfile` the options choose, or None.

    Drive-facing commands have the limits on by default; 'none' is refused with the
    realtime clock (a realtime run is what talks to real drives)."""
    from protocol.hardware import NO_LIMITS, resolve_profile

    choice = getattr(args, "hardware", None)
    if drive_facing and choice == NO_LIMITS and getattr(args, "clock", "realtime") != "lockstep":
        raise ConfigError(
            "--hardware none: the drive limits stay on with --clock realtime "
            "(no limits is for lockstep dry runs against the paper's simulation)"
        )
    return resolve_profile(choice, default_on=drive_facing)


def firmware_torque_limit(profile: Any, asked: Any) -> float | None:
    """The firmware's saturation [N·m]: ``asked`` (--torque-limit or [controller]
    torque_limit) if given, checked not to exceed the drives' limit, else the
    profile's; None only without a profile and without a request."""
    import math

    if asked is None:
        return None if profile is None else float(profile.torque_limit)
    if isinstance(asked, bool) or not isinstance(asked, int | float):
        raise ConfigError(f"torque_limit: expected a number of N·m, got {asked!r}")
    if not (math.isfinite(asked) and asked > 0):
        raise ConfigError(f"torque_limit: expected a positive, finite number, got {asked!r}")
    if profile is not None and asked > profile.torque_limit:
        raise ConfigError(
            f"torque_limit: {asked:g} N·m is above the drives' limit of "
            f"{profile.torque_limit:g} N·m (hardware profile {profile.name!r}; "
            "choose another with --hardware)"
        )
    return float(asked)


def drive_limits_line(profile: Any) -> str:
    """``drive limits: ...`` for outputs (none: the paper's simulation has none)."""
    from protocol.hardware import NO_LIMITS_LINE

    return NO_LIMITS_LINE if profile is None else str(profile.describe())
