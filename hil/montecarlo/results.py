"""``results.csv``: one row per (trial, variant) as strings, exactly as written, and
the file read back (an older layout and a torn last line too), sorted and rewritten."""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.montecarlo.campaign import fmt_value
from protocol.configtools import ConfigError

if TYPE_CHECKING:
    from hil.montecarlo.campaign import Campaign

COLUMNS: tuple[str, ...] = (
    "trial",
    "seed",
    "mode",
    "sweep_param",
    "sweep_value",
    "cost",
    "capped",
    "diverged",
    "diverged_at",
    "final_error",
    "max_torque",
    "wall_time",
    "cpu_time",
    "fault",
)
#: The first layout (before ``cpu_time``), still read: its cpu_time reads as NaN.
_COLUMNS_V1 = tuple(c for c in COLUMNS if c != "cpu_time")
RESULTS = "results.csv"


def format_row(values: Mapping[str, Any]) -> dict[str, str]:
    """One results row as strings: floats by ``repr`` (exact round trip), None as ''."""
    out: dict[str, str] = {}
    for col in COLUMNS:
        v = values[col]
        if v is None:
            out[col] = ""
        elif isinstance(v, bool):
            out[col] = "true" if v else "false"
        elif isinstance(v, float):
            out[col] = repr(v)
        else:
            out[col] = str(v)
    out["sweep_value"] = fmt_value(values["sweep_value"])
    return out


@dataclass
class Row:
    """A parsed results row."""

    trial: int
    seed: int
    mode: str
    sweep_value: float | None
    cost: float
    capped: bool
    diverged: bool
    diverged_at: int | None
    final_error: float
    max_torque: float
    wall_time: float
    cpu_time: float
    fault: str | None

    @classmethod
    def parse(cls, r: Mapping[str, str]) -> Row:
        return cls(
            trial=int(r["trial"]),
            seed=int(r["seed"]),
            mode=r["mode"],
            sweep_value=float(r["sweep_value"]) if r["sweep_value"] else None,
            cost=float(r["cost"]),
            capped=r["capped"] == "true",
            diverged=r["diverged"] == "true",
            diverged_at=int(r["diverged_at"]) if r["diverged_at"] else None,
            final_error=float(r["final_error"]),
            max_torque=float(r["max_torque"]),
            wall_time=float(r["wall_time"]),
            cpu_time=float(r["cpu_time"] or "nan"),
            fault=r["fault"] or None,
        )

    @property
    def error(self) -> bool:
        return bool(self.fault and self.fault.startswith("exception:"))


# ------------------------------------------------------------------ results file
def read_results(path: Path) -> tuple[list[dict[str, str]], int]:
    """Rows of a results file and the number of malformed lines skipped (a torn last line)."""
    if not path.exists():
        return [], 0
    rows: list[dict[str, str]] = []
    bad = 0
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            return [], 0
        cols = tuple(header)
        if cols not in (COLUMNS, _COLUMNS_V1):
            raise ConfigError(f"{path}: not a dualcan montecarlo results file (header {header})")
        for rec in reader:
            if len(rec) != len(cols):
                bad += 1
                continue
            row = {c: "" for c in COLUMNS} | dict(zip(cols, rec))
            try:
                Row.parse(row)
            except ValueError:
                bad += 1
                continue
            rows.append(row)
    return rows, bad


def row_key(row: Mapping[str, str]) -> tuple[str, int, str]:
    return (row["sweep_value"], int(row["trial"]), row["mode"])


def sort_rows(rows: Iterable[dict[str, str]], campaign: Campaign) -> list[dict[str, str]]:
    """Rows in campaign order: sweep value, trial, mode (the order of ``variants``)."""
    order = {(fmt_value(v), m): i for i, (m, v) in enumerate(campaign.variants())}
    big = len(order)

    def k(r: dict[str, str]) -> tuple[int, int, int, str, str]:
        vi = order.get((r["sweep_value"], r["mode"]), big)
        # sweep value's position first, then trial, then mode's position
        sv = [i for (s, _), i in order.items() if s == r["sweep_value"]]
        return (min(sv) if sv else big, int(r["trial"]), vi, r["sweep_value"], r["mode"])

    return sorted(rows, key=k)


def write_results(path: Path, rows: Sequence[Mapping[str, str]]) -> None:
    """Write the whole results file atomically (temporary file, then rename)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow([r[c] for c in COLUMNS])
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(buf.getvalue(), encoding="utf-8")
    os.replace(tmp, path)
