"""Small campaigns and designs for the Monte Carlo tests, and what they compare."""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path

from hil.montecarlo.campaign import Campaign
from hil.montecarlo.design import Design, DesignRun, Factor
from hil.scenario import get_scenario


def small_campaign(trials: int = 2, seconds: float = 5.0, **kw: object) -> Campaign:
    """A campaign of the default scenario, short."""
    return Campaign(scenario=get_scenario("paper", seconds=seconds), trials=trials, **kw)  # type: ignore[arg-type]


def tiny_design(trials: int = 2, seconds: float = 2.0) -> DesignRun:
    """A 2² design (velocity noise, TNA's friction knowledge) of dual and TNA."""
    design = Design(
        name="tiny",
        factors=(
            Factor("eps", {"eps_sigma": 0.01}, {"eps_sigma": 0.05}),
            Factor("tna_friction", {"tna_friction": False}, {"tna_friction": True}),
        ),
    )
    base = get_scenario("paper-literal", seconds=seconds)
    return DesignRun(design=design, base=base, trials=trials, modes=("dual", "tna"))


def strip_wall(path: Path) -> list[list[str]]:
    """The results file without the measured columns (wall_time, cpu_time)."""
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    keep = [i for i, c in enumerate(rows[0]) if c not in ("wall_time", "cpu_time")]
    return [[r[i] for i in keep] for r in rows]


def stop_after(n: int) -> Callable[[dict[str, str]], None]:
    """An ``on_row`` that raises KeyboardInterrupt (as Ctrl-C does) at the n-th row."""
    seen: list[dict[str, str]] = []

    def on_row(row: dict[str, str]) -> None:
        seen.append(row)
        if len(seen) == n:
            raise KeyboardInterrupt

    return on_row
