"""The steps every Monte Carlo runner shares (a campaign, a design's cells): the code
version, a results file opened for appending, the progress bar, and submitting trials
to an executor and collecting them, Ctrl-C included."""

from __future__ import annotations

import csv
import subprocess
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, Future, as_completed, wait
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from hil.montecarlo.results import COLUMNS, row_key, sort_rows, write_results
from hil.montecarlo.trials import run_one

if TYPE_CHECKING:
    from tqdm import tqdm

    from hil.montecarlo.campaign import Campaign, TrialSpec

Key = tuple[str, int, str]
Job = TypeVar("Job")


def code_version() -> dict[str, Any]:
    """The git commit of the code that ran (and whether the tree had local changes)."""
    root = Path(__file__).resolve().parents[2]  # the repository: hil/montecarlo/ is two down
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "firmware", "plant_emulator", "hil"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": head or None, "dirty": bool(dirty)}


class ResultsFile:
    """One campaign's ``results.csv`` while it runs: the rows so far by key (those
    already in the folder first, the file rewritten sorted), new rows appended as they
    come, each flushed at once so a killed run keeps them; rewritten sorted at the end."""

    def __init__(self, path: Path, campaign: Campaign, existing: Sequence[dict[str, str]]) -> None:
        self.path = path
        self.campaign = campaign
        self.rows: dict[Key, dict[str, str]] = {}
        for r in existing:
            self.rows[row_key(r)] = r  # rows beyond --trials are kept in the file
        self.final: list[dict[str, str]] = []
        write_results(path, sort_rows(self.rows.values(), campaign))
        self._fh = path.open("a", newline="", encoding="utf-8")
        self._writer = csv.writer(self._fh, lineterminator="\n")

    def add(self, key: Key, row: dict[str, str]) -> None:
        self.rows[key] = row
        self._writer.writerow([row[c] for c in COLUMNS])
        self._fh.flush()

    def close(self) -> None:
        """Close the file, then rewrite it sorted (campaign order) into ``final``."""
        self._fh.close()
        self.final = sort_rows(self.rows.values(), self.campaign)
        write_results(self.path, self.final)


class Progress:
    """Each new row told to the progress bar on stderr (if ``enabled``) and to
    ``on_row``; with ``diverged`` (the count so far) the bar counts diverged trials."""

    def __init__(
        self,
        enabled: bool,
        total: int,
        initial: int,
        desc: str,
        on_row: Callable[[dict[str, str]], None] | None,
        diverged: int | None = None,
    ) -> None:
        self.bar: tqdm[Any] | None = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(
                total=total,
                initial=initial,
                desc=desc,
                unit="trial",
                file=sys.stderr,
                dynamic_ncols=True,
                smoothing=0.05,
            )
        self.on_row = on_row
        self.diverged = diverged

    def update(self, row: dict[str, str]) -> None:
        if self.diverged is not None and row["diverged"] == "true":
            self.diverged += 1
        if self.bar is not None:
            self.bar.update(1)
            if self.diverged:
                self.bar.set_postfix(diverged=self.diverged, refresh=False)
        if self.on_row is not None:
            self.on_row(row)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


@dataclass(frozen=True)
class Trials(Generic[Job]):
    """The trials to run: each job's spec, the results file its row goes to, and the
    line an executor's failure of it leaves in ``errors``."""

    pending: Sequence[Job]
    spec: Callable[[Job], TrialSpec]
    file: Callable[[Job], ResultsFile]
    failure: Callable[[Job, Exception], str]

    def recorded(self, job: Job) -> bool:
        return self.spec(job).key in self.file(job).rows


def _record(
    trials: Trials[Job],
    job: Job,
    fut: Future[dict[str, str]],
    progress: Progress,
    errors: list[str],
) -> None:
    """A finished trial's row into its results file (once), then to ``progress``."""
    if trials.recorded(job):
        return
    try:
        row = fut.result()
    except Exception as exc:  # the executor failed (e.g. a worker died)
        errors.append(trials.failure(job, exc))
        return
    trials.file(job).add(trials.spec(job).key, row)
    progress.update(row)


def run_trials(
    executor: Executor,
    trials: Trials[Job],
    progress: Progress,
    errors: list[str],
    *,
    grace: float,
    waiting: Callable[[int], None] | None = None,
) -> bool:
    """Submit every pending trial to ``executor``; record each as it finishes.

    On KeyboardInterrupt (Ctrl-C, or raised by ``on_row``) pending trials are
    cancelled and those already running (not yet recorded) are waited for, up to
    ``grace`` s (``waiting`` is told how many; a second Ctrl-C stops waiting), and
    recorded. True if interrupted.
    """
    futures: dict[Future[dict[str, str]], Job] = {}
    try:
        for job in trials.pending:
            futures[executor.submit(run_one, trials.spec(job))] = job
        for fut in as_completed(futures):
            _record(trials, futures[fut], fut, progress, errors)
    except KeyboardInterrupt:
        for f in futures:
            f.cancel()
        running = [f for f in futures if not f.cancelled() and not trials.recorded(futures[f])]
        if running:
            if waiting is not None:
                waiting(len(running))
            try:
                done, _ = wait(running, timeout=grace)
                for f in done:
                    if not f.cancelled():
                        _record(trials, futures[f], f, progress, errors)
            except KeyboardInterrupt:
                pass
        return True
    return False
