"""Running a design: every cell's missing trials on one executor, trial-major across
cells, each cell's folder left as :func:`hil.montecarlo.campaign_run.run_campaign`
would leave it for that cell's campaign alone."""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.montecarlo.campaign import TrialSpec
from hil.montecarlo.campaign_run import prepare_out, write_campaign_json
from hil.montecarlo.design import DESIGN, DesignRun, cell_id
from hil.montecarlo.results import RESULTS
from hil.montecarlo.runner import Progress, ResultsFile, Trials, code_version, run_trials
from protocol import strictjson
from protocol.configtools import ConfigError


@dataclass
class DesignResult:
    """What :func:`run_design` did: every cell's rows (sorted as its results.csv)."""

    rows: dict[str, list[dict[str, str]]]
    total: int
    new: int
    complete: bool
    interrupted: bool
    wall_time: float
    errors: list[str] = field(default_factory=list)


def _prepare(run: DesignRun, out: Path, resume: bool) -> None:
    path = out / DESIGN
    if resume:
        if not path.exists():
            raise ConfigError(f"--resume: {out} has no {DESIGN}; nothing to resume")
        # read back through DesignRun: a field added since the design was saved
        # takes its default, as the code that ran it had it
        raw = json.loads(path.read_text(encoding="utf-8"))
        saved = DesignRun.from_json(raw).to_json()
        mine = run.to_json()
        diff = sorted(k for k in mine if k != "trials" and saved.get(k) != mine[k])
        if diff:
            raise ConfigError(f"--resume: {out} holds a different design (differs in: {diff})")
        version = _kept_version(out, raw.get("code"))
    elif path.exists():
        raise ConfigError(f"--out: {out} already holds a design; use --resume or a new folder")
    else:
        version = code_version()
    out.mkdir(parents=True, exist_ok=True)
    data = {**run.to_json(), "code": version}
    path.write_text(strictjson.dumps(data) + "\n", encoding="utf-8")


def _kept_version(where: Path, saved: Any) -> Any:
    """The code version a resumed folder started with (kept, as a resumed campaign keeps
    it), with a warning if the code has changed since."""
    now = code_version()
    if saved and saved != now:
        print(
            f"dualcan montecarlo: warning: {where} was started with code {saved}, now {now}; "
            "resumed trials may not be comparable",
            file=sys.stderr,
        )
    return saved or now


def _open_cells(run: DesignRun, out: Path, resume: bool) -> dict[str, ResultsFile]:
    """Every cell's folder prepared (its campaign.json, its rows so far), by cell id;
    a resumed cell keeps the code version it started with."""
    files, fresh = {}, code_version()
    for c in run.cells:
        cid, camp = cell_id(c), run.campaign(c)
        cdir = out / "cells" / cid
        cpath = cdir / "campaign.json"
        again = resume and cpath.exists()
        saved = json.loads(cpath.read_text(encoding="utf-8")).get("code") if again else None
        existing, _ = prepare_out(cdir, camp, again)
        write_campaign_json(cdir, camp, {"code": saved or fresh})
        files[cid] = ResultsFile(cdir / RESULTS, camp, existing)
    return files


def run_design(
    run: DesignRun,
    out: str | Path,
    executor: Executor,
    *,
    resume: bool = False,
    progress: bool = True,
    on_row: Callable[[dict[str, str]], None] | None = None,
    grace: float = 120.0,
) -> DesignResult:
    """Run every cell's missing trials on one executor, trial-major across cells.

    Each cell's folder gets the files :func:`hil.montecarlo.campaign_run.run_campaign`
    would write for its campaign; on KeyboardInterrupt pending trials are cancelled,
    running ones kept (up to ``grace`` s), and ``resume=True`` continues.
    """
    out = Path(out)
    _prepare(run, out, resume)
    files = _open_cells(run, out, resume)
    specs = {cid: f.campaign.specs() for cid, f in files.items()}
    n_var = len(next(iter(files.values())).campaign.variants())
    pending: list[tuple[str, TrialSpec]] = [
        (cid, s)
        for i in range(run.trials)
        for cid in files
        for s in specs[cid][i * n_var : (i + 1) * n_var]
        if s.key not in files[cid].rows
    ]
    total = sum(len(s) for s in specs.values())
    bar = Progress(progress, total, total - len(pending), "design", on_row)
    errors: list[str] = []
    t0 = time.perf_counter()
    trials = Trials(pending, lambda j: j[1], lambda j: files[j[0]], _failure)
    try:
        interrupted = run_trials(executor, trials, bar, errors, grace=grace)
    finally:
        for f in files.values():
            f.close()
        bar.close()
    done_keys = sum(1 for cid in files for s in specs[cid] if s.key in files[cid].rows)
    return DesignResult(
        rows={cid: f.final for cid, f in files.items()},
        total=total,
        new=sum(1 for cid, s in pending if s.key in files[cid].rows),
        complete=done_keys == total,
        interrupted=interrupted,
        wall_time=time.perf_counter() - t0,
        errors=errors,
    )


def _failure(job: tuple[str, TrialSpec], exc: Exception) -> str:
    cid, spec = job
    return f"cell {cid} trial {spec.trial} {spec.mode}: {exc!r}"
