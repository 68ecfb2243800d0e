"""``dualcan jitter``'s verdict: a failed acceptance rule is exit 1 naming the rule
(README's exit-code table), and jitter.png says how each lateness was waited for
(ours: a sleep, then a busy-wait of the spin margin; cyclictest: a pure sleep)."""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.figure import Figure

from hil.cli.jitter import _acceptance_code
from hil.timing.compare import failed_rules
from hil.timing.plot import _lateness_axes


def _acceptance(**over: Any) -> dict[str, Any]:
    rule = {"rule": "our misses <= cyclictest's + 1", "ours": 3, "bound": 5, "holds": True}
    acc: dict[str, Any] = {
        "like_for_like": dict(rule),
        "events": dict(rule),
        "work_adjusted": dict(rule),
        "no_drift": True,
        "accounting_ok": True,
        "p99_ratio": 1.1,
        "p99_ratio_holds": True,
    }
    acc.update(over)
    return acc


def test_a_run_whose_rules_hold_exits_0(capsys) -> None:
    assert _acceptance_code({"acceptance": _acceptance()}) == 0
    acc = _acceptance(p99_ratio=None, p99_ratio_holds=None)
    no_cyclictest = {k: {**v, "holds": None} if isinstance(v, dict) else v for k, v in acc.items()}
    assert _acceptance_code({"acceptance": no_cyclictest}) == 0  # no verdict: nothing failed
    assert capsys.readouterr().err == ""


def test_a_failed_rule_exits_1_and_is_named(capsys) -> None:
    bad = {"rule": "our misses <= cyclictest missed-deadline equivalent + 1", "ours": 2334,
           "bound": 961, "holds": False}  # fmt: skip
    acc = _acceptance(like_for_like=bad, p99_ratio=2.5, p99_ratio_holds=False)
    assert [r.split(":")[0] for r in failed_rules(acc)] == [
        "like_for_like",
        "p99_ratio (ours/cyclictest 2.50 > target 2)",
    ]
    assert _acceptance_code({"acceptance": acc}) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("dualcan jitter: acceptance failed: like_for_like: 2334")
    assert "961" in err and "p99_ratio" in err and len(err.splitlines()) == 1
    assert _acceptance_code({"acceptance": _acceptance(accounting_ok=False)}) == 1
    assert "accounting" in capsys.readouterr().err


def test_the_lateness_panel_says_ours_busy_waits_and_cyclictest_sleeps() -> None:
    smp = {"lateness": np.array([10, 20, 5000.0]), "cyclictest_lateness": np.array([7e4, 8e4])}
    fig = Figure()
    ax = fig.subplots()
    _lateness_axes(ax, smp, 1000.0, "", spin_us=200.0)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("200-µs busy-wait" in x for x in labels), labels
    assert any(x.startswith("cyclictest: pure sleep") for x in labels), labels
    assert "not like with like" in ax.get_title()
    fig = Figure()
    ax = fig.subplots()
    _lateness_axes(ax, smp, 1000.0, "", spin_us=0.0)  # --spin-margin 0: like with like
    assert "not like with like" not in ax.get_title()
    assert any(x.startswith("ours: pure sleep") for x in
               (t.get_text() for t in ax.get_legend().get_texts()))  # fmt: skip


def test_a_loop_that_coasts_on_more_than_one_instant_in_a_hundred_fails(capsys) -> None:
    from hil.timing.compare import regular_samples_rule

    assert regular_samples_rule({"regular_share": 0.995})["holds"] is True
    assert regular_samples_rule({"regular_share": 0.99})["holds"] is True
    assert regular_samples_rule(None)["holds"] is None  # no instants: no verdict
    acc = _acceptance(regular_samples=regular_samples_rule({"regular_share": 0.9231}))
    assert failed_rules(acc) and failed_rules(acc)[0].startswith("regular_samples: 92.3 %")
    assert _acceptance_code({"acceptance": acc}) == 1
    assert "regular_samples" in capsys.readouterr().err
