"""``dualcan fuzz``: a hostile node on any bus (floods, malformed and forged frames).

Sends seeded hostile frames (:mod:`hil.faults.fuzzframes` lists the kinds) on the bus the usual
options name, at ``--rate`` frames/s or as fast as the bus takes them (``max``, the
default), until ``--count`` frames, ``--seconds`` or SIGINT/SIGTERM. On exit it
prints what it sent, per kind, as one line on stderr (``--json``: one JSON object on
stdout; ``--summary PATH``: the same JSON to a file). Exit 0, or 1 if the bus failed
for good. Example, against nodes on a running ``dualcan bus`` (the default relay bus;
a ``dualcan run``'s own bus is named on the first line of its ``bus.out``)::

    dualcan fuzz --kinds absorb --rate max --seconds 10

Config file: a ``[fuzz]`` table (keys of :class:`hil.faults.fuzzconfig.FuzzConfig`: kinds, rate,
seconds, count, seed, right_node, left_node) and ``[faults] spec`` for the fuzzer's
own bus; the other tables of a run configuration are allowed (``[scenario]`` is checked,
so that a shared file with a typo fails here too) and otherwise ignored.
"""

from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path
from typing import Any

from hil.cliargs import (
    add_bus_arguments,
    add_config_argument,
    add_seconds_argument,
    add_seed_argument,
    add_summary_argument,
)
from hil.nodeargs import install_stop_handlers
from protocol import strictjson

PROG = "dualcan fuzz"


def _rate(text: str) -> float | str:
    from hil.faults.fuzzconfig import parse_rate
    from protocol.configtools import ConfigError

    try:
        value = parse_rate(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("rate: ")) from None
    return "max" if value is None else value


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    add_config_argument(p, "TOML: [fuzz] and [faults] for this bus (docs/config.md; default: none)")
    p.add_argument(
        "--kinds",
        help="comma-separated kinds or groups (default: all): random, badlen, flood, encoder, "
        "torque, heartbeat, state, estop, foreign, rtr, project; groups all, nan, absorb, disrupt",
    )
    p.add_argument(
        "--rate", type=_rate, help="frames per second, or 'max' (default) as fast as possible"
    )
    add_seconds_argument(p, "stop after this long [s] (default: on a signal)", type=_positive)
    p.add_argument("--count", type=_count, help="stop after this many frames (default: no count)")
    add_seed_argument(p, "seed of the frame sequence (default: 0)", default=None)
    p.add_argument("--right-node", type=int, help="node ID of the right axis (default: 0)")
    p.add_argument("--left-node", type=int, help="node ID of the left axis (default: 1)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    add_summary_argument(p, "write the report as JSON here on exit (default: none)")


def run(args: argparse.Namespace) -> int:
    from hil.faults.fuzzconfig import fuzz_config, parse_rate
    from hil.faults.fuzzframes import FrameFuzzer
    from hil.faults.fuzzrun import run_fuzzer
    from hil.faults.nodebus import node_faults, with_faults
    from hil.nodeargs import open_node_bus

    changes: dict[str, Any] = {}
    for name in ("kinds", "seconds", "count", "seed", "right_node", "left_node"):
        value = getattr(args, name)
        if value is not None:
            changes[name] = value
    if args.rate is not None:
        changes["rate"] = args.rate
    cfg, faults = fuzz_config(args.config, changes)
    fuzzer = FrameFuzzer(cfg.kinds, cfg.seed, cfg.right_node, cfg.left_node)
    rate = parse_rate(cfg.rate)
    spec = node_faults(args, faults)
    bus = with_faults(open_node_bus(args), spec)
    stop = threading.Event()
    why: list[str] = []

    def on_stop(reason: str) -> None:
        why.append(reason)
        stop.set()

    install_stop_handlers(on_stop)
    print(
        f"{PROG}: on {bus.channel_info}: kinds {','.join(fuzzer.kinds)}, "
        f"rate {'max' if rate is None else f'{rate:g}/s'}, seed {cfg.seed}",
        file=sys.stderr,
        flush=True,
    )
    try:
        report = run_fuzzer(bus, fuzzer, rate, cfg.seconds, cfg.count, stop)
    finally:
        bus.shutdown()
    if why and report.reason == "stop requested":
        report.reason = why[0]
    doc = report.to_dict()
    if args.summary:
        Path(args.summary).write_text(strictjson.dumps(doc) + "\n")
    if args.json:
        print(strictjson.dumps(doc, indent=None), flush=True)
    print(f"{PROG}: {report.line()}", file=sys.stderr, flush=True)
    return 0 if report.ok else 1
