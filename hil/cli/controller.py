"""``dualcan controller``: the firmware node (the dual adaptive controller on CAN)."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path
from typing import Any

from firmware.core.config import MODES
from hil.cliargs import (
    add_bus_arguments,
    add_feedback_argument,
    add_hardware_argument,
    add_live_argument,
    add_scenario_argument,
)
from hil.nodeargs import duration_or_zero, install_stop_handlers, period, save_npz
from hil.stall import cycle_stall
from protocol import strictjson


# long because one add_argument per option, in --help order
def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p, filters=True)
    p.add_argument(
        "--config",
        metavar="FILE",
        help="TOML: [scenario], [controller], [node], [faults] (docs/config.md; default: none)",
    )
    p.add_argument("--mode", choices=MODES, default="dual", help="controller mode")
    p.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="lockstep: a step per estimate pair, as fast as possible; realtime: deadlines every T",
    )
    add_scenario_argument(p)
    p.add_argument("--seed", type=int, default=0, help="trial seed (initial weights ŵ0)")
    p.add_argument("--period", type=period, help="sampling interval T, 1ms..1s (default: 50ms)")
    p.add_argument(
        "--seconds", type=float, help="run this long [s], then stop safely (default: forever)"
    )
    p.add_argument(
        "--torque-limit",
        type=float,
        help="saturate each wheel torque at ± this [N·m], at most the drives' "
        "(default: the hardware profile's)",
    )
    add_hardware_argument(p, drive_facing=True)
    add_feedback_argument(p)
    p.add_argument(
        "--stale-periods",
        type=int,
        help="realtime: feedback older than N·T is a fault (default: [node] stale_periods, 5)",
    )
    p.add_argument(
        "--spin-margin",
        type=duration_or_zero,
        help="realtime: busy-wait before each deadline (default: [node] spin_margin, 200us)",
    )
    p.add_argument(
        "--gc",
        choices=("freeze", "disable", "off"),
        help="GC policy in the loop (default: [node] gc_policy, freeze)",
    )
    p.add_argument(
        "--affinity",
        help="realtime: pin to CPUs, e.g. 1 or 0,1, reported if refused (default: not pinned)",
    )
    p.add_argument(
        "--fifo",
        type=int,
        metavar="PRIO",
        help="realtime: SCHED_FIFO priority if permitted (default: not asked for)",
    )
    p.add_argument(
        "--status-file",
        metavar="PATH",
        help="JSON status for healthchecks, >= 1 Hz (default: none)",
    )
    p.add_argument(
        "--summary", metavar="PATH", help="write a JSON summary here on exit (default: none)"
    )
    p.add_argument(
        "--timing-out", metavar="PATH", help="write per-cycle timing records, .npz (default: none)"
    )
    p.add_argument(
        "--steps-out", metavar="PATH", help="write the per-step record, .npz (default: none)"
    )
    add_live_argument(p)
    p.add_argument(
        "--inject-stall", type=cycle_stall, metavar="CYCLE:DURATION", help=argparse.SUPPRESS
    )


def run(args: argparse.Namespace) -> int:
    from firmware.core.controller import Controller
    from firmware.node import FirmwareNode
    from hil.faults.nodebus import node_faults, with_faults
    from hil.nodeargs import drive_limits_line, open_node_bus
    from hil.nodeconfigs import controller_configs
    from hil.runconfig import load_table
    from protocol.status import StatusWriter

    sc, ccfg, ncfg, hw = controller_configs(args)
    step_rows = _step_log_rows(args, sc.T)  # bounded before anything is allocated
    faults = load_table(args.config, "faults").get("spec")
    live_port = _live_checked(args)
    from hil.outdir import check_status_file

    check_status_file(args.status_file, "controller")
    from protocol import framekinds

    spec = node_faults(args, faults)
    from protocol.onemaster import firmware_own_ids

    cls = framekinds.FrameClassifier(ncfg.right_node, ncfg.left_node)
    # what it consumes, and its own transmit ids: another sender of those is a fault
    bus = open_node_bus(args, accept=framekinds.firmware_rx_ids(cls) + list(firmware_own_ids(cls)))
    bus = with_faults(bus, spec)
    node = FirmwareNode(
        bus, Controller(ccfg), ncfg, StatusWriter(args.status_file, "controller"), hardware=hw
    )
    if args.steps_out:
        from firmware.steplog import StepLog

        node.steps = StepLog(step_rows)
    live = _start_live(args, live_port, sc.T)
    node.log(
        f"dualcan controller: {drive_limits_line(hw)}; torque saturation "
        + (f"±{ccfg.torque_limit:g} N·m" if ccfg.torque_limit is not None else "none")
    )
    install_stop_handlers(node.stop)
    try:
        fault = node.run()
    finally:
        _save_outputs(args, node, sc.T)
        bus.shutdown()
        if live is not None:
            live.terminate()
            live.wait(5)
    return int(fault)


def _step_log_rows(args: argparse.Namespace, T: float) -> int:
    """Rows of the ``--steps-out`` log: one per step of the run (600 s without
    ``--seconds``), bounded by :data:`protocol.configtools.MAX_RECORD_ROWS`."""
    from protocol.configtools import check_record_rows

    if not args.steps_out:
        return 0
    return check_record_rows(round((args.seconds or 600.0) / T) + 16, "--seconds/--period")


def _save_outputs(args: argparse.Namespace, node: Any, T: float) -> None:
    """--summary, --timing-out and --steps-out, whatever ended the run."""
    if args.summary:
        Path(args.summary).write_text(strictjson.dumps(node.summary()) + "\n")
    if args.timing_out:
        save_npz(args.timing_out, {"T": T, **node.timing_arrays()})
    if node.steps is not None:
        t0 = node.loop.t0_ns if node.loop is not None else 0
        save_npz(args.steps_out, node.steps.arrays(T, t0))


def _live_checked(args: argparse.Namespace) -> int | None:
    """``--live`` checked before the bus opens: a port, the extra, a shareable bus."""
    if args.live is None:
        return None
    from hil.nodeargs import live_port
    from protocol.configtools import ConfigError

    port = live_port(args.live)
    if not args.interface or not args.channel or args.interface == "virtual":
        raise ConfigError(
            "--live needs a bus another process can open (--interface and --channel, not virtual)"
        )
    return port


def _start_live(
    args: argparse.Namespace, port: int | None, T: float
) -> subprocess.Popen[bytes] | None:
    """``--live``: the live view as its own process on the same bus (never in the loop)."""
    if port is None:
        return None
    from hil.recording.live import start_live

    extra = ["--clock", args.clock, "--scenario", args.scenario, "--period", f"{T}"]
    if args.seconds:
        extra += ["--seconds", f"{args.seconds}"]
    if args.config:
        extra += ["--config", args.config]
    log = Path(args.steps_out or args.summary or "controller").with_suffix(".live.out")
    try:
        p, url = start_live(args.interface, args.channel, port, extra, log)
    except (RuntimeError, OSError) as exc:  # the firmware runs on without it
        print(f"dualcan controller: no live view: {exc}", file=sys.stderr, flush=True)
        return None
    print(f"live view: {url}", file=sys.stderr, flush=True)
    return p
