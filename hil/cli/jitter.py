"""``dualcan jitter``: realtime loop timing over CAN, compared with cyclictest.

Runs the realtime dry run (emulator + controller processes, like ``dualcan run
--clock realtime``) with cyclictest beside it at the same period, and reports per
cycle: wake-up lateness, core compute, cycle work, bus send, feedback age, sample
round trip and end-to-end latency (HdrHistogram p50/p90/p99/p99.9/max), deadline
misses and the longest run of them, accounting and drift checks, and the ratio of
our lateness to cyclictest's. Writes ``jitter.json`` and ``jitter.png`` to
``--out`` and prints a table. See docs/timing.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import TYPE_CHECKING

from hil.cliargs import (
    add_affinity_argument,
    add_bitrate_argument,
    add_config_argument,
    add_direct_argument,
    add_dry_run_bus_arguments,
    add_faults_argument,
    add_feedback_argument,
    add_fifo_argument,
    add_force_argument,
    add_gc_argument,
    add_hardware_argument,
    add_mode_argument,
    add_no_progress_argument,
    add_out_argument,
    add_period_argument,
    add_scenario_argument,
    add_seconds_argument,
    add_seed_argument,
    add_spin_margin_argument,
    add_torque_limit_argument,
    number_of_seconds,
)

if TYPE_CHECKING:
    from hil.timing.options import JitterOptions


def _margin(text: str) -> float:
    from hil.timing.duration import parse_duration

    try:
        value = parse_duration(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if value < 0 or value > 1.0:
        raise argparse.ArgumentTypeError(f"spin margin must be between 0 and 1s, got {text!r}")
    return value


def _cpus(text: str) -> tuple[int, ...]:
    try:
        cpus = tuple(int(c) for c in text.split(",") if c.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected CPU numbers like 1 or 0,1, got {text!r}"
        ) from None
    if not cpus or min(cpus) < 0:
        raise argparse.ArgumentTypeError(f"expected CPU numbers like 1 or 0,1, got {text!r}")
    return cpus


def _seconds(text: str) -> float:
    value = number_of_seconds(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"seconds must be > 0, got {text!r}")
    return value


def _prio(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a priority: {text!r}") from None
    if not 1 <= value <= 99:
        raise argparse.ArgumentTypeError(f"SCHED_FIFO priority must be 1..99, got {text!r}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    _add_run_arguments(p)
    _add_loop_group(p)
    _add_cyclictest_group(p)
    p.add_argument("--no-plot", action="store_true", help="do not write jitter.png")
    add_config_argument(p, "TOML run configuration for the dry run, as dualcan run (default: none)")
    p.add_argument(
        "--reanalyse",
        metavar="DIR",
        help="rebuild jitter.json/png of an earlier run in DIR from its records, runs nothing "
        "(default: measure a new run)",
    )
    add_no_progress_argument(p)


def _add_run_arguments(p: argparse.ArgumentParser) -> None:
    """The dry run's options, as for ``dualcan run``."""
    add_period_argument(p, "loop period T, 1ms..1s", default="50ms")
    add_seconds_argument(p, "run length [s]", type=_seconds, default=60.0)
    add_mode_argument(p)
    add_seed_argument(p, "trial seed")
    add_scenario_argument(p)
    add_dry_run_bus_arguments(p)
    add_bitrate_argument(p)
    add_direct_argument(p)
    add_out_argument(p, "output folder (default: runs/<time>-jitter-...)")
    add_force_argument(p)
    add_faults_argument(p, "faults on the controller's bus (docs/faults.md; default: none)")
    add_torque_limit_argument(p, metavar="NM")
    add_hardware_argument(p, drive_facing=True)


def _add_loop_group(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("the controller's loop (passed to the controller process)")
    add_feedback_argument(g)
    add_spin_margin_argument(
        g, _margin, "busy-wait before each deadline (default: 200us; 0 = sleep)"
    )
    add_gc_argument(g, "GC policy (default: freeze)")
    add_affinity_argument(g, "pin the loop to CPUs, e.g. 1 or 0,1 (default: not pinned)", _cpus)
    add_fifo_argument(
        g,
        "SCHED_FIFO priority of the loop and of cyclictest, and one below it of the "
        "twin, so that its broadcasts keep their instants as a drive's timer does "
        "(unless [emulator] sched_fifo_priority is set; default: not asked for)",
        _prio,
    )
    g.add_argument("--inject-stall", metavar="CYCLE:DURATION", help=argparse.SUPPRESS)


def _add_cyclictest_group(p: argparse.ArgumentParser) -> None:
    c = p.add_argument_group("cyclictest")
    c.add_argument("--no-cyclictest", action="store_true", help="do not run cyclictest")
    c.add_argument(
        "--cyclictest-binary", metavar="PATH", help="cyclictest to run (default: PATH, /usr/bin)"
    )
    c.add_argument(
        "--cyclictest-cpu",
        type=int,
        metavar="CPU",
        help="pin cyclictest to a CPU (default: the loop's, when --affinity names one "
        "CPU, so that both see its stalls; else not pinned)",
    )


def run(args: argparse.Namespace) -> int:
    from hil.outdir import prepare_out
    from hil.timing.jitter import default_out, run_jitter
    from hil.timing.table import format_report

    if args.reanalyse:
        return _reanalyse(args)
    code = _check(args)
    if code:
        return code
    opts = _options(args)
    out = prepare_out(args.out, default_out(opts), force=args.force)
    opts = dataclasses.replace(opts, out=str(out))
    code, report = run_jitter(opts, argv=["dualcan", *sys.argv[1:]])
    print(format_report(report))
    files = report["files"]
    print(f"outputs: {files['json']}" + (f", {files['png']}" if files.get("png") else ""))
    if code != 0:
        proc = (report.get("run") or {}).get("controller") or {}
        fault = (report.get("run") or {}).get("fault") or "failed"
        print(
            f"dualcan jitter: the dry run failed: {fault} (controller exit "
            f"{proc.get('returncode')}: {proc.get('reason')})",
            file=sys.stderr,
        )
        return code
    return _acceptance_code(report)


def _acceptance_code(report: dict[str, object]) -> int:
    """1, naming every failed acceptance rule on stderr, if any failed; else 0."""
    from hil.timing.compare import failed_rules

    failed = failed_rules(report.get("acceptance") or {})  # type: ignore[arg-type]
    if failed:
        print(f"dualcan jitter: acceptance failed: {'; '.join(failed)}", file=sys.stderr)
        return 1
    return 0


def _reanalyse(args: argparse.Namespace) -> int:
    from hil.timing.jitter import reanalyse
    from hil.timing.table import format_report

    try:
        rep = reanalyse(args.reanalyse, plot=not args.no_plot)
    except (OSError, ValueError, KeyError) as exc:
        print(f"dualcan jitter: error: cannot re-analyse {args.reanalyse}: {exc}",
              file=sys.stderr)  # fmt: skip
        return 2
    print(format_report(rep))
    return 1 if rep.get("error") else _acceptance_code(rep)


def _check(args: argparse.Namespace) -> int:
    """Every option and table the dry run reads, checked before anything starts; 0 if fine."""
    from hil.faults.spec import parse_faults

    if args.faults:
        parse_faults(args.faults)
    from protocol.configtools import ConfigError, check_record_rows, check_seconds

    check_seconds(args.seconds, args.period, "--seconds")
    check_record_rows(round(args.seconds / args.period) + 16, "--seconds/--period")
    if args.spin_margin is not None and args.spin_margin > args.period:
        raise ConfigError(
            f"--spin-margin: expected 0 .. T = {args.period:g} s of busy-wait, "
            f"got {args.spin_margin!r}"
        )
    # every table the dry run's nodes read, and the limits, checked before anything starts
    from hil.faults.nodebus import check_faults_table
    from hil.nodeargs import drive_limits_line, hardware_profile
    from hil.runconfig import check_run_config

    args.clock = "realtime"
    hw = hardware_profile(args, drive_facing=True)
    check_run_config(
        args.config, args.scenario, args.mode, args.seed, args.torque_limit, hw, args.period
    )
    parse_faults(check_faults_table(args.config))
    print(drive_limits_line(hw))
    if args.inject_stall:
        from hil.stall import cycle_stall as _stall

        try:
            _stall(args.inject_stall)
        except argparse.ArgumentTypeError as exc:
            print(f"dualcan jitter: error: --inject-stall: {exc}", file=sys.stderr)
            return 2
    from hil.nodeargs import check_bus_arguments

    check_bus_arguments(args)
    from hil.bitrate import check_bitrate_bus, config_bitrate

    args.bitrate = config_bitrate(args)
    check_bitrate_bus(args.bitrate, args.interface, args.channel)
    return 0


def _options(args: argparse.Namespace) -> JitterOptions:
    from hil.timing.options import JitterOptions

    return JitterOptions(
        period=args.period,
        seconds=args.seconds,
        mode=args.mode,
        seed=args.seed,
        scenario=args.scenario,
        interface=args.interface,
        channel=args.channel,
        out=args.out,
        faults=args.faults,
        config=args.config,
        torque_limit=args.torque_limit,
        hardware=args.hardware,
        spin_margin=args.spin_margin,
        gc=args.gc,
        affinity=args.affinity,
        fifo=args.fifo,
        inject_stall=args.inject_stall,
        feedback=args.feedback,
        cyclictest=not args.no_cyclictest,
        cyclictest_binary=args.cyclictest_binary,
        cyclictest_cpu=args.cyclictest_cpu,
        plot=not args.no_plot,
        progress=not args.no_progress,
        bitrate=args.bitrate,
        direct=not args.no_direct,
    )
