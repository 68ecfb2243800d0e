"""``dualcan montecarlo``: the paper's Monte Carlo comparison (§IV, Table I, Fig. 2).

Default: the paper's protocol, 100 trials of 180 s at T = 50 ms in the modes HCE,
cautious, dual and TNA, on a local process pool of all cores. Outputs in ``--out``
(default a new folder under ``runs/``): results.csv, campaign.json, summary.json,
table1.txt, fig2.png, cost_per_mode.png (sweep.png with ``--sweep``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import Executor
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.nodeargs import add_hardware_argument
from protocol.configtools import ConfigError

if TYPE_CHECKING:  # the heavy imports wait until the subcommand runs
    from hil.montecarlo.campaign import Campaign


def add_arguments(p: argparse.ArgumentParser) -> None:
    from hil.scenario import SCENARIOS

    p.add_argument("--trials", type=int, default=None, help="number of trials (default: 100)")
    p.add_argument(
        "--seconds", type=float, default=None, help="duration of a trial [s] (default: 180)"
    )
    p.add_argument(
        "--modes",
        default=None,
        help="comma-separated modes (default: hce,cautious,dual,tna)",
    )
    p.add_argument(
        "--seed", type=int, default=None, help="seed of trial 0; trial i has seed+i (default: 0)"
    )
    p.add_argument(
        "--scenario",
        choices=sorted(SCENARIOS),
        default=None,
        help="named scenario (default: paper, or the campaign's with --resume)",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="TOML with [scenario] and [controller] tables (docs/config.md; default: none)",
    )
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
    p.add_argument("--out", metavar="DIR", help="output folder (default: a new one under runs/)")
    p.add_argument(
        "--resume", action="store_true", help="continue the campaign in --out from its results"
    )
    add_hardware_argument(p, drive_facing=False)
    p.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def _default_out() -> Path:
    """The default folder's name; :func:`hil.outdir.new_run_dir` makes it unique."""
    return Path("runs") / time.strftime("montecarlo-%Y%m%d-%H%M%S")


def _parse_modes(text: str) -> tuple[str, ...]:
    return tuple(m.strip().lower() for m in text.split(",") if m.strip())


def build_campaign(args: argparse.Namespace) -> tuple[Campaign, Path]:
    """The campaign of the command line (merged with the saved one on ``--resume``)."""
    from hil.montecarlo.campaign import CAMPAIGN, DEFAULT_MODES, Campaign, parse_sweep
    from hil.nodeargs import hardware_profile
    from hil.runconfig import load_run_config

    if args.resume:
        if not args.out:
            raise ConfigError("--resume: give the campaign's folder with --out DIR")
        out = Path(args.out)
        cpath = out / CAMPAIGN
        if not cpath.exists():
            raise ConfigError(f"--resume: {out} has no {CAMPAIGN}; nothing to resume")
        saved = Campaign.from_json(json.loads(cpath.read_text(encoding="utf-8")))
        given = any(x is not None for x in (args.config, args.scenario, args.seconds))
        if given:
            sc, overrides = load_run_config(args.config, args.scenario or "paper", args.seconds)
        else:
            sc, overrides = saved.scenario, saved.controller_overrides
        camp = Campaign(
            scenario=sc,
            trials=args.trials if args.trials is not None else saved.trials,
            modes=_parse_modes(args.modes) if args.modes else saved.modes,
            seed=args.seed if args.seed is not None else saved.seed,
            controller_overrides=overrides,
            sweep=parse_sweep(args.sweep) if args.sweep else saved.sweep,
            hardware=hardware_profile(args, drive_facing=False)
            if args.hardware
            else saved.hardware,
        )
        return camp, out
    sc, overrides = load_run_config(args.config, args.scenario or "paper", args.seconds)
    camp = Campaign(
        scenario=sc,
        trials=args.trials if args.trials is not None else 100,
        modes=_parse_modes(args.modes) if args.modes else DEFAULT_MODES,
        seed=args.seed if args.seed is not None else 0,
        controller_overrides=overrides,
        sweep=parse_sweep(args.sweep) if args.sweep else None,
        hardware=hardware_profile(args, drive_facing=False),
    )
    return camp, Path(args.out) if args.out else _default_out()


def _cores() -> int:
    """Cores this process may run on (its affinity mask, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def make_executor(
    args: argparse.Namespace,
) -> tuple[Executor, Callable[[], None] | None, str]:
    """(executor, closer or None, description) for ``--workers`` / ``--scheduler``."""
    from hil.montecarlo.campaign import InlineExecutor, dask_executor, process_pool

    if args.scheduler:
        ex, close = dask_executor(args.scheduler)
        return ex, close, f"dask scheduler {args.scheduler}"
    workers = args.workers if args.workers is not None else _cores()
    if workers < 0:
        raise ConfigError(f"--workers: expected an integer >= 0, got {workers}")
    if workers == 0:
        return InlineExecutor(), None, "in process"
    return process_pool(workers), None, f"process pool, {workers} worker(s)"


def write_outputs(
    camp: Campaign, out: Path, rows: list[dict[str, str]], plots: bool
) -> dict[str, Any]:
    """summary.json, table1.txt and (with ``plots``) the PNGs; returns the summary."""
    from hil.montecarlo.campaign import format_report, summarise

    summary = summarise(camp, rows)
    report = format_report(summary, camp)
    (out / "table1.txt").write_text(report + "\n", encoding="utf-8")
    summary["report"] = report.splitlines()
    if plots:
        summary["plots"] = make_plots(camp, out, rows, summary)
    (out / "summary.json").write_text(_dump(summary))
    return summary


def _json(x: Any) -> Any:
    return str(x)


def _clean(x: Any) -> Any:
    """JSON-safe: NaN and infinities become null (json.dumps would write NaN)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def _dump(summary: dict[str, Any]) -> str:
    return json.dumps(_clean(summary), indent=2, default=_json, allow_nan=False) + "\n"


def make_plots(
    camp: Campaign, out: Path, rows: list[dict[str, str]], summary: dict[str, Any]
) -> list[str]:
    """fig2.png and cost_per_mode.png (sweep.png and cost_per_mode.png for a sweep)."""
    import numpy as np

    from hil.montecarlo.campaign import Row, representative_trial
    from hil.plots import plot_cost_distribution, plot_fig2, plot_sweep
    from hil.trial import run_trial

    parsed = [Row.parse(r) for r in rows if int(r["trial"]) < camp.trials]
    sc = camp.scenario
    made: list[str] = []
    if camp.sweep is None:
        costs = {
            m: np.array([r.cost for r in parsed if r.mode == m]) for m in camp.modes
        }  # fmt: skip
        plot_cost_distribution(
            costs,
            out / "cost_per_mode.png",
            title=f"Cost per mode, {camp.trials} trials x {sc.seconds:g} s ('{sc.name}')",
            paper_means=None,
        )
        made.append("cost_per_mode.png")
        rep = representative_trial(camp, rows)
        if rep is not None:
            series: dict[str, dict[str, np.ndarray]] = {}
            for m in camp.modes:
                res = run_trial(
                    m,  # type: ignore[arg-type]
                    camp.seed + rep,
                    scenario=sc,
                    record=True,
                    controller_overrides=camp.overrides_for(m, None),
                )
                assert res.series is not None
                series[m] = res.series
            t: np.ndarray = np.arange(sc.steps) * sc.T
            full = [s for s in series.values() if len(s["ref"]) == sc.steps]
            ref = (full or list(series.values()))[0]["ref"]
            plot_fig2(
                t,
                ref[:, :2],
                {m: s["pose"][:, :2] for m, s in series.items()},
                {m: s["err"] for m, s in series.items()},
                out / "fig2.png",
                transient=(0.0, min(10.0, sc.seconds / 3.0)),
                title=f"trial {rep} (seed {camp.seed + rep}): median dual cost; scenario "
                f"'{sc.name}', {sc.seconds:g} s",
            )
            made.append("fig2.png")
            summary["representative_trial"] = rep
        return made
    sw = camp.sweep
    values = np.array(sw.values)
    if sw.is_q3:
        labels = ["dual"]
        groups = {"dual": [v["dual"] for v in summary["sweep"]["values"]]}
    else:
        labels = list(camp.modes)
        groups = {m: [v["modes"][m] for v in summary["sweep"]["values"]] for m in labels}
    means = {m: np.array([g["mean"] if g["mean"] is not None else np.nan for g in groups[m]])
             for m in labels}  # fmt: skip
    sems = {
        m: np.array(
            [(g["std"] / math.sqrt(g["n"])) if g["std"] is not None else np.nan for g in groups[m]]
        )
        for m in labels
    }
    title = f"{camp.trials} trials x {sc.seconds:g} s per point ('{sc.name}')"
    plot_sweep(sw.param, values, means, sems, out / "sweep.png", title=title)
    made.append("sweep.png")
    costs = {}
    for v in sw.values:
        for m in labels:
            key = f"{m}@{v:g}" if not sw.is_q3 else f"{v:g}"
            costs[key] = np.array([r.cost for r in parsed if r.mode == m and r.sweep_value == v])
    plot_cost_distribution(
        costs, out / "cost_per_mode.png", title=f"Cost per {sw.param} value ('{sc.name}')"
    )
    made.append("cost_per_mode.png")
    return made


def run(args: argparse.Namespace) -> int:
    if args.design:
        from hil.cli.design import run as run_design_command

        return run_design_command(args)
    from hil.montecarlo.campaign import run_campaign, shutdown_executor
    from hil.outdir import prepare_out

    camp, out = build_campaign(args)
    camp.check()
    # created (a new folder by default), checked writable and free, before any worker
    out = prepare_out(args.out, out, force=args.resume, flag="--resume")
    ex, close, how = make_executor(args)
    sc = camp.scenario
    n = camp.trials * len(camp.variants())
    from hil.nodeargs import drive_limits_line

    print(drive_limits_line(camp.hardware))
    print(
        f"dualcan montecarlo: {camp.trials} trials x {len(camp.variants())} variants "
        f"({n} runs of {sc.seconds:g} s, scenario '{sc.name}') on {how} -> {out}",
        file=sys.stderr,
    )
    t0 = time.perf_counter()
    res = None
    try:
        res = run_campaign(camp, out, ex, resume=args.resume, progress=not args.no_progress)
    finally:
        shutdown_executor(ex, cancel=res is None or not res.complete)
        if close is not None:
            close()
    wall = time.perf_counter() - t0
    if res.skipped_lines:
        print(
            f"dualcan montecarlo: skipped {res.skipped_lines} torn line(s) of the results file",
            file=sys.stderr,
        )
    for e in res.errors:
        print(f"dualcan montecarlo: executor error: {e}", file=sys.stderr)
    done = sum(1 for r in res.rows if int(r["trial"]) < camp.trials)
    if not res.complete:
        print(
            f"dualcan montecarlo: {'interrupted' if res.interrupted else 'incomplete'}: "
            f"{done} of {res.total} runs in {out}/results.csv; continue with "
            f"'dualcan montecarlo --out {out} --resume'",
            file=sys.stderr,
        )
        from hil.montecarlo.campaign import summarise

        partial = summarise(camp, res.rows)
        partial["complete"] = False
        (out / "summary.json").write_text(_dump(partial))
        return 130 if res.interrupted else 1
    summary = write_outputs(camp, out, res.rows, plots=not args.no_plots)
    summary["complete"] = True
    summary["timing"] = {
        "wall_time_s": wall,
        "campaign_wall_time_s": res.wall_time,
        "new_runs": res.new,
        "executor": how,
    }
    (out / "summary.json").write_text(_dump(summary))
    print("\n".join(summary["report"]))
    print(
        f"\n{res.new} new runs in {res.wall_time:.1f} s on {how}; wrote {out}/results.csv, "
        f"summary.json, table1.txt" + ("" if args.no_plots else ", " + ", ".join(summary["plots"]))
    )
    from hil.montecarlo.campaign import Row

    failed = res.errors or any(Row.parse(r).error for r in res.rows)
    return 1 if failed else 0
