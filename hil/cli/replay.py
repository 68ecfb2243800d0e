"""``dualcan replay``: re-run the firmware core on a recorded CAN log and compare torques.

The regression check for firmware changes: record a run (``dualcan run`` writes
``can.log``), change the firmware or its configuration, then replay the log. A
lockstep log must match bit for bit; ``--config FILE`` replays it with other
settings (gains, ...), so the first step they change is reported. The run settings
(mode, seed, scenario, period, clock, config) come from ``summary.json`` beside the
log when there is one; options given here override them. A realtime log replays bit
for bit too, on the firmware's Controller_Instant frames (deadline, sampling
decision, the estimates it ran on); one without them (an older firmware) is only
compared. Exit codes: 0 match (or a realtime comparison without ``--strict``), 1
mismatch, 2 the log or an option is unusable. See :mod:`hil.replay.engine` for how
cycles are reconstructed.
"""

from __future__ import annotations

import argparse
import sys

from hil.cliargs import (
    add_clock_argument,
    add_config_argument,
    add_mode_argument,
    add_period_argument,
    add_scenario_argument,
    add_seed_argument,
)
from protocol import strictjson

PROG = "dualcan replay"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "log", help="a CAN log python-can reads (.log candump, .blf, .asc, .csv) or a run.mcap"
    )
    add_config_argument(
        p,
        "TOML run configuration ([scenario], [controller], [node]): the firmware "
        "settings to replay with (default: the run's own, from summary.json)",
    )
    add_mode_argument(p, default=None, help="controller mode (default: the run's)")
    add_seed_argument(p, "trial seed (default: the run's, else 0)", default=None)
    add_scenario_argument(p, default=None, help="default: the run's, else paper")
    add_period_argument(p, "sampling interval T (default: the run's)")
    add_clock_argument(
        p, "how the log was recorded (default: the run's, else detected from the log)", default=None
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="realtime logs without Controller_Instant frames (only compared): exit 1 "
        "unless every step is bit-identical too",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def _note(text: str) -> None:
    print(f"{PROG}: note: {text}", file=sys.stderr)


def _fail(args: argparse.Namespace, msg: str, notes: list[str] | None = None) -> int:
    """Exit 2 with one line on stderr (and, with --json, a JSON object on stdout)."""
    if args.json:
        print(
            strictjson.dumps(
                {"ok": False, "exit_code": 2, "error": msg, "notes": notes or []}, indent=None
            )
        )
    else:
        for note in notes or []:
            _note(note)
    print(f"{PROG}: error: {msg}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from hil.replay.log import ReplayError
    from protocol.configtools import ConfigError

    try:
        return _run(args)
    except (ReplayError, ConfigError) as exc:
        return _fail(args, str(exc))


def _run(args: argparse.Namespace) -> int:
    from hil.replay.engine import replay_file
    from hil.replay.format import header, verdict_lines
    from hil.replay.verdict import exit_code, json_document

    done = replay_file(
        args.log,
        mode=args.mode,
        seed=args.seed,
        scenario=args.scenario,
        period=args.period,
        clock=args.clock,
        config=args.config,
    )
    if not done.result.steps:
        return _fail(
            args,
            f"{args.log}: nothing to compare: {done.log.encoder_frames} encoder and "
            f"{done.log.torque_frames} torque frames, but no cycle has its torques in the log",
            done.notes,
        )
    code = exit_code(done.result, done.clock, args.strict)
    if args.json:
        print(strictjson.dumps(json_document(done, args.log, code)))
        return code
    print(header(done, args.log))
    for note in done.notes:
        _note(note)
    for line in verdict_lines(done, args.strict):
        print(line)
    return code
