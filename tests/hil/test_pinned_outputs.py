"""What the tool computes and sends is pinned (tests/golden/README.md): a Monte Carlo
``results.csv``, a lockstep run's frames and the replay verdict on them. A refactoring
that changes one of them is not one.

The files were written on one machine and are read on any: numbers compare within the
tolerances of tests/pins.py (argued there, measured across CPU kernels), everything
else as text. The replay verdict compares two computations on this machine, so it is
exact.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

from pins import (
    CLOSED_LOOP_ATOL_M,
    CLOSED_LOOP_RTOL,
    PIN_RTOL,
    close_to_pin,
    signals_close,
    wire_tolerance,
)
from support import ROOT, child_env

from protocol import codec, frametable

GOLDEN = ROOT / "tests" / "golden"
TIMING_COLUMNS = ("wall_time", "cpu_time")  # how long a trial took, not what it computed
#: float64 results of a trial, compared within the pin's tolerance (tests/pins.py)
FLOAT_COLUMNS = {
    "cost": (CLOSED_LOOP_RTOL, 0.0),
    "final_error": (0.0, CLOSED_LOOP_ATOL_M),
    "max_torque": (PIN_RTOL, 0.0),
}
#: Frames timed by the wall clock, not by the exchange: the axes' heartbeats (every
#: 100 ms of wall time, so their count follows the run's duration) and Controller_Timing
#: (the loop's measured lateness and compute time).
WALL_CLOCK_IDS = ("001", "021", "204")
#: The axes' encoder estimates: the lockstep exchange's pair per step, and the cyclic
#: stream while the robot does not step (IDLE before closed loop and after the run,
#: every 10 ms of wall time). Those repeat the reading of the instant the robot stands
#: at (step 0, the last step: no noise is drawn again), so collapsing consecutive
#: repeats leaves exactly the exchange (two steps never read alike: velocity noise).
ENCODER_IDS = ("009", "029")
#: Controller_Status: one per step of the exchange (its cycle count rising), and while the
#: firmware waits (the start-up handshake) the same status every 100 ms of wall time, so
#: their number follows how long the handshake took: consecutive repeats collapse too.
STATUS_IDS = ("201",)


def exchange(payloads: list[str]) -> list[str]:
    """An encoder id's payloads without the wall-clock repeats of one instant."""
    return [p for i, p in enumerate(payloads) if i == 0 or p != payloads[i - 1]]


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
        assert results_differ(g, w) == [], (g, w)


def results_differ(got: dict[str, str], want: dict[str, str]) -> list[str]:
    """The columns of one results.csv row that differ: the float results beyond the
    pin's tolerance, every other column (seed, mode, flags, fault) as text."""
    if set(got) != set(want):
        return sorted(set(got) ^ set(want))
    bad = []
    for col, w in want.items():
        g = got[col]
        if col in FLOAT_COLUMNS and g and w:
            rtol, atol = FLOAT_COLUMNS[col]
            if not close_to_pin(float(g), float(w), rtol, atol):
                bad.append(col)
        elif g != w:
            bad.append(col)
    return bad


def frames_differ(got: list[str], want: list[str], arb: str) -> str | None:
    """Why one id's payloads differ from the pinned ones, or None: the same count,
    each payload decoded with wmr.dbc and every signal within its wire tolerance
    (tests/pins.py); payloads of an id the DBC does not define compare as text."""
    if len(got) != len(want):
        return f"{len(got)} frames, pinned {len(want)}"
    db = frametable.load_dbc()
    try:
        frame = db.get_message_by_frame_id(int(arb, 16))
    except KeyError:
        return None if got == want else "payloads differ (id not in wmr.dbc)"
    tol = {s.name: wire_tolerance(s.name, s.is_float, s.scale) for s in frame.signals}
    for i, (g, w) in enumerate(zip(got, want, strict=True)):
        if len(g) != len(w):
            return f"frame {i}: length {len(g) // 2}, pinned {len(w) // 2}"
        if g == w:
            continue
        if "R" in (g, w):  # a remote request (candump's R): no payload to decode
            return f"frame {i}: {g} against pinned {w}"
        dg = frame.decode(bytes.fromhex(g), decode_choices=False, scaling=True)
        dw = frame.decode(bytes.fromhex(w), decode_choices=False, scaling=True)
        bad = signals_close(dg, dw, tol)  # type: ignore[arg-type]
        if bad:
            return f"frame {i}: {', '.join(bad)}: {dg} against pinned {dw}"
    return None


def test_lockstep_frames_and_replay_verdict_are_pinned(tmp_path: Path) -> None:
    out = tmp_path / "run"
    _dualcan("run", "--seconds", "20", "--out", str(out), "--no-progress", "--no-mcap")
    got, want = frames_by_id(out / "can.log"), _golden_frames()
    assert sorted(got) == sorted(want)
    for arb in sorted(set(want) - set(WALL_CLOCK_IDS)):
        g, w = got[arb], want[arb]
        if arb in ENCODER_IDS:
            g = exchange(g)
        elif arb in STATUS_IDS:
            g, w = exchange(g), exchange(w)
        why = frames_differ(g, w, arb)
        assert why is None, f"frames of id {arb} differ: {why}"
    verdict = json.loads(_dualcan("replay", "--json", str(out / "can.log")).stdout)
    assert verdict.pop("log") == str(out / "can.log")
    assert verdict.pop("frames") == sum(len(v) for v in got.values())  # heartbeats vary
    assert verdict == json.loads((GOLDEN / "replay-lockstep-20s.json").read_text())


def test_the_results_pin_tolerates_kernels_not_behaviour() -> None:
    """Trial 3 HCE as a fresh AMD EPYC computed it (its cost 1.4e-4 relative and its final
    error 4e-5 m from the pin) passes; a cost 2e-3 off (a structural change), a changed
    flag or a peak torque moved at the 1e-4 level do not."""
    want = {"trial": "3", "mode": "hce", "cost": "59.87697587955669",
            "final_error": "0.001344945910977257", "max_torque": "199.23062133789062",
            "diverged": "false"}  # fmt: skip
    assert results_differ({**want, "cost": "59.86845232189201",
                           "final_error": "0.0013049896387587689"}, want) == []  # fmt: skip
    assert results_differ({**want, "cost": "59.75"}, want) == ["cost"]
    assert results_differ({**want, "final_error": "0.00146"}, want) == ["final_error"]
    assert results_differ({**want, "diverged": "true"}, want) == ["diverged"]
    assert results_differ({**want, "max_torque": "199.25"}, want) == ["max_torque"]


def test_the_wire_pin_tolerates_a_flipped_rounding_not_a_changed_value() -> None:
    f32 = codec.encode_input_torque
    pinned = [f32(bytearray(8), 1.25).hex().upper(), f32(bytearray(8), -3.0).hex().upper()]
    one_ulp = [f32(bytearray(8), 1.2500001).hex().upper(), pinned[1]]
    assert frames_differ(one_ulp, pinned, "00E") is None
    moved = [f32(bytearray(8), 1.2501).hex().upper(), pinned[1]]
    assert "Input_Torque" in str(frames_differ(moved, pinned, "00E"))
    assert frames_differ(pinned[:1], pinned, "00E") == "1 frames, pinned 2"
    state = ["0000000001000000", "0000000008000000"]  # Axis_State 1 -> 8: exact
    assert "Axis_State" in str(frames_differ(state[::-1], state, "001"))


def test_the_frame_pin_has_teeth(tmp_path: Path) -> None:
    """One changed payload byte, or one frame more, is seen."""
    log = tmp_path / "can.log"
    log.write_text("(1.0) c 001#00 R\n(1.1) c 009#0102 R\n(1.2) c 001#01 R\n")
    assert frames_by_id(log) == {"001": ["00", "01"], "009": ["0102"]}
    log.write_text("(1.0) c 001#00 R\n(1.1) c 009#0102 R\n(1.2) c 001#02 R\n")
    assert frames_by_id(log) != {"001": ["00", "01"], "009": ["0102"]}
    # the encoder stream's wall-clock repeats go, a changed or extra step does not
    assert exchange(["01", "01", "01", "02", "03", "03"]) == ["01", "02", "03"]
    assert exchange(["01", "02", "01"]) == ["01", "02", "01"]
