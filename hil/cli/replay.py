"""``dualcan replay``: re-run the firmware core on a recorded CAN log and compare torques.

The regression check for firmware changes: record a run (``dualcan run`` writes
``can.log``), change the firmware or its configuration, then replay the log. A
lockstep log must match bit for bit; ``--config FILE`` replays it with other
settings (gains, ...), so the first step they change is reported. The run settings
(mode, seed, scenario, period, clock, config) come from ``summary.json`` beside the
log when there is one; options given here override them. Exit codes: 0 match (or a
realtime comparison without ``--strict``), 1 mismatch, 2 the log or an option is
unusable. See :mod:`hil.replay.engine` for how cycles are reconstructed.
"""

from __future__ import annotations

import argparse
import json
import sys

from firmware.core.config import MODES
from hil.nodeargs import period
from hil.scenario import SCENARIOS

PROG = "dualcan replay"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "log", help="a CAN log python-can reads (.log candump, .blf, .asc, .csv) or a run.mcap"
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="TOML run configuration ([scenario], [controller], [node]): the firmware "
        "settings to replay with (default: the run's own, from summary.json)",
    )
    p.add_argument("--mode", choices=MODES, help="controller mode (default: the run's)")
    p.add_argument("--seed", type=int, help="trial seed (default: the run's, else 0)")
    p.add_argument("--scenario", choices=sorted(SCENARIOS), help="default: the run's, else paper")
    p.add_argument("--period", type=period, help="sampling interval T (default: the run's)")
    p.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        help="how the log was recorded (default: the run's, else detected from the log)",
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="realtime logs: exit 1 unless every step is bit-identical too",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def _note(text: str) -> None:
    print(f"{PROG}: note: {text}", file=sys.stderr)


def _origin(sources: dict[str, str]) -> str:
    """'from summary.json' or 'mode from command line, seed from default, ...'."""
    names = ("mode", "seed", "scenario", "period")
    where = {sources.get(n, "default") for n in names}
    if len(where) == 1:
        return f"from {where.pop()}"
    return ", ".join(f"{n} from {sources.get(n, 'default')}" for n in names)


def _fail(args: argparse.Namespace, msg: str, notes: list[str] | None = None) -> int:
    """Exit 2 with one line on stderr (and, with --json, a JSON object on stdout)."""
    if args.json:
        print(json.dumps({"ok": False, "exit_code": 2, "error": msg, "notes": notes or []}))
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
    from hil.replay.engine import detect_clock, replay
    from hil.replay.format import fmt_torque
    from hil.replay.log import load_log
    from hil.replay.settings import build_controller_config, node_limits, resolve_settings
    from hil.replay.verdict import to_json

    # node ids and limits first (from the config the user names, else the run's)
    pre, _ = resolve_settings(args.log, config=args.config)
    inp = load_log(args.log, **node_limits(pre.config))
    st, notes = resolve_settings(
        args.log,
        mode=args.mode,
        seed=args.seed,
        scenario=args.scenario,
        period=args.period,
        clock=args.clock,
        config=args.config,
        status_modes=inp.status_modes,
    )
    cfg = build_controller_config(st)
    clock = st.clock
    if clock is None:
        clock, why = detect_clock(inp, cfg.T)
        st.sources["clock"] = f"detected: {why}"
    res = replay(inp, cfg, clock)
    notes += res.notes
    src = st.sources
    header = (
        f"replay {args.log}: {clock} ({src.get('clock', 'default')}), mode {st.mode}, "
        f"seed {st.seed}, scenario {st.scenario}, T = {cfg.T * 1e3:g} ms "
        f"({_origin(src)}); firmware config: {st.config or 'defaults'}"
        + (f" ({src['config']})" if st.config else "")
        + (
            f"; torque limit {st.torque_limit:g} N·m ({src['torque_limit']})"
            if st.torque_limit is not None
            else ""
        )
    )
    if not res.steps:
        return _fail(
            args,
            f"{args.log}: nothing to compare: {inp.encoder_frames} encoder and "
            f"{inp.torque_frames} torque frames, but no cycle has its torques in the log",
            notes,
        )

    summary = to_json(res)
    mm = res.mismatches
    n = len(res.steps)
    # lockstep: any difference is a regression; realtime: only with --strict
    code = 1 if mm and (clock == "lockstep" or args.strict) else 0
    lines: list[str] = []
    if clock == "realtime":
        ident = f" ({res.identified} with the node's input identified from the log)"
        lines.append(
            f"realtime log: {n} steps; bit-identity is not expected (the core ran on the "
            "newest estimates the node had read at each deadline, which the log does not "
            f"record): |Δτ| max {summary['max_abs_diff']:.4g} N·m, median "
            f"{summary['median_abs_diff']:.4g} N·m; {n - len(mm)} of {n} steps bit-identical"
            + (ident if res.identified else "")
            + (f", the first difference at step {mm[0].k}" if mm else "")
        )
    if not mm:
        if clock == "lockstep":
            lines.append(f"match: {n} steps, torques bit-identical")
    elif clock == "lockstep" or args.strict:
        s = mm[0]
        exp = tuple(fmt_torque(v) for v in summary["first_mismatch"]["expected"])
        got = tuple(fmt_torque(v) for v in summary["first_mismatch"]["got"])
        lines.append(
            f"mismatch at step {s.k}: expected (τr, τl) = ({exp[0]}, {exp[1]}), "
            f"got ({got[0]}, {got[1]})" + (f" [replayed core fault: {s.fault}]" if s.fault else "")
        )
        lines.append(
            f"{len(mm)} of {n} steps differ; max |Δτ| {summary['max_abs_diff']:.4g} N·m "
            "(expected: the torques in the log; got: this firmware's)"
        )
    if args.json:
        settings = {
            "mode": st.mode,
            "seed": st.seed,
            "scenario": st.scenario,
            "T": cfg.T,
            "clock": clock,
            "config": st.config,
            "torque_limit": st.torque_limit,
            "sources": st.sources,
        }
        doc = {
            "ok": code == 0,
            "exit_code": code,
            "log": args.log,
            "settings": settings,
            **summary,
            "notes": notes,
            "frames": inp.frames,
        }
        print(json.dumps(doc, indent=2))
        return code
    print(header)
    for note in notes:
        _note(note)
    for line in lines:
        print(line)
    return code
