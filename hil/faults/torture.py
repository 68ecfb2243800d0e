"""Stall torture: realtime dry runs with a node process frozen again and again.

    python -m hil.faults.torture                       # the full protocol (~160 min)
    python -m hil.faults.torture --runs 2 --seconds 20 --periods 50ms --stalls 100ms,300ms

Per cell (period × frozen process × stall length, plus a stall-free cell per period
and the lossy-bus cell): runs completed without fault (and the faults by reason),
max |τ| of the torque frames against the torque limit in the same (wire) units, N·m
at the motor behind a gearbox (the firmware's own figure), recovery time (from SIGCONT
until the true pose error on the firmware's grid is back under twice its median over
the second before the stall), cost against the stall-free run of the same seed and
period and against the lockstep run of the same seed and T (in process, = ``dualcan sim``), skipped
deadlines and coasted instants. Run i of every cell uses seed i. Runs are made one
after the other (2 cores: parallel realtime runs would time each other). Writes
``torture.json`` and prints the table; docs/timing.md "Stall torture" reads it.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.grid import cost_on_grid, evaluate_truth, grid_instants
from hil.launcher import RunOptions, run_hil
from hil.nodeargs import duration, period
from hil.scenario import get_scenario, with_fields
from hil.stall import StallPlan
from hil.trial import run_trial
from protocol import strictjson

LOSSY = "drop=0.05,delay=uniform:0:2ms,dir=recv"
#: float32's machine epsilon: a torque frame carries the clipped torque rounded to
#: float32, so it may lie up to half of this above the limit, relatively
FLOAT32_EPS = 2.0**-23


@dataclass(frozen=True)
class Cell:
    period: float
    target: str | None  #: None: stall-free
    stall_s: float = 0.0
    faults: str | None = None

    @property
    def name(self) -> str:
        t = f"T={self.period * 1e3:g}ms"
        if self.faults:
            return f"{t} lossy bus"
        if self.target is None:
            return f"{t} no stall"
        return f"{t} {self.target} {self.stall_s * 1e3:g}ms"


def cells(args: argparse.Namespace) -> list[Cell]:
    out: list[Cell] = []
    for T in args.periods:
        out.append(Cell(T, None))
        for target in args.targets:
            out += [Cell(T, target, s) for s in args.stalls]
    if args.lossy:
        out.append(Cell(0.05, None, faults=LOSSY))
    return out


def recovery_times(
    s: dict[str, Any], out: Path, T: float, seconds: float
) -> tuple[list[float | None], np.ndarray | None]:
    """Per stall done: seconds from SIGCONT until err ≤ 2 × median err of the second
    before the stall (None: not back before the next stall or the end)."""
    c = s.get("controller") or {}
    loop = c.get("loop")
    done = ((s.get("safety") or {}).get("stalls") or {}).get("done") or []
    if not loop:
        return [None] * len(done), None
    sc = with_fields(get_scenario("paper", seconds), T=T)
    ev = evaluate_truth(out / "truth.npz", sc, sc.steps, c)
    if ev is None or not len(ev["pose"]):
        return [None] * len(done), None
    _, _, err = cost_on_grid(sc, ev["pose"])
    when = grid_instants(loop, len(err))
    rec: list[float | None] = []
    for j, d in enumerate(done):
        before = err[(when >= d["stop_monotonic"] - 1.0) & (when < d["stop_monotonic"])]
        nxt = done[j + 1]["stop_monotonic"] if j + 1 < len(done) else math.inf
        after = (when >= d["cont_monotonic"]) & (when < nxt)
        if not len(before) or not after.any():
            rec.append(None)
            continue
        level = 2.0 * float(np.median(before))
        ok = np.flatnonzero(after & (err <= level))
        rec.append(float(when[ok[0]] - d["cont_monotonic"]) if len(ok) else None)
    return rec, err


def one_run(cell: Cell, i: int, args: argparse.Namespace, root: Path) -> dict[str, Any]:
    out = root / cell.name.replace(" ", "_").replace("=", "") / f"run{i}"
    plan = None
    if cell.target is not None:
        plan = StallPlan(cell.target, cell.stall_s, every_s=args.every)
    opts = RunOptions(
        mode=args.mode, seconds=args.seconds, seed=i, clock="realtime", period=cell.period,
        out=str(out), faults=cell.faults, progress=False, stall=plan,
        extra_controller=("--torque-limit", repr(args.torque_limit)),
    )  # fmt: skip
    code, s = run_hil(opts)
    rec, _ = recovery_times(s, out, cell.period, args.seconds)
    c = s.get("controller") or {}
    loop = c.get("loop") or {}
    return {
        "seed": i,
        "exit_code": code,
        "ok": bool(s.get("ok")),
        "reason": None if s.get("ok") else (c.get("reason") or s.get("interrupted")),
        "max_torque": s.get("max_torque"),  # the largest torque frame, wire units
        "wire_torque_limit": c.get("wire_torque_limit"),  # the limit in the same units
        "cost": s.get("cost"),
        "steps_evaluated": (s.get("evaluation") or {}).get("steps_evaluated"),
        "skipped": loop.get("skipped"),
        "coasted": (c.get("intervals") or {}).get("coasted"),
        "learnt": (c.get("intervals") or {}).get("learnt"),
        "stalls_done": len(((s.get("safety") or {}).get("stalls") or {}).get("done") or []),
        "recovery_s": rec,
        "out": str(out),
    }


def lockstep_cost(args: argparse.Namespace, T: float, seed: int) -> float:
    """The cost of the lockstep run of this seed and T (= ``dualcan sim``, in process)."""
    sc = with_fields(get_scenario("paper", args.seconds), T=T)
    over = {"torque_limit": args.torque_limit}
    return run_trial(args.mode, seed, scenario=sc, controller_overrides=over).cost


def _med(xs: list[float]) -> float | None:
    return statistics.median(xs) if xs else None


def summarise(
    cell: Cell,
    runs: list[dict[str, Any]],
    clean: dict[int, float],
    lock: dict[int, float],
    lim: float,
) -> dict[str, Any]:
    rec = [r for run in runs for r in run["recovery_s"]]
    got = [r for r in rec if r is not None]
    ratios = [run["cost"] / clean[run["seed"]] for run in runs
              if run["ok"] and run["cost"] and clean.get(run["seed"])]  # fmt: skip
    vs_lock = [run["cost"] / lock[run["seed"]] for run in runs if run["ok"] and run["cost"]]
    faults: dict[str, int] = {}
    for run in runs:
        if not run["ok"]:
            faults[str(run["reason"])] = faults.get(str(run["reason"]), 0) + 1
    max_tau = max((run["max_torque"] or 0.0 for run in runs), default=0.0)
    wire_lim = wire_limit(runs, lim)
    return {
        "cell": cell.name, "runs": len(runs), "completed": sum(run["ok"] for run in runs),
        "faults": faults, "max_torque": max_tau, "torque_limit": lim,
        "wire_torque_limit": wire_lim,
        # a frame carries float32: the clipped torque may round up by half an ulp
        "within_limit": max_tau <= wire_lim * (1.0 + FLOAT32_EPS),
        "stalls": sum(run["stalls_done"] for run in runs),
        "recovered": len(got), "recovery_p50_s": _med(got),
        "recovery_max_s": max(got, default=None),
        "cost_ratio_p50": _med(ratios), "cost_ratio_max": max(ratios, default=None),
        "vs_lockstep_p50": _med(vs_lock), "vs_lockstep_max": max(vs_lock, default=None),
        "skipped": sum(run["skipped"] or 0 for run in runs),
        "coasted": sum(run["coasted"] or 0 for run in runs),
    }  # fmt: skip


def wire_limit(runs: list[dict[str, Any]], lim: float) -> float:
    """The torque limit in the units the torque frames carry (N·m at the motor behind a
    gearbox): the firmware's own figure from a run; ``lim`` (the wheel's) only when no
    run reported one (no hardware profile: the wire carries wheel torques)."""
    got = [run["wire_torque_limit"] for run in runs if run.get("wire_torque_limit")]
    return float(max(got)) if got else lim


def _f(x: float | None, fmt: str) -> str:
    return "—" if x is None else format(x, fmt)


def table(rows: list[dict[str, Any]]) -> str:
    head = ("| cell | completed | max abs τ / limit [N·m, wire] | recovered "
            "| recovery p50 / max [s] | cost / clean p50 / max | cost / lockstep p50 / max "
            "| skipped | coasted | faults |")  # fmt: skip
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        lines.append(
            f"| {r['cell']} | {r['completed']}/{r['runs']} | {r['max_torque']:.4g} / "
            f"{r['wire_torque_limit']:.4g} | {r['recovered']}/{r['stalls']} | "
            f"{_f(r['recovery_p50_s'], '.2f')} / {_f(r['recovery_max_s'], '.2f')} | "
            f"{_f(r['cost_ratio_p50'], '.3f')} / {_f(r['cost_ratio_max'], '.3f')} | "
            f"{_f(r['vs_lockstep_p50'], '.3f')} / {_f(r['vs_lockstep_max'], '.3f')} | "
            f"{r['skipped']} | {r['coasted']} | "
            f"{'; '.join(f'{n}× {k}' for k, n in r['faults'].items()) or '—'} |"
        )
    return "\n".join(lines)


def parse(argv: list[str] | None) -> argparse.Namespace:
    def many(kind: Any) -> Any:
        return lambda text: [kind(t) for t in text.split(",")]

    p = argparse.ArgumentParser(
        prog="python -m hil.faults.torture", description=__doc__.split("\n")[0]
    )
    p.add_argument("--periods", type=many(period), default=[0.05, 0.01], help="default 50ms,10ms")
    p.add_argument("--targets", type=many(str), default=["controller", "emulator"])
    p.add_argument("--stalls", type=many(duration), default=[0.05, 0.1, 0.2, 0.3],
                   help="freeze lengths (default 50ms,100ms,200ms,300ms)")  # fmt: skip
    p.add_argument("--every", type=duration, default=5.0, help="one stall every (default 5s)")
    p.add_argument("--runs", type=int, default=10, help="runs per cell (default 10)")
    p.add_argument("--seconds", type=float, default=60.0, help="run length (default 60)")
    p.add_argument("--mode", default="dual")
    p.add_argument("--torque-limit", type=float, default=None,
                   help="N·m (default: the hardware profile's)")  # fmt: skip
    p.add_argument("--no-lossy", dest="lossy", action="store_false",
                   help=f"leave out the lossy-bus cell ({LOSSY} at T = 50 ms)")  # fmt: skip
    p.add_argument(
        "--only",
        help="run only the cells whose name contains one of these "
        "comma-separated strings, e.g. 'T=50ms no stall,T=50ms controller 200ms'",
    )
    p.add_argument("--out", metavar="DIR", help="default runs/<time>-torture")
    args = p.parse_args(argv)
    bad = [t for t in args.targets if t not in ("controller", "emulator")]
    if args.torque_limit is None:
        from protocol.hardware import load_profile

        args.torque_limit = load_profile().torque_limit
    if bad or args.runs < 1 or not 0 < args.seconds <= 3600 or not 0 < args.torque_limit < 1e4:
        p.error("targets are controller|emulator; runs >= 1; 0 < seconds <= 3600; 0 < limit")
    if any(s >= args.every for s in args.stalls):
        p.error("every stall must be shorter than --every")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    root = Path(args.out or f"runs/{time.strftime('%Y%m%d-%H%M%S')}-torture")
    root.mkdir(parents=True, exist_ok=True)
    only = args.only.split(",") if args.only else None
    todo = [c for c in cells(args) if only is None or any(o in c.name for o in only)]
    clean: dict[float, dict[int, float]] = {}
    rows, runs_by_cell = [], {}
    for cell in sorted(todo, key=lambda c: c.target is not None or c.faults is not None):
        runs = []
        for i in range(args.runs):
            r = one_run(cell, i, args, root)
            runs.append(r)
            print(f"{cell.name} run {i}: ok={r['ok']} cost={_f(r['cost'], '.2f')} "
                  f"max|τ|={_f(r['max_torque'], '.1f')} rec={r['recovery_s']} "
                  f"{r['reason'] or ''}", file=sys.stderr, flush=True)  # fmt: skip
        if cell.target is None and cell.faults is None:
            clean[cell.period] = {r["seed"]: r["cost"] for r in runs if r["ok"] and r["cost"]}
        runs_by_cell[cell.name] = runs
        lock = {i: lockstep_cost(args, cell.period, i) for i in range(args.runs)}
        rows.append(summarise(cell, runs, clean.get(cell.period, {}), lock, args.torque_limit))
        report = {"schema": "dualcan.torture/1", "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                  "command": " ".join(["python -m hil.faults.torture", *(argv or sys.argv[1:])]),
                  "options": {k: v for k, v in vars(args).items()}, "cells": rows,
                  "runs": runs_by_cell}  # fmt: skip
        (root / "torture.json").write_text(strictjson.dumps(report) + "\n")
    print(table(rows))
    print(f"outputs: {root}/torture.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
