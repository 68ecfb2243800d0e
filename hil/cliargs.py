"""The command-line options more than one subcommand takes, each defined once.

Its own room because the subcommand modules (``hil.cli.<name>``) may not import each
other: an option two of them take is defined here, its name, type, choices and default
in one place; where the commands' help texts differ (what ``--seed`` seeds, what
``--config`` reads), the command passes its own sentence. The checks and the types of
the values (durations, periods) stay in :mod:`hil.nodeargs`.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

#: an ``argparse`` parser or one of its argument groups
Options = argparse._ActionsContainer

#: ``--gc``: the loop's garbage-collector policies (``[node] gc_policy``)
GC_POLICIES = ("freeze", "disable", "off")
#: ``--clock``: a step per exchange as fast as possible, or deadlines on the wall clock
CLOCKS = ("lockstep", "realtime")


def add_mode_argument(
    p: Options, default: str | None = "dual", help: str = "controller mode"
) -> None:
    """``--mode``: the controller mode (firmware.core.config.MODES)."""
    from firmware.core.config import MODES

    p.add_argument("--mode", choices=MODES, default=default, help=help)


def add_seed_argument(p: Options, help: str, default: int | None = 0) -> None:
    """``--seed N``: what it seeds is the command's to say."""
    p.add_argument("--seed", type=int, default=default, help=help)


def add_scenario_argument(
    p: Options,
    default: str | None = "paper",
    help: str = "named scenario, see docs/reproduction.md",
) -> None:
    """``--scenario NAME``: one of the named scenarios (hil/scenario.py)."""
    from hil.scenario import SCENARIOS

    p.add_argument("--scenario", choices=sorted(SCENARIOS), default=default, help=help)


def add_seconds_argument(
    p: Options, help: str, type: Callable[[str], float] = float, default: float | None = None
) -> None:
    """``--seconds S``: how long the command runs (its own bounds, where it has them)."""
    p.add_argument("--seconds", type=type, default=default, help=help)


def add_period_argument(p: Options, help: str, default: str | None = None) -> None:
    """``--period T``: the sampling interval, 1 ms..1 s (:func:`hil.nodeargs.period`)."""
    from hil.nodeargs import period

    p.add_argument("--period", type=period, default=default, help=help)


def add_clock_argument(p: Options, help: str, default: str | None = "lockstep") -> None:
    """``--clock lockstep|realtime`` (lockstep by default)."""
    p.add_argument("--clock", choices=CLOCKS, default=default, help=help)


#: ``--config`` of the commands that run the closed loop in one process (sim, montecarlo)
SCENARIO_CONTROLLER_CONFIG_HELP = (
    "TOML with [scenario] and [controller] tables (docs/config.md; default: none)"
)


def add_config_argument(p: Options, help: str) -> None:
    """``--config FILE``: the TOML tables the command reads (docs/config.md)."""
    p.add_argument("--config", metavar="FILE", help=help)


def add_out_argument(p: Options, help: str) -> None:
    """``--out DIR``: the output folder (checked by :func:`hil.outdir.prepare_out`)."""
    p.add_argument("--out", metavar="DIR", help=help)


def add_force_argument(p: Options) -> None:
    """``--force``: an ``--out`` folder that holds a run may be reused."""
    p.add_argument(
        "--force", action="store_true", help="reuse an --out folder that holds a run (its files go)"
    )


def add_dry_run_bus_arguments(p: Options) -> None:
    """``--interface``/``--channel`` of a dry run: the bus its node processes join."""
    p.add_argument(
        "--interface",
        "-i",
        help="python-can interface (default: embedded bus); one that lives inside one "
        "process (virtual) is refused: the nodes are processes",
    )
    p.add_argument(
        "--channel",
        "-c",
        help="channel, e.g. vcan0 (with --interface socketcan; default: the embedded bus's)",
    )


def add_bitrate_argument(p: Options) -> None:
    """``--bitrate RATE``: the embedded relay bus's modelled CAN wire (hil/bitrate.py)."""
    from hil.bitrate import bitrate
    from protocol.busload import BITRATES

    p.add_argument(
        "--bitrate",
        type=bitrate,
        metavar="RATE",
        help=f"give the embedded relay bus a CAN 2.0 wire at RATE ({', '.join(BITRATES)}): "
        "frames go one at a time, lowest identifier first, each for its stuffed length, "
        "and reach their readers at their last bit (docs/timing.md, \"The wire's own "
        'timing"; default: none, every frame forwarded at once)',
    )


def add_direct_argument(p: Options) -> None:
    """``--no-direct``: every frame of the embedded relay bus through the relay process."""
    p.add_argument(
        "--no-direct",
        action="store_true",
        help="the embedded relay bus without direct delivery: every frame goes through the "
        'relay process, one more hop and wake-up per frame (docs/protocol.md, "Direct '
        'delivery"; default: clients send to each other, the relay logs; with --bitrate '
        "every frame crosses the wire either way)",
    )


def add_faults_argument(p: Options, help: str) -> None:
    """``--faults SPEC``: faults on a node's bus (hil.faults.spec, docs/faults.md)."""
    p.add_argument("--faults", metavar="SPEC", help=help)


def add_torque_limit_argument(p: Options, metavar: str | None = None) -> None:
    """``--torque-limit``: the firmware's saturation (hil.nodeargs.firmware_torque_limit)."""
    p.add_argument(
        "--torque-limit",
        type=float,
        metavar=metavar,
        help="saturate each wheel torque at ± this [N·m], at most the drives' "
        "(default: the hardware profile's)",
    )


def add_watchdog_argument(p: Options, help: str) -> None:
    """``--watchdog``: the axes' torque watchdog (protocol.hardware.check_timeout)."""
    from hil.nodeargs import duration

    p.add_argument("--watchdog", type=duration, help=help)


def add_spin_margin_argument(p: Options, type: Callable[[str], float], help: str) -> None:
    """``--spin-margin``: the loop's busy-wait before each deadline (``[node] spin_margin``)."""
    p.add_argument("--spin-margin", type=type, help=help)


def add_gc_argument(p: Options, help: str) -> None:
    """``--gc``: the loop's GC policy (``[node] gc_policy``)."""
    p.add_argument("--gc", choices=GC_POLICIES, help=help)


def add_affinity_argument(p: Options, help: str, type: Callable[[str], Any] = str) -> None:
    """``--affinity CPUS``: pin the loop (refused pins are reported, not fatal)."""
    p.add_argument("--affinity", type=type, help=help)


def add_fifo_argument(p: Options, help: str, type: Callable[[str], int] = int) -> None:
    """``--fifo PRIO``: SCHED_FIFO priority, if permitted."""
    p.add_argument("--fifo", type=type, metavar="PRIO", help=help)


#: ``--status-file`` of a node process
NODE_STATUS_HELP = "JSON status for healthchecks, >= 1 Hz (default: none)"


def add_status_file_argument(p: Options, help: str = NODE_STATUS_HELP) -> None:
    """``--status-file PATH``: JSON status for healthchecks (protocol.status)."""
    p.add_argument("--status-file", metavar="PATH", help=help)


def add_summary_argument(
    p: Options, help: str = "write a JSON summary here on exit (default: none)"
) -> None:
    """``--summary PATH``: a node's JSON summary, written on exit."""
    p.add_argument("--summary", metavar="PATH", help=help)


def add_timing_out_argument(p: Options, help: str) -> None:
    """``--timing-out PATH``: a node's timing records, .npz."""
    p.add_argument("--timing-out", metavar="PATH", help=help)


def add_no_progress_argument(p: Options, help: str = "no progress bar") -> None:
    """``--no-progress``: no progress bar on stderr."""
    p.add_argument("--no-progress", action="store_true", help=help)


def number_of_seconds(text: str) -> float:
    """A number of seconds, the first half of an argparse type (its bounds the command's)."""
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None


def add_feedback_argument(p: Options) -> None:
    """``--feedback rtr|cyclic|auto``: the realtime loop's feedback source (``[node]
    feedback``)."""
    p.add_argument(
        "--feedback",
        choices=("rtr", "cyclic", "auto"),  # firmware.sampling.FEEDBACK_SOURCES
        help="realtime feedback source: rtr (an RTR for both estimates at each deadline), "
        "cyclic (the newest of the drives' cyclic estimates, no request, no round trip; "
        "the deadlines put just after the drives' broadcasts when T is a whole multiple "
        "of encoder_rate_ms) or auto (cyclic if the deadlines lock to the stream, else "
        "rtr); default: [node] feedback, unset: auto at T < 5 ms, rtr from 5 ms on "
        '(docs/timing.md, "Feedback source", has them measured)',
    )


def add_live_argument(p: argparse.ArgumentParser) -> None:
    """``--live [PORT]``: the Foxglove WebSocket view of a run (hil/recording/live.py)."""
    p.add_argument(
        "--live",
        type=int,
        nargs="?",
        const=0,
        metavar="PORT",
        help="serve a live Foxglove WebSocket view on 127.0.0.1:PORT (PORT default: any free "
        "port; needs the viz extra; docs/visualising.md; default: off)",
    )


def add_bus_arguments(p: argparse.ArgumentParser, filters: bool = False) -> None:
    g = p.add_argument_group(
        "bus",
        "Which CAN bus. Nothing given: python-can's own config/env (CAN_INTERFACE, ...), "
        "else the embedded default: the relay bus on its default socket, started by "
        "'dualcan bus' ($DUALCAN_BUS: another socket path, or a ws:// URL).",
    )
    g.add_argument(
        "--interface",
        "-i",
        help="python-can interface: dualcan (the relay), remote, socketcan, virtual, ... "
        "(default: as above)",
    )
    g.add_argument(
        "--channel",
        "-c",
        help="channel: a socket path for dualcan, ws://HOST:PORT/ for remote, vcan0 for "
        "socketcan (default: as above)",
    )
    g.add_argument(
        "--bus-config",
        metavar="FILE",
        help="python-can config file, can.ini style (default: python-can's search)",
    )
    if filters:
        g.add_argument(
            "--no-filters",
            action="store_true",
            help="receive every frame on the bus (default: acceptance filters for the ids "
            "the node consumes, as a CAN controller's hardware filters)",
        )
    add_faults_argument(
        g,
        "inject faults on this node's bus, e.g. drop=0.05,delay=2ms,dir=recv,seed=1 "
        "(see docs/faults.md; default: none, or the config's [faults])",
    )


def add_hardware_argument(p: argparse.ArgumentParser, drive_facing: bool) -> None:
    """``--hardware FILE|default|none``: the drives' hardware profile (docs/hardware.md)."""
    if drive_facing:
        text = (
            "the drives' hardware profile: a TOML FILE, 'default' (packaged: an ODrive with "
            "a D5065 behind a 10:1 gearbox, protocol/hardware.toml, the default) or 'hub' "
            "(packaged: direct-drive hub motors, protocol/hardware-hub.toml); 'none': no "
            "drive limits and wheel units on the wire, lockstep dry runs only"
        )
    else:
        text = (
            "apply a hardware profile's drives (limits, gearbox, motor-shaft units): FILE, "
            "'default' (10:1 geared) or 'hub' (direct drive) (default: none, as in the "
            "paper's simulation)"
        )
    p.add_argument("--hardware", metavar="FILE|default|hub|none", help=text)
