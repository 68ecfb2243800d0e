"""``dualcan montecarlo --design NAME|FILE``: the map of the claims (hil.montecarlo.design).

Writes, in ``--out``: design.json, cells/<id>/ (each cell's campaign.json and
results.csv), design_summary.json, design.txt (printed) and design.png.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from protocol.configtools import ConfigError

#: Trials per cell unless --trials says otherwise (the design pools cells for its
#: main effects; docs/reproduction.md states the power this gives).
DEFAULT_DESIGN_TRIALS = 20


def build_design_run(args: argparse.Namespace) -> tuple[Any, Path]:
    from hil.montecarlo.campaign import DEFAULT_MODES
    from hil.montecarlo.design import DESIGN, DesignRun, base_scenario, load_design

    if args.sweep or args.config:
        raise ConfigError("--design: --sweep and --config do not combine with a design")
    modes = tuple(m.strip().lower() for m in args.modes.split(",")) if args.modes else None
    if args.resume:
        if not args.out:
            raise ConfigError("--resume: give the design's folder with --out DIR")
        path = Path(args.out) / DESIGN
        if not path.exists():
            raise ConfigError(f"--resume: {args.out} has no {DESIGN}; nothing to resume")
        saved = DesignRun.from_json(json.loads(path.read_text(encoding="utf-8")))
        run = DesignRun(
            design=saved.design,
            base=saved.base,
            trials=args.trials if args.trials is not None else saved.trials,
            modes=modes or saved.modes,
            seed=args.seed if args.seed is not None else saved.seed,
        )
        return run, Path(args.out)
    design = load_design(args.design)
    run = DesignRun(
        design=design,
        base=base_scenario(design, args.scenario, args.seconds),
        trials=args.trials if args.trials is not None else DEFAULT_DESIGN_TRIALS,
        modes=modes or DEFAULT_MODES,
        seed=args.seed if args.seed is not None else 0,
    )
    if "dual" not in run.modes:
        raise ConfigError("--modes: a design compares every mode with dual; include dual")
    out = Path(args.out) if args.out else Path("runs") / time.strftime("design-%Y%m%d-%H%M%S")
    return run, out


def run(args: argparse.Namespace) -> int:
    from hil.cli.montecarlo import _dump, make_executor
    from hil.montecarlo.campaign import shutdown_executor
    from hil.montecarlo.design import run_design
    from hil.montecarlo.design_report import (
        analyse,
        divergences,
        format_design_table,
        format_divergences,
        plot_design,
    )

    drun, out = build_design_run(args)
    for c in drun.cells:
        drun.campaign(c).check()
    ex, close, how = make_executor(args)
    n = len(drun.cells) * drun.trials * len(drun.modes)
    print(
        f"dualcan montecarlo: design '{drun.design.name}': {len(drun.cells)} cells x "
        f"{drun.trials} trials x {len(drun.modes)} modes ({n} runs of {drun.base.seconds:g} s, "
        f"base scenario '{drun.base.name}') on {how} -> {out}",
        file=sys.stderr,
    )
    t0 = time.perf_counter()
    res = None
    try:
        res = run_design(drun, out, ex, resume=args.resume, progress=not args.no_progress)
    finally:
        shutdown_executor(ex, cancel=res is None or not res.complete)
        if close is not None:
            close()
    wall = time.perf_counter() - t0
    for e in res.errors:
        print(f"dualcan montecarlo: executor error: {e}", file=sys.stderr)
    if not res.complete:
        print(
            f"dualcan montecarlo: {'interrupted' if res.interrupted else 'incomplete'}; "
            f"continue with 'dualcan montecarlo --design {args.design} --out {out} --resume'",
            file=sys.stderr,
        )
        return 130 if res.interrupted else 1
    summary = analyse(drun, res.rows)
    summary["divergences"] = div = divergences(drun, res.rows)
    cpu = [float(r["cpu_time"]) for rs in res.rows.values() for r in rs]
    summary["timing"] = {
        "wall_time_s": wall,
        "new_runs": res.new,
        "executor": how,
        "cpu_time_median_s": sorted(cpu)[len(cpu) // 2] if cpu else math.nan,
        "runs_per_s": res.new / res.wall_time if res.wall_time > 0 else math.nan,
    }
    text = format_design_table(summary) + "\n\n" + format_divergences(div)
    (out / "design.txt").write_text(text + "\n", encoding="utf-8")
    if not args.no_plots:
        plot_design(summary, out / "design.png")
    (out / "design_summary.json").write_text(_dump(summary))
    print(text)
    print(f"\n{res.new} new runs in {res.wall_time:.1f} s on {how}; wrote {out}/design.txt")
    return 0
