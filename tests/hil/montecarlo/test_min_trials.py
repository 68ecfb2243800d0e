"""Statistics that say no more than the data: below the trials a statistic needs
(hil.montecarlo.stats: a variance 2, a paired z and the orderings of means 10, the
orderings of variances 11) the outputs print "n/a (needs ≥ N trials)", never a
verdict, and numpy warns of nothing. At and above the minimum the verdicts are back.
Synthetic rows: no trial is run."""

from __future__ import annotations

import contextlib
import warnings

import numpy as np

from hil.montecarlo.campaign import Campaign, parse_sweep
from hil.montecarlo.design_report import format_design_table
from hil.montecarlo.design_stats import cell_orderings
from hil.montecarlo.report import format_report
from hil.montecarlo.results import format_row
from hil.montecarlo.stats import MIN_TRIALS_VARIANCE, MIN_TRIALS_Z, summarise
from hil.scenario import get_scenario

MODES = ("hce", "cautious", "dual", "tna")
#: per-mode cost scale: dual lowest with the smallest spread, HCE's spread 100x dual's
LEVEL = {"hce": (500.0, 100.0), "cautious": (400.0, 5.0), "dual": (300.0, 1.0), "tna": (450.0, 5.0)}


def _rows(trials: int, sweep_value: float | None = None) -> list[dict[str, str]]:
    rng = np.random.default_rng(1)
    rows = []
    for i in range(trials):
        z = rng.normal()
        for m in MODES:
            mean, sd = LEVEL[m]
            rows.append(
                format_row(
                    {
                        "trial": i, "seed": i, "mode": m,
                        "sweep_param": "eps_sigma" if sweep_value is not None else None,
                        "sweep_value": sweep_value, "cost": mean + sd * (z + 0.3 * rng.normal()),
                        "capped": False, "diverged": False, "diverged_at": None,
                        "final_error": 0.1, "max_torque": 3.0, "wall_time": 0.5,
                        "cpu_time": 0.4, "fault": None,
                    }
                )
            )  # fmt: skip
    return rows


def _campaign(trials: int, sweep: str | None = None) -> Campaign:
    return Campaign(
        scenario=get_scenario("paper", seconds=5.0),
        trials=trials,
        sweep=parse_sweep(sweep) if sweep else None,
    )


def test_one_trial_gives_no_verdict_no_nan_and_no_warning() -> None:
    camp = _campaign(1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's "Degrees of freedom <= 0" would raise
        s = summarise(camp, _rows(1))
        text = format_report(s, camp)
    assert all(v is None for v in s["checks"].values())
    verdicts = text.split("The paper's orderings on our numbers:")[1]
    assert "NO" not in verdicts and "yes" not in verdicts and "nan" not in text
    assert "n/a (needs ≥ 10 trials)" in text and "n/a (needs ≥ 11 trials)" in text
    assert "n/a (needs ≥ 2 trials)" in text  # the variance row


def test_a_sweep_of_two_trials_prints_no_paired_z() -> None:
    camp = _campaign(2, "eps_sigma=0.01,0.05")
    rows = _rows(2, 0.01) + _rows(2, 0.05)
    s = summarise(camp, rows)
    for v in s["sweep"]["values"]:
        assert v["modes"]["hce"]["paired_vs_dual"]["z"] is None
        assert all(ok is None for ok in v["checks"].values())
    text = format_report(s, camp)
    assert "z (paired)           n/a (needs ≥ 10 trials)" in text
    for line in (x for x in text.splitlines() if x.startswith("paper's orderings:")):
        assert ": yes" not in line and ": no," not in line and line.endswith("trials)"), line


def test_at_the_minimum_the_verdicts_are_back() -> None:
    n = max(MIN_TRIALS_Z, MIN_TRIALS_VARIANCE)
    camp = _campaign(n)
    s = summarise(camp, _rows(n))
    assert s["checks"]["mean dual < hce"] is True
    assert s["checks"]["variance hce >= 10 x dual"] is True
    assert s["modes"]["hce"]["paired_vs_dual"]["z"] > 2
    text = format_report(s, camp)
    assert "n/a" not in text and "yes" in text
    # one trial fewer than the variance orderings need: those alone are n/a
    s = summarise(_campaign(MIN_TRIALS_VARIANCE - 1), _rows(MIN_TRIALS_VARIANCE - 1))
    assert s["checks"]["mean dual < hce"] is True
    assert s["checks"]["variance hce >= 10 x dual"] is None


def test_a_designs_cell_gives_no_verdict_below_the_minimum() -> None:
    rng = np.random.default_rng(2)
    for n, judged in ((1, False), (2, False), (MIN_TRIALS_VARIANCE, True)):
        costs = np.array([[LEVEL[m][0] + LEVEL[m][1] * rng.normal() for m in MODES]
                          for _ in range(n)])  # fmt: skip
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            o = cell_orderings(costs, MODES)
        for name, v in o["orderings"].items():
            assert (v["holds"] is not None) is judged, (n, name, v)
            assert bool(np.isfinite(v["z"])) is judged, (n, name, v)


def test_the_design_table_says_n_a_not_no() -> None:
    costs = np.array([[LEVEL[m][0] for m in MODES]])
    cell = {
        **cell_orderings(costs, MODES),
        "cell": "--",
        "levels": {},
        "diverged": dict.fromkeys(MODES, 0),
        "max_torque": dict.fromkeys(MODES, 3.0),
    }
    summary = {
        "design": {"design": {"name": "x", "factors": [{"name": "a", "low_label": "lo",
                   "high_label": "hi"}]}, "base_scenario": {"name": "paper", "seconds": 1.0},
                   "trials": 1, "modes": list(MODES)},
        "resolution": None,
        "cells": [cell],
        "main_effects": {"a": {m: {"effect": float("nan"), "z": float("nan")}
                               for m in ("cautious", "tna", "hce")}},
    }  # fmt: skip
    text = format_design_table(summary)
    assert " NO " not in text and "nan" not in text
    assert "n/a (needs ≥ 10 trials)" in text and "n/a (needs ≥ 11 trials)" in text
    assert "main effects: n/a (needs ≥ 2 trials)" in text


def test_the_help_states_the_minimums(capsys) -> None:
    from hil.cli import main

    with contextlib.suppress(SystemExit):
        main(["montecarlo", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "paired z and the orderings of means 10" in out
    assert "orderings of variances 11" in out
