"""Whether a Monte Carlo campaign follows the paper's protocol, and a caveat if not.

The paper's Table I (§IV) is 100 trials of 3 minutes at T = 50 ms in the modes HCE,
cautious, dual and TNA. Our table prints the paper's figures beside ours; when the
campaign is not that protocol (fewer trials, shorter runs, other modes, another
scenario or settings changed by a config file or a sweep) the table says so, and
what differs, above the numbers.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

from hil.scenario import SCENARIOS

if TYPE_CHECKING:  # pragma: no cover
    from hil.montecarlo.campaign import Campaign

PAPER_TRIALS = 100
PAPER_SECONDS = 180.0
PAPER_T = 0.05
PAPER_MODES = ("hce", "cautious", "dual", "tna")


def _changed_fields(campaign: Campaign) -> list[str]:
    """Scenario fields that differ from the named scenario's (besides its duration)."""
    sc = campaign.scenario
    base = SCENARIOS.get(sc.name)
    if base is None:
        return []
    skip = {"seconds", "T", "name"}
    return [f.name for f in dataclasses.fields(sc)
            if f.name not in skip and getattr(sc, f.name) != getattr(base, f.name)]  # fmt: skip


def protocol_differences(campaign: Campaign) -> list[str]:
    """What in ``campaign`` differs from the paper's protocol, one phrase each."""
    sc = campaign.scenario
    out = []
    if campaign.trials != PAPER_TRIALS:
        out.append(f"{campaign.trials} trials, not {PAPER_TRIALS}")
    if sc.seconds != PAPER_SECONDS:
        out.append(f"{sc.seconds:g} s per trial, not {PAPER_SECONDS:g} s")
    if abs(sc.T - PAPER_T) > 1e-12:
        out.append(f"T = {sc.T * 1000:g} ms, not {PAPER_T * 1000:g} ms")
    if tuple(campaign.modes) != PAPER_MODES:
        out.append(f"modes {','.join(campaign.modes)}, not {','.join(PAPER_MODES)}")
    if sc.name != "paper":
        out.append(f"scenario '{sc.name}', not 'paper'")
    changed = _changed_fields(campaign)
    if changed:
        out.append(f"scenario settings changed: {', '.join(changed)}")
    if campaign.controller_overrides:
        out.append(
            f"controller settings changed: {', '.join(sorted(campaign.controller_overrides))}"
        )
    if campaign.sweep is not None:
        out.append(f"a sweep of {campaign.sweep.param}")
    return out


def caveat(campaign: Campaign) -> str | None:
    """Lines to print above a table that shows the paper's figures, or None."""
    diff = protocol_differences(campaign)
    if not diff:
        return None
    modes = ", ".join(m.upper() for m in PAPER_MODES)
    return (
        f"NOTE: not the paper's protocol ({'; '.join(diff)}). The paper's figures are for "
        f"{PAPER_TRIALS} trials x {PAPER_SECONDS:g} s in {modes}: compare orderings and "
        "ratios, not values."
    )
