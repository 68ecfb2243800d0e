"""Scenarios of docs/reproduction.md: ``paper`` unchanged, ``paper-literal`` as written."""

from __future__ import annotations

from hil.trial import run_trial

#: Costs of trial seed 3 (180 s) in the ``paper`` scenario, computed on the code before
#: the ``paper-literal`` scenario was added: ``paper`` must stay bit for bit.
PAPER_SEED3_COST = {"dual": 67.44407015140605, "tna": 67.8502262564418}


def test_paper_scenario_cost_is_pinned() -> None:
    for mode, cost in PAPER_SEED3_COST.items():
        assert run_trial(mode, seed=3, scenario="paper").cost == cost  # type: ignore[arg-type]
