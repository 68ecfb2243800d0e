"""The node processes' configurations from their command line and the config file:
the firmware node's (scenario, ``ControllerConfig``, ``NodeConfig``, drive profile) and
the emulator node's (scenario, ``EmulatorNodeConfig``, drive profile)."""

from __future__ import annotations

import argparse
from typing import Any

from hil.nodeargs import check_table, firmware_torque_limit, hardware_profile
from hil.runconfig import load_run_config, load_table
from hil.scenario import Scenario, controller_config, with_fields


def controller_configs(args: argparse.Namespace) -> tuple[Scenario, Any, Any, Any]:
    """(scenario, ControllerConfig, NodeConfig, hardware profile) of ``dualcan
    controller``: the file's tables, the command line winning, all checked."""
    from firmware.core.config import ControllerConfig
    from firmware.nodeconfig import NodeConfig, check_period_timeouts
    from protocol.configtools import replace_checked

    sc, ctrl_over = load_run_config(args.config, args.scenario, period=args.period)
    if args.period is not None:
        sc = with_fields(sc, T=args.period)
    hw = hardware_profile(args, drive_facing=True)
    asked = args.torque_limit if args.torque_limit is not None else ctrl_over.get("torque_limit")
    ctrl_over["torque_limit"] = firmware_torque_limit(hw, asked)
    ccfg: ControllerConfig = controller_config(sc, args.mode, args.seed, **ctrl_over)
    ncfg = check_table(NodeConfig, load_table(args.config, "node"), "node")
    ncfg = replace_checked(ncfg, "node", **_node_changes(args, ncfg, sc.T))
    check_period_timeouts(ncfg, sc.T)
    return sc, ccfg, ncfg, hw


def _node_changes(args: argparse.Namespace, ncfg: Any, T: float) -> dict[str, object]:
    """The firmware node's settings the command line changes (``T``: the period)."""
    from protocol.configtools import check_record_rows, check_seconds

    changes: dict[str, object] = {"clock": args.clock}
    if args.seconds is not None:
        changes["seconds"] = check_seconds(args.seconds, T, "--seconds")
    if args.feedback is not None:
        changes["feedback"] = args.feedback
    if args.stale_periods is not None:
        changes["stale_periods"] = args.stale_periods
    if args.spin_margin is not None:
        changes["spin_margin"] = args.spin_margin
    if args.gc is not None:
        changes["gc_policy"] = args.gc
    if args.affinity:
        changes["cpu_affinity"] = [int(c) for c in args.affinity.split(",")]
    if args.fifo is not None:
        changes["sched_fifo_priority"] = args.fifo
    if args.timing_out and not ncfg.record_capacity:
        secs = args.seconds or 600.0
        changes["record_capacity"] = check_record_rows(round(secs / T) + 16, "--seconds/--period")
    return changes


def emulator_configs(args: argparse.Namespace) -> tuple[Scenario, Any, Any]:
    """(scenario, EmulatorNodeConfig, hardware profile) of ``dualcan emulator``: the
    file's tables, the command line winning, all checked."""
    from plant_emulator.config import EmulatorNodeConfig
    from protocol.configtools import check_record_rows, check_seconds, replace_checked

    sc, _ = load_run_config(args.config, args.scenario, period=args.period)
    if args.period is not None:
        sc = with_fields(sc, T=args.period)
    node_over = load_table(args.config, "emulator")
    ncfg = check_table(EmulatorNodeConfig, node_over, "emulator")
    if args.seconds is not None:
        check_seconds(args.seconds, sc.T, "--seconds")
    changes = {
        "clock": args.clock,
        **({"watchdog_timeout": args.watchdog} if args.watchdog else {}),
        **({"encoder_rate_ms": args.encoder_period * 1e3} if args.encoder_period else {}),
        **({"idle_exit": args.idle_exit} if args.idle_exit else {}),
        **({"max_sim_seconds": args.seconds} if args.seconds else {}),
        **({"sched_fifo_priority": args.fifo} if args.fifo is not None else {}),
    }
    if args.timing_out:
        # cyclic estimates of both axes plus the RTR replies at every T, with room
        enc = args.encoder_period or ncfg.encoder_rate_ms / 1e3 or sc.T
        per_s = 2 / enc + 2 / sc.T
        rows = round(args.timing_seconds * per_s * 1.25) + 256
        changes["estimate_capacity"] = check_record_rows(rows, "--timing-seconds")
    hw = hardware_profile(args, drive_facing=True)
    ncfg = replace_checked(ncfg, "emulator", **changes)
    return sc, ncfg, hw
