"""A campaign's rows and numbers: results.csv rows (hil.montecarlo.results), the
statistics of Table I (hil.montecarlo.stats) and the table (hil.montecarlo.report)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcruns import small_campaign

from hil.montecarlo.report import format_table_i
from hil.montecarlo.results import COLUMNS, Row, format_row
from hil.montecarlo.stats import PAPER_TABLE_I, summarise
from hil.montecarlo.trials import run_one


def _row(trial: int, mode: str, cost: float, diverged: bool = False) -> dict[str, str]:
    return format_row(
        {
            "trial": trial, "seed": trial, "mode": mode, "sweep_param": None,
            "sweep_value": None, "cost": cost, "capped": diverged, "diverged": diverged,
            "diverged_at": 7 if diverged else None, "final_error": 0.1, "max_torque": 3.0,
            "wall_time": 0.5, "cpu_time": 0.4, "fault": None,
        }
    )  # fmt: skip


def test_summary_sample_variance_and_capped_count() -> None:
    camp = small_campaign(trials=4)
    dual = [10.0, 11.0, 12.5, 9.0]
    hce = [12.0, 13.0, 9000.0, 10.0]
    rows = [_row(i, "dual", c) for i, c in enumerate(dual)]
    rows += [_row(i, "hce", c, diverged=(c > 1000)) for i, c in enumerate(hce)]
    s = summarise(camp, rows)
    d, h = s["modes"]["dual"], s["modes"]["hce"]
    assert d["variance"] == pytest.approx(np.var(dual, ddof=1))
    assert d["mean"] == pytest.approx(np.mean(dual))
    assert h["trials"] == 4 and h["diverged"] == 1 and h["capped"] == 1
    assert h["mean"] == pytest.approx(np.mean(hce))  # the diverged trial is kept
    assert h["mean_not_diverged"] == pytest.approx(np.mean([12.0, 13.0, 10.0]))
    p = h["paired_vs_dual"]
    assert p["n"] == 4 and p["other_lower_in"] == 4
    # four trials are fewer than an ordering needs (test_min_trials.py): no verdict
    assert s["checks"]["mean dual < hce"] is None and p["z"] is None
    assert "ddof = 1" in s["variance"]
    table = format_table_i(s["modes"], camp)
    assert "1602" in table and "6.20e+07" in table and "1/4" in table
    assert "ddof = 1" in table and "capped" in table
    assert PAPER_TABLE_I["dual"] == (362.0, 33.0)


def test_rows_round_trip_exactly(tmp_path: Path) -> None:
    spec = small_campaign(trials=1, seconds=1.0, modes=("dual",)).specs()[0]
    row = run_one(spec)
    assert tuple(row) == COLUMNS
    parsed = Row.parse(row)
    assert repr(parsed.cost) == row["cost"] and not parsed.diverged
