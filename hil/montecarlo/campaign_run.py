"""Running a campaign: its folder made or checked for a resume, its missing trials run
on an executor, every finished one kept (Ctrl-C too), ``results.csv`` left sorted."""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Executor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.montecarlo.campaign import CAMPAIGN, Campaign, TrialSpec
from hil.montecarlo.results import RESULTS, read_results
from hil.montecarlo.runner import Progress, ResultsFile, Trials, code_version, run_trials
from protocol import strictjson
from protocol.configtools import ConfigError


@dataclass
class CampaignRun:
    """What :func:`run_campaign` did."""

    rows: list[dict[str, str]]
    total: int
    new: int
    complete: bool
    interrupted: bool
    wall_time: float
    skipped_lines: int = 0
    errors: list[str] = field(default_factory=list)


def prepare_out(out: Path, campaign: Campaign, resume: bool) -> tuple[list[dict[str, str]], int]:
    """Create or check the output folder; the rows already there and torn lines skipped."""
    cpath, rpath = out / CAMPAIGN, out / RESULTS
    if resume:
        if not cpath.exists():
            raise ConfigError(f"--resume: {out} has no {CAMPAIGN}; nothing to resume")
        saved = Campaign.from_json(json.loads(cpath.read_text(encoding="utf-8")))
        if saved.identity() != campaign.identity():
            a, b = saved.identity(), campaign.identity()
            diff = sorted(k for k in a if a[k] != b.get(k))
            raise ConfigError(
                f"--resume: {out} holds a different campaign (differs in: {', '.join(diff)})"
            )
        return read_results(rpath)
    if rpath.exists() or cpath.exists():
        raise ConfigError(
            f"--out: {out} already holds a campaign; use --resume to continue it or a new folder"
        )
    out.mkdir(parents=True, exist_ok=True)
    return [], 0


def write_campaign_json(out: Path, campaign: Campaign, extra: Mapping[str, Any]) -> None:
    data = {**campaign.to_json(), **extra}
    (out / CAMPAIGN).write_text(strictjson.dumps(data) + "\n", encoding="utf-8")


def _start(out: Path, campaign: Campaign, resume: bool) -> tuple[list[dict[str, str]], int]:
    """The folder prepared and ``campaign.json`` written (keeping a resumed campaign's
    code version, with a warning if the code changed); the rows already there."""
    existing, skipped = prepare_out(out, campaign, resume)
    saved_json: dict[str, Any] = {}
    if resume and (out / CAMPAIGN).exists():
        saved_json = json.loads((out / CAMPAIGN).read_text(encoding="utf-8"))
    version = code_version()
    if resume and saved_json.get("code") and saved_json["code"] != version:
        print(
            f"dualcan montecarlo: warning: {out} was started with code {saved_json['code']}, "
            f"now {version}; resumed trials may not be comparable",
            file=sys.stderr,
        )
    write_campaign_json(out, campaign, {"code": saved_json.get("code", version)})
    return existing, skipped


def _waiting(n: int) -> None:
    print(
        f"\ndualcan montecarlo: interrupted; waiting for {n} running "
        "trial(s) to finish (Ctrl-C again to drop them)",
        file=sys.stderr,
    )


def run_campaign(
    campaign: Campaign,
    out: str | Path,
    executor: Executor,
    *,
    resume: bool = False,
    progress: bool = True,
    on_row: Callable[[dict[str, str]], None] | None = None,
    grace: float = 120.0,
) -> CampaignRun:
    """Run the campaign's missing trials on ``executor``; keep every finished one.

    Rows are appended to ``results.csv`` as they finish. On KeyboardInterrupt
    (Ctrl-C, or raised by ``on_row``) pending trials are cancelled, trials
    already running are waited for (up to ``grace`` s; a second Ctrl-C stops
    waiting) and kept, and the file is rewritten sorted: ``--resume`` continues.
    """
    out = Path(out)
    existing, skipped = _start(out, campaign, resume)
    specs = campaign.specs()
    wanted = {s.key for s in specs}
    results = ResultsFile(out / RESULTS, campaign, existing)
    rows = results.rows
    pending = [s for s in specs if s.key not in rows]
    done_before = sum(1 for k in rows if k in wanted)
    n_div = sum(1 for r in rows.values() if r["diverged"] == "true")
    bar = Progress(progress, len(specs), done_before, "montecarlo", on_row, diverged=n_div)
    errors: list[str] = []
    t0 = time.perf_counter()
    trials = Trials(pending, _spec, lambda _: results, _failure)
    try:
        interrupted = run_trials(executor, trials, bar, errors, grace=grace, waiting=_waiting)
    finally:
        results.close()
        bar.close()
    return CampaignRun(
        rows=results.final,
        total=len(specs),
        new=sum(1 for s in pending if s.key in rows),
        complete=all(s.key in rows for s in specs),
        interrupted=interrupted,
        wall_time=time.perf_counter() - t0,
        skipped_lines=skipped,
        errors=errors,
    )


def _spec(spec: TrialSpec) -> TrialSpec:
    return spec


def _failure(spec: TrialSpec, exc: Exception) -> str:
    return f"trial {spec.trial} {spec.mode}: {type(exc).__name__}: {exc}"
