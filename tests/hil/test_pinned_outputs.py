"""What the tool computes and sends is pinned (tests/golden/README.md): a Monte Carlo
``results.csv``, a lockstep run's frames and the replay verdict on them, as recorded
before ``hil/`` was split into rooms. A refactoring that changes one of them is not one.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

from support import ROOT, child_env

GOLDEN = ROOT / "tests" / "golden"
TIMING_COLUMNS = ("wall_time", "cpu_time")  # how long a trial took, not what it computed
#: Frames timed by the wall clock, not by the exchange: the axes' heartbeats (every
#: 100 ms of wall time, so their count follows the run's duration) and Controller_Timing
#: (the loop's measured lateness and compute time).
WALL_CLOCK_IDS = ("001", "021", "204")


def _dualcan(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    r = subprocess.run(
        [sys.executable, "-m", "hil", *args],
        cwd=ROOT, env=child_env(), capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    return r


def _results(path: Path) -> list[dict[str, str]]:
    rows = list(csv.DictReader(path.open(newline="")))
    for row in rows:
        for c in TIMING_COLUMNS:
            row.pop(c, None)
    return rows


def frames_by_id(can_log: Path) -> dict[str, list[str]]:
    """Payloads of a candump-style ``can.log``, per arbitration id, in the sender's order."""
    by: dict[str, list[str]] = {}
    for line in can_log.read_text().splitlines():
        arb, data = line.split()[2].split("#")
        by.setdefault(arb, []).append(data)
    return by


def _golden_frames() -> dict[str, list[str]]:
    lines = (GOLDEN / "lockstep-20s-frames.txt").read_text().splitlines()
    assert lines[0].startswith("#")
    return {arb: rest.split() for arb, rest in (ln.split(" ", 1) for ln in lines[1:])}


def test_montecarlo_results_are_pinned(tmp_path: Path) -> None:
    out = tmp_path / "mc"
    _dualcan("montecarlo", "--trials", "6", "--seconds", "60", "--out", str(out),
             "--no-plots", "--no-progress")  # fmt: skip
    got, want = _results(out / "results.csv"), _results(GOLDEN / "montecarlo-6x60s.csv")
    assert len(got) == len(want) == 24
    for g, w in zip(got, want, strict=True):
        assert g == w  # every column but the timing ones, as text: bit for bit


def test_lockstep_frames_and_replay_verdict_are_pinned(tmp_path: Path) -> None:
    out = tmp_path / "run"
    _dualcan("run", "--seconds", "20", "--out", str(out), "--no-progress", "--no-mcap")
    got, want = frames_by_id(out / "can.log"), _golden_frames()
    assert sorted(got) == sorted(want)
    for arb in sorted(set(want) - set(WALL_CLOCK_IDS)):
        assert got[arb] == want[arb], f"frames of id {arb} differ"
    verdict = json.loads(_dualcan("replay", "--json", str(out / "can.log")).stdout)
    assert verdict.pop("log") == str(out / "can.log")
    assert verdict.pop("frames") == sum(len(v) for v in got.values())  # heartbeats vary
    assert verdict == json.loads((GOLDEN / "replay-lockstep-20s.json").read_text())


def test_the_frame_pin_has_teeth(tmp_path: Path) -> None:
    """One changed payload byte, or one frame more, is seen."""
    log = tmp_path / "can.log"
    log.write_text("(1.0) c 001#00 R\n(1.1) c 009#0102 R\n(1.2) c 001#01 R\n")
    assert frames_by_id(log) == {"001": ["00", "01"], "009": ["0102"]}
    log.write_text("(1.0) c 001#00 R\n(1.1) c 009#0102 R\n(1.2) c 001#02 R\n")
    assert frames_by_id(log) != {"001": ["00", "01"], "009": ["0102"]}
