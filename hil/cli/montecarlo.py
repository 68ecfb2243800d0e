"""``dualcan montecarlo``: the paper's Monte Carlo comparison (§IV, Table I, Fig. 2).

Default: the paper's protocol, 100 trials of 180 s at T = 50 ms in the modes HCE,
cautious, dual and TNA, on a local process pool of all cores. Outputs in ``--out``
(default a new folder under ``runs/``): results.csv, campaign.json, summary.json,
table1.txt, fig2.png, cost_per_mode.png (sweep.png with ``--sweep``).

With ``--design NAME|FILE``, the map of the claims (hil.montecarlo.design) instead;
it writes, in ``--out``: design.json, cells/<id>/ (each cell's campaign.json and
results.csv), design_summary.json, design.txt (printed) and design.png.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.cliargs import (
    SCENARIO_CONTROLLER_CONFIG_HELP,
    add_config_argument,
    add_hardware_argument,
    add_no_progress_argument,
    add_out_argument,
    add_scenario_argument,
    add_seconds_argument,
    add_seed_argument,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from hil.montecarlo.stats import MIN_TRIALS_SPREAD, MIN_TRIALS_VARIANCE, MIN_TRIALS_Z

    p.add_argument(
        "--trials",
        type=int,
        default=None,
        help=f"number of trials (default: 100; per cell with --design, 20). Statistics need at "
        f"least: a variance {MIN_TRIALS_SPREAD}, a paired z and the orderings of means "
        f"{MIN_TRIALS_Z}, the orderings of variances {MIN_TRIALS_VARIANCE}; below that they "
        "print 'n/a (needs >= N trials)', never a verdict (docs/reproduction.md)",
    )
    add_seconds_argument(p, "duration of a trial [s] (default: 180)")
    p.add_argument(
        "--modes",
        default=None,
        help="comma-separated modes (default: hce,cautious,dual,tna)",
    )
    add_seed_argument(p, "seed of trial 0; trial i has seed+i (default: 0)", default=None)
    add_scenario_argument(
        p, default=None, help="named scenario (default: paper, or the campaign's with --resume)"
    )
    add_config_argument(p, SCENARIO_CONTROLLER_CONFIG_HELP)
    p.add_argument(
        "--sweep",
        metavar="NAME=V1,V2,...",
        help="q3_scale=-1,-0.8,0 (dual mode, Q3 = value·Q1) or a scalar scenario field, "
        "e.g. eps_sigma=0.005,0.01,0.02 or spread.friction=0.2,0.5 (every mode; default: no sweep)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="local worker processes (default: all cores; 0 = run in this process)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on this Dask scheduler (e.g. tcp://127.0.0.1:8786) instead of a local pool "
        "(default: a local pool)",
    )
    p.add_argument(
        "--design",
        metavar="NAME|FILE",
        help="run a designed experiment over scenario choices instead: 'claims' (the map of "
        "the paper's claims, docs/reproduction.md) or a TOML design file (default: none, "
        "one campaign of --scenario)",
    )
    add_out_argument(p, "output folder (default: a new one under runs/)")
    p.add_argument(
        "--resume", action="store_true", help="continue the campaign in --out from its results"
    )
    add_hardware_argument(p, drive_facing=False)
    p.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    add_no_progress_argument(p, "no progress bar on stderr")


@dataclass
class _Study:
    """What differs between one campaign and a designed experiment; the rest of
    :func:`run` (executor, progress, interruption, exit code) is the same path."""

    hardware: Any
    #: what the banner says is about to run (before ``on HOW -> OUT``)
    what: str
    out: Path
    #: (executor, resume, progress) -> the result
    start: Callable[[Any, bool, bool], Any]
    #: the hint to continue an interrupted run, and partial outputs
    stopped: Callable[[Any], None]
    #: (result, wall, how) -> exit code, after the complete outputs are written
    finish: Callable[[Any, float, str], int]


def _design_study(args: argparse.Namespace) -> _Study:
    from hil.montecarlo.design_report import write_design_outputs
    from hil.montecarlo.design_run import run_design
    from hil.montecarlo.options import build_design_run

    drun, out = build_design_run(args)
    for c in drun.cells:
        drun.campaign(c).check()
    n = len(drun.cells) * drun.trials * len(drun.modes)

    def stopped(res: Any) -> None:
        print(
            f"dualcan montecarlo: {'interrupted' if res.interrupted else 'incomplete'}; "
            f"continue with 'dualcan montecarlo --design {args.design} --out {out} --resume'",
            file=sys.stderr,
        )

    def finish(res: Any, wall: float, how: str) -> int:
        timing = {"wall_time_s": wall, "new_runs": res.new, "executor": how}
        print(write_design_outputs(drun, out, res, timing, plots=not args.no_plots))
        print(f"\n{res.new} new runs in {res.wall_time:.1f} s on {how}; wrote {out}/design.txt")
        return 0

    return _Study(
        drun.hardware,
        f"design '{drun.design.name}': {len(drun.cells)} cells x "
        f"{drun.trials} trials x {len(drun.modes)} modes ({n} runs of {drun.base.seconds:g} s, "
        f"base scenario '{drun.base.name}')",
        out,
        lambda ex, resume, progress: run_design(drun, out, ex, resume=resume, progress=progress),
        stopped,
        finish,
    )


def _campaign_study(args: argparse.Namespace) -> _Study:
    from hil.montecarlo.campaign_run import run_campaign
    from hil.montecarlo.options import build_campaign
    from hil.montecarlo.outputs import write_outputs, write_partial_summary
    from hil.montecarlo.results import Row
    from hil.outdir import prepare_out

    camp, out = build_campaign(args)
    camp.check()
    # created (a new folder by default), checked writable and free, before any worker
    out = prepare_out(args.out, out, force=args.resume, flag="--resume")
    sc = camp.scenario
    n = camp.trials * len(camp.variants())

    def stopped(res: Any) -> None:
        done = sum(1 for r in res.rows if int(r["trial"]) < camp.trials)
        print(
            f"dualcan montecarlo: {'interrupted' if res.interrupted else 'incomplete'}: "
            f"{done} of {res.total} runs in {out}/results.csv; continue with "
            f"'dualcan montecarlo --out {out} --resume'",
            file=sys.stderr,
        )
        write_partial_summary(camp, out, res.rows)

    def finish(res: Any, wall: float, how: str) -> int:
        timing = {
            "wall_time_s": wall,
            "campaign_wall_time_s": res.wall_time,
            "new_runs": res.new,
            "executor": how,
        }
        summary = write_outputs(camp, out, res.rows, plots=not args.no_plots, timing=timing)
        print("\n".join(summary["report"]))
        plots = "" if args.no_plots else ", " + ", ".join(summary["plots"])
        print(
            f"\n{res.new} new runs in {res.wall_time:.1f} s on {how}; wrote {out}/results.csv, "
            f"summary.json, table1.txt" + plots
        )
        failed = res.errors or any(Row.parse(r).error for r in res.rows)
        return 1 if failed else 0

    return _Study(
        camp.hardware,
        f"{camp.trials} trials x {len(camp.variants())} variants "
        f"({n} runs of {sc.seconds:g} s, scenario '{sc.name}')",
        out,
        lambda ex, resume, progress: run_campaign(camp, out, ex, resume=resume, progress=progress),
        stopped,
        finish,
    )


def _print_problems(skipped_lines: int, errors: list[str]) -> None:
    if skipped_lines:
        print(
            f"dualcan montecarlo: skipped {skipped_lines} torn line(s) of the results file",
            file=sys.stderr,
        )
    for e in errors:
        print(f"dualcan montecarlo: executor error: {e}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    """One campaign, or with ``--design`` a designed experiment: checked, then run on
    the executor (shut down, cancelling what is left, whatever ends it), then either
    the outputs (complete) or the hint to resume (interrupted: 130, incomplete: 1)."""
    from hil.montecarlo.executors import make_executor, shutdown_executor
    from hil.nodeargs import drive_limits_line

    study = _design_study(args) if args.design else _campaign_study(args)
    ex, close, how = make_executor(args.workers, args.scheduler)
    print(drive_limits_line(study.hardware))
    print(f"dualcan montecarlo: {study.what} on {how} -> {study.out}", file=sys.stderr)
    t0 = time.perf_counter()
    res = None
    try:
        res = study.start(ex, args.resume, not args.no_progress)
    finally:
        shutdown_executor(ex, cancel=res is None or not res.complete)
        if close is not None:
            close()
    wall = time.perf_counter() - t0
    _print_problems(getattr(res, "skipped_lines", 0), res.errors)
    if not res.complete:
        study.stopped(res)
        return 130 if res.interrupted else 1
    return study.finish(res, wall, how)
