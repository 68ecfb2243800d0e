"""``dualcan emulator``: the plant-emulator node (two ODrive-like axes + the robot)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hil.cliargs import (
    add_bus_arguments,
    add_clock_argument,
    add_config_argument,
    add_fifo_argument,
    add_hardware_argument,
    add_period_argument,
    add_scenario_argument,
    add_seconds_argument,
    add_seed_argument,
    add_status_file_argument,
    add_summary_argument,
    add_timing_out_argument,
    add_watchdog_argument,
)
from hil.nodeargs import duration, install_stop_handlers, save_npz
from protocol import strictjson


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p, filters=True)
    add_config_argument(p, "TOML: [scenario], [emulator], [faults] (docs/config.md; default: none)")
    add_clock_argument(p, "lockstep: one step per torque pair; realtime: the wall clock")
    add_scenario_argument(p)
    add_seed_argument(p, "trial seed (robot and noise)")
    add_period_argument(p, "sampling interval T (default: scenario's, 50ms)")
    add_seconds_argument(
        p, "stop after this much simulated time [s] (default: when the controller ends)"
    )
    add_watchdog_argument(
        p, "axis torque watchdog, at most 1s (default: the hardware profile's, 0.5s)"
    )
    add_hardware_argument(p, drive_facing=True)
    p.add_argument(
        "--encoder-period",
        type=duration,
        help="cyclic Get_Encoder_Estimates period, every axis state, as [emulator] "
        "encoder_rate_ms (default: 10ms, ODrive's encoder_rate_ms; at most 1s; lockstep "
        "sends the step's pair each step whatever the period)",
    )
    p.add_argument(
        "--idle-exit", type=duration, help="exit if no frame for this long (default: 30s)"
    )
    add_fifo_argument(
        p,
        "realtime: run the twin's loop SCHED_FIFO at PRIO if permitted, as [emulator] "
        "sched_fifo_priority (default: the config's; unset: not asked for)",
    )
    add_status_file_argument(p)
    add_summary_argument(p)
    p.add_argument(
        "--truth-out",
        metavar="PATH",
        help="write the float64 true pose per step, .npz (default: none)",
    )
    add_timing_out_argument(
        p,
        "write per-estimate send records (.npz) for the e2e latency of dualcan jitter "
        "(default: none)",
    )
    p.add_argument("--timing-seconds", type=float, default=120.0, help=argparse.SUPPRESS)


def run(args: argparse.Namespace) -> int:
    from hil.faults.nodebus import node_faults, with_faults
    from hil.nodeargs import drive_limits_line, open_node_bus
    from hil.nodeconfigs import emulator_configs
    from hil.runconfig import load_table
    from hil.scenario import plant_config
    from plant_emulator.node import EmulatorNode
    from plant_emulator.physics.plant import Plant
    from protocol.status import StatusWriter

    sc, ncfg, hw = emulator_configs(args)
    faults = load_table(args.config, "faults").get("spec")
    from hil.outdir import check_status_file

    check_status_file(args.status_file, "emulator")

    from plant_emulator.cansimple import odrive_filters

    spec = node_faults(args, faults)
    from protocol.framekinds import FrameClassifier, acceptance_filters
    from protocol.onemaster import emulator_own_ids

    # ODrive's own subscription: every command id of both nodes (mask 0x7E0); and the
    # emulator's own transmit ids, whose frames from another sender are a fault
    own = emulator_own_ids(FrameClassifier(ncfg.right_node, ncfg.left_node))
    filters = odrive_filters(ncfg.right_node, ncfg.left_node) + acceptance_filters(list(own))
    bus = open_node_bus(args, filters=filters)
    bus = with_faults(bus, spec)
    plant = Plant(plant_config(sc, args.seed))
    node = EmulatorNode(bus, plant, ncfg, StatusWriter(args.status_file, "emulator"), hardware=hw)
    node.log(f"dualcan emulator: {drive_limits_line(hw)}; watchdog {node.watchdog_timeout:g} s")
    install_stop_handlers(node.stop)
    try:
        code = node.run()
    finally:
        if args.truth_out:
            save_npz(args.truth_out, {"T": sc.T, **node.truth_arrays()})
        if args.timing_out:
            save_npz(args.timing_out, node.estimate_arrays())
        if args.summary:
            Path(args.summary).write_text(strictjson.dumps(node.summary()) + "\n")
        bus.shutdown()
    return code
