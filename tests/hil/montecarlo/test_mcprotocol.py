"""The Monte Carlo table says when its protocol is not the paper's, and what differs."""

from __future__ import annotations

from hil.montecarlo.campaign import Campaign, parse_sweep
from hil.montecarlo.protocol import caveat, protocol_differences
from hil.montecarlo.report import format_table_i
from hil.scenario import get_scenario


def _modes(*names: str) -> dict[str, dict[str, object]]:
    return {
        m: {"mean": 400.0, "variance": 30.0, "capped": 0, "trials": 4, "faults": 0, "errors": 0}
        for m in names
    }


def test_the_papers_protocol_has_no_caveat() -> None:
    camp = Campaign(scenario=get_scenario("paper"))
    assert protocol_differences(camp) == [] and caveat(camp) is None
    table = format_table_i(_modes("hce", "cautious", "dual", "tna"), camp)
    assert "NOTE" not in table


def test_a_small_campaign_says_what_differs_above_the_numbers() -> None:
    camp = Campaign(scenario=get_scenario("paper", seconds=60), trials=4, modes=("hce", "dual"))
    assert protocol_differences(camp) == [
        "4 trials, not 100",
        "60 s per trial, not 180 s",
        "modes hce,dual, not hce,cautious,dual,tna",
    ]
    table = format_table_i(_modes("hce", "dual"), camp)
    head, _, body = table.partition("Mean cost")
    assert "NOTE: not the paper's protocol (4 trials, not 100; 60 s per trial" in " ".join(
        head.split()
    )
    assert "1602" in body  # the paper's figures are still shown, with the caveat


def test_other_scenarios_settings_and_sweeps_are_named() -> None:
    circle = Campaign(scenario=get_scenario("circle"))
    assert protocol_differences(circle) == ["scenario 'circle', not 'paper'"]
    noisy = Campaign(scenario=get_scenario("paper", eps_sigma=0.01, T=0.02),
                     controller_overrides={"torque_limit": 5.0})  # fmt: skip
    assert protocol_differences(noisy) == [
        "T = 20 ms, not 50 ms",
        "scenario settings changed: eps_sigma",
        "controller settings changed: torque_limit",
    ]
    swept = Campaign(scenario=get_scenario("paper"), sweep=parse_sweep("eps_sigma=0.01,0.02"))
    assert protocol_differences(swept) == ["a sweep of eps_sigma"]
