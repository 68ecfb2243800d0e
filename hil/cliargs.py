"""The command-line options more than one subcommand takes, each defined once.

Its own room because the subcommand modules (``hil.cli.<name>``) may not import each
other: an option two of them take is defined here, its name, type, choices and default
in one place; where the commands' help texts differ (what ``--seed`` seeds, what
``--config`` reads), the command passes its own sentence. The checks and the types of
the values (durations, periods) stay in :mod:`hil.nodeargs`.
"""

from __future__ import annotations

import argparse


def add_scenario_argument(p: argparse.ArgumentParser) -> None:
    """``--scenario NAME``: one of the named scenarios (hil/scenario.py)."""
    from hil.scenario import SCENARIOS

    p.add_argument(
        "--scenario",
        choices=sorted(SCENARIOS),
        default="paper",
        help="named scenario, see docs/reproduction.md",
    )


def add_feedback_argument(p: argparse.ArgumentParser) -> None:
    """``--feedback rtr|cyclic``: the realtime loop's feedback source (``[node] feedback``)."""
    p.add_argument(
        "--feedback",
        choices=("rtr", "cyclic"),
        help="realtime feedback source: rtr (an RTR for both estimates at each deadline) or "
        "cyclic (the newest of the drives' cyclic estimates, no request: no round trip, but "
        "it needs the drives' encoder_rate_ms at most twice the sample window, e.g. 5 at "
        "50ms); default: [node] feedback, rtr, right with any encoder_rate_ms "
        '(docs/timing.md, "Feedback source", has both measured)',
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
    g.add_argument(
        "--faults",
        metavar="SPEC",
        help="inject faults on this node's bus, e.g. drop=0.05,delay=2ms,dir=recv,seed=1 "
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
