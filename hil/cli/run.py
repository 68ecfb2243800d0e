"""``dualcan run``: the HIL dry run (bus + emulator + controller processes)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.cliargs import (
    add_bitrate_argument,
    add_clock_argument,
    add_config_argument,
    add_direct_argument,
    add_dry_run_bus_arguments,
    add_faults_argument,
    add_feedback_argument,
    add_force_argument,
    add_hardware_argument,
    add_live_argument,
    add_mode_argument,
    add_no_progress_argument,
    add_out_argument,
    add_period_argument,
    add_scenario_argument,
    add_seconds_argument,
    add_seed_argument,
    add_status_file_argument,
    add_torque_limit_argument,
    add_watchdog_argument,
)

if TYPE_CHECKING:
    from hil.launcher.options import RunOptions


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_mode_argument(p)
    add_seconds_argument(p, "run length [s] (default: the scenario's, 180)")
    add_seed_argument(p, "trial seed: robot, noise, ŵ0")
    add_scenario_argument(p)
    add_clock_argument(p, "lockstep: deterministic, as fast as possible; realtime: wall clock")
    add_period_argument(p, "sampling interval T, 1ms..1s (default: the scenario's, 50ms)")
    add_dry_run_bus_arguments(p)
    add_bitrate_argument(p)
    add_direct_argument(p)
    add_out_argument(p, "output folder (default: runs/<time>-...)")
    add_force_argument(p)
    add_faults_argument(
        p,
        "faults on the controller's bus, e.g. drop=0.05,delay=2ms,dir=recv "
        "(grammar: docs/faults.md; default: none, or the config's [faults])",
    )
    p.add_argument(
        "--emulator-faults",
        metavar="SPEC",
        help="faults on the emulator's bus, same grammar, e.g. drop=0.01,dir=send (default: none)",
    )
    add_torque_limit_argument(p)
    add_watchdog_argument(
        p, "the axes' torque watchdog, at most 1s (default: the hardware profile's, 0.5s)"
    )
    add_hardware_argument(p, drive_facing=True)
    add_feedback_argument(p)
    from hil.stall import stall_arguments

    stall_arguments(p)
    p.add_argument("--inject-kill", type=_kill, metavar="NODE:CYCLE", help=argparse.SUPPRESS)
    add_config_argument(p, "TOML run configuration (docs/config.md; default: none)")
    add_no_progress_argument(p)
    add_status_file_argument(p, "JSON status of the run (>= 1 Hz; default: none)")
    p.add_argument(
        "--no-mcap", action="store_true", help="no per-step record and no run.mcap recording"
    )
    add_live_argument(p)


def _saturation_line(s: dict[str, object]) -> str:
    """``saturation: ±12 N·m, 3/2 steps (right/left), law peak 33.1 N·m``."""
    sat = s.get("saturation")
    if not isinstance(sat, dict) or sat.get("torque_limit") is None:
        return "saturation: none (no torque limit)"
    steps = sat.get("saturated_steps") or [0, 0]
    return (
        f"saturation: ±{sat['torque_limit']:g} N·m, {steps[0]}/{steps[1]} steps "
        f"(right/left), law peak {sat.get('max_abs_law_torque') or 0.0:.2f} N·m; "
        f"drives clamped {sat.get('clamped_commands')} commands, velocity limiter "
        f"{sat.get('vel_limited_steps')} internal steps"
    )


def _kill(text: str) -> tuple[str, int]:
    name, _, cycle = text.partition(":")
    try:
        if name in ("controller", "emulator"):
            return name, int(cycle)
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"expected controller:CYCLE or emulator:CYCLE, got {text!r}")


def run(args: argparse.Namespace) -> int:
    from hil.faults.nodebus import check_faults_table
    from hil.faults.spec import parse_faults
    from hil.launcher import run_hil
    from hil.launcher.options import default_out
    from hil.nodeargs import drive_limits_line, hardware_profile
    from hil.outdir import check_status_file, prepare_out
    from hil.runconfig import check_run_config, load_run_config
    from protocol.configtools import check_record_rows
    from protocol.hardware import check_timeout

    sc, _ = load_run_config(args.config, args.scenario, args.seconds, args.period)
    check_record_rows(sc.steps + 16, "--seconds/--period")  # the controller's step log
    # fail fast: a bad file or flag is one line, here, not a failed run
    hw = hardware_profile(args, drive_facing=True)
    limit = check_run_config(
        args.config, args.scenario, args.mode, args.seed, args.torque_limit, hw, args.period
    )
    parse_faults(check_faults_table(args.config))
    if args.watchdog is not None:
        check_timeout("watchdog_timeout", args.watchdog)
    for spec in (args.faults, args.emulator_faults):
        if spec:
            parse_faults(spec)
    from hil.nodeargs import check_bus_arguments

    check_bus_arguments(args)
    from hil.bitrate import check_bitrate_bus, config_bitrate

    args.bitrate = config_bitrate(args)
    check_bitrate_bus(args.bitrate, args.interface, args.channel)
    check_status_file(args.status_file, "run")
    opts = _run_options(args, sc.seconds, limit)
    print(drive_limits_line(hw))
    out = prepare_out(args.out, default_out(opts), force=args.force)
    code, s = run_hil(dataclasses.replace(opts, out=str(out)))
    _print_outcome(s)
    return code


def _run_options(args: argparse.Namespace, seconds: float, limit: float | None) -> RunOptions:
    """The launcher's options from the command line (``seconds``: --seconds, else the
    config file's [scenario] seconds; ``limit``: the firmware's torque saturation)."""
    from hil.launcher.options import RunOptions
    from hil.nodeargs import live_port

    return RunOptions(
        mode=args.mode,
        seconds=seconds,
        seed=args.seed,
        scenario=args.scenario,
        clock=args.clock,
        period=args.period,
        interface=args.interface,
        channel=args.channel,
        out=args.out,
        faults=args.faults,
        emulator_faults=args.emulator_faults,
        extra_controller=(
            *(("--torque-limit", repr(limit)) if limit is not None else ()),
            *(("--feedback", args.feedback) if args.feedback else ()),
            *(("--hardware", args.hardware) if args.hardware else ()),
        ),
        extra_emulator=(
            *(("--watchdog", repr(args.watchdog)) if args.watchdog else ()),
            *(("--hardware", args.hardware) if args.hardware else ()),
        ),
        kill_child=args.inject_kill,
        config=args.config,
        progress=not args.no_progress,
        status_file=args.status_file,
        live=live_port(args.live),
        recording=not args.no_mcap,
        stall=args.stall,
        bitrate=args.bitrate,
        direct=not args.no_direct,
    )


def _print_outcome(s: dict[str, Any]) -> None:
    """ok or FAILED (why), the saturation, and the outputs written."""
    out = s["out"]
    procs = s["processes"]
    if s["ok"]:
        print(
            f"ok: {s['cycles']} steps, {s['wall_time_s']:.1f} s wall "
            f"(loop {s['steps_per_second']:.0f} steps/s); cost {s['cost']:.2f}, "
            f"final error {s['final_error']:.4f}, "
            f"max torque frame {s['max_torque']:.2f} N·m (wire units)"
        )
    else:
        why = s.get("fault_reason") or s["interrupted"] or procs["controller"]["reason"]
        why = why or "see summary.json"
        what = f"{s['fault']} ({why})" if s["fault"] != why else why
        print(
            f"FAILED: {what}; controller exit {procs['controller']['returncode']}, "
            f"emulator exit {procs['emulator']['returncode']}"
        )
    print(_saturation_line(s))
    sm = s.get("sampling") or {}
    if s["options"]["clock"] == "realtime" and sm.get("regular_share") is not None:
        print(f"regular samples: {sm['regular']} of {sm['instants']} instants "
              f"({100 * sm['regular_share']:.1f} %), coasted {sm['coasted']}")  # fmt: skip
    from hil.bitrate import load_line

    print(load_line(s.get("bus_load")))
    files = ("can.log", "summary.json", "path.png", "run.mcap")
    written = [f for f in files if (Path(out) / f).exists()]
    print(f"outputs: {out}/{', '.join(written)}")
    rec = s.get("recording") or {}
    if not rec.get("written"):
        print(f"run.mcap not written: {rec.get('reason', 'no recording')}")
