"""The files a campaign leaves beside its results: ``table1.txt``, ``summary.json``
(JSON-safe: no NaN) and the figures; a partial summary for an unfinished one."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hil.montecarlo.campaign import Campaign
from hil.montecarlo.report import format_report
from hil.montecarlo.stats import summarise
from protocol import strictjson


def dump_json(summary: dict[str, Any]) -> str:
    """A summary as the JSON text written: strict JSON, a non-finite value as null and
    named under ``non_finite`` (:mod:`protocol.strictjson`), others by ``str``."""
    return strictjson.dumps(summary) + "\n"


def write_outputs(
    camp: Campaign,
    out: Path,
    rows: list[dict[str, str]],
    plots: bool,
    timing: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """summary.json, table1.txt and (with ``plots``) the PNGs; returns the summary.

    A finished campaign's summary ends with ``complete`` and, given, ``timing``.
    """
    from hil.montecarlo.figures import make_plots

    summary = summarise(camp, rows)
    report = format_report(summary, camp)
    (out / "table1.txt").write_text(report + "\n", encoding="utf-8")
    summary["report"] = report.splitlines()
    if plots:
        summary["plots"] = make_plots(camp, out, rows, summary)
    summary["complete"] = True
    if timing is not None:
        summary["timing"] = timing
    (out / "summary.json").write_text(dump_json(summary))
    return summary


def write_partial_summary(camp: Campaign, out: Path, rows: list[dict[str, str]]) -> None:
    """summary.json of an interrupted or incomplete campaign (``complete`` false)."""
    partial = summarise(camp, rows)
    partial["complete"] = False
    (out / "summary.json").write_text(dump_json(partial))
