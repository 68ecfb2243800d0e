"""``dualcan controller``: the firmware node (the dual adaptive controller on CAN)."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path
from typing import Any

from hil.cliargs import (
    add_affinity_argument,
    add_bus_arguments,
    add_clock_argument,
    add_config_argument,
    add_feedback_argument,
    add_fifo_argument,
    add_gc_argument,
    add_hardware_argument,
    add_live_argument,
    add_mode_argument,
    add_period_argument,
    add_scenario_argument,
    add_seconds_argument,
    add_seed_argument,
    add_spin_margin_argument,
    add_status_file_argument,
    add_summary_argument,
    add_timing_out_argument,
    add_torque_limit_argument,
)
from hil.nodeargs import duration_or_zero, install_stop_handlers, save_npz
from hil.stall import cycle_stall
from protocol import strictjson


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p, filters=True)
    add_config_argument(
        p, "TOML: [scenario], [controller], [node], [faults] (docs/config.md; default: none)"
    )
    add_mode_argument(p)
    add_clock_argument(
        p, "lockstep: a step per estimate pair, as fast as possible; realtime: deadlines every T"
    )
    add_scenario_argument(p)
    add_seed_argument(p, "trial seed (initial weights ŵ0)")
    add_period_argument(p, "sampling interval T, 1ms..1s (default: 50ms)")
    add_seconds_argument(p, "run this long [s], then stop safely (default: forever)")
    add_torque_limit_argument(p)
    add_hardware_argument(p, drive_facing=True)
    add_feedback_argument(p)
    p.add_argument(
        "--stale-periods",
        type=int,
        help="realtime: feedback older than N·T is a fault (default: [node] stale_periods, 5)",
    )
    add_spin_margin_argument(
        p,
        duration_or_zero,
        "realtime: busy-wait before each deadline (default: [node] spin_margin, 200us)",
    )
    add_gc_argument(p, "GC policy in the loop (default: [node] gc_policy, freeze)")
    add_affinity_argument(
        p, "realtime: pin to CPUs, e.g. 1 or 0,1, reported if refused (default: not pinned)"
    )
    add_fifo_argument(p, "realtime: SCHED_FIFO priority if permitted (default: not asked for)")
    add_status_file_argument(p)
    add_summary_argument(p)
    add_timing_out_argument(p, "write per-cycle timing records, .npz (default: none)")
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
    if args.inject_stall:  # the timing machinery's test hook, wrapped around the core
        from hil.stall import stalled_instant

        node.core_instant = stalled_instant(node.core_instant, *args.inject_stall)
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
        summary = node.summary()
        if args.inject_stall:  # what hil.timing.loop reads of the test hook
            at, secs = args.inject_stall
            summary["inject_stall"] = {"inject_stall_at": at, "inject_stall_s": secs}
        Path(args.summary).write_text(strictjson.dumps(summary) + "\n")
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
