"""``dualcan replay`` on real runs: a recorded run replays bit for bit; a firmware change
does not.

- a lockstep ``dualcan run`` (embedded bus, 10 s) replays as a full match, from the
  candump log and from the same frames as .blf/.asc/.csv;
- ``--config`` with another gain (``[scenario.gains] k1``, ``[controller] kd``) or
  another seed reports the first mismatching step, what the log has and what the
  firmware now computes, and exits 1;
- a log cut mid-run (even mid-line) replays up to where it stops;
- a realtime run is compared, not expected to match (exit 0; ``--strict`` exits 1
  on any difference).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import can
import pytest

from protocol import codec

REPO = Path(__file__).resolve().parents[3]
MISMATCH = re.compile(
    r"mismatch at step (\d+): expected \(τr, τl\) = \((\S+), (\S+)\), got \((\S+), (\S+)\)"
)


def env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), e.get("PYTHONPATH")]))
    return e


def dualcan(*argv: str, cwd: Path | None = None, timeout: float = 240):
    return subprocess.run(
        [sys.executable, "-m", "hil", *argv],
        cwd=cwd,
        env=env(),
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory) -> Path:
    """A real 10 s lockstep dry run over the embedded bus: its output folder."""
    out = tmp_path_factory.mktemp("replay") / "run"
    r = dualcan("run", "--seconds", "10", "--out", str(out), "--no-progress")
    assert r.returncode == 0, r.stdout + r.stderr
    assert (out / "can.log").stat().st_size > 0
    return out


def recorded_torques(log: Path) -> list[tuple[float, float]]:
    """Torque pairs in the log in order (start-up and stop pairs included)."""
    r: list[float] = []
    left: list[float] = []
    for msg in can.LogReader(str(log)):
        kind = codec.classify_message(msg)
        if kind == codec.TORQUE_RIGHT:
            r.append(codec.decode_input_torque(msg.data))
        elif kind == codec.TORQUE_LEFT:
            left.append(codec.decode_input_torque(msg.data))
    return list(zip(r, left))


# ------------------------------------------------------------------ a real lockstep run


@pytest.mark.slow
def test_a_lockstep_run_replays_bit_for_bit(lockstep_run):
    log = lockstep_run / "can.log"
    r = dualcan("replay", str(log))
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip().splitlines()[-1] == "match: 200 steps, torques bit-identical"
    assert "from summary.json" in r.stdout  # the run's settings were used
    js = dualcan("replay", str(log), "--json")
    assert js.returncode == 0, js.stderr
    doc = json.loads(js.stdout)
    assert doc["ok"] is True and doc["bit_identical"] is True and doc["steps"] == 200
    assert doc["mismatching_steps"] == 0 and doc["max_abs_diff"] == 0.0
    assert doc["settings"]["clock"] == "lockstep" and doc["settings"]["mode"] == "dual"
    assert doc["settings"]["sources"]["mode"] == "summary.json"


@pytest.mark.slow
@pytest.mark.parametrize(
    "toml",
    ["[scenario.gains]\nk1 = 1.0\n", "[controller]\nkd = 0.3\n"],
    ids=["k1", "kd"],
)
def test_a_changed_gain_reports_the_first_mismatch(lockstep_run, tmp_path, toml):
    cfg = tmp_path / "changed.toml"
    cfg.write_text(toml, encoding="utf-8")
    log = lockstep_run / "can.log"
    r = dualcan("replay", str(log), "--config", str(cfg))
    assert r.returncode == 1, r.stdout + r.stderr
    m = MISMATCH.search(r.stdout)
    assert m, r.stdout
    step = int(m.group(1))
    expected = (float(m.group(2)), float(m.group(3)))
    got = (float(m.group(4)), float(m.group(5)))
    assert expected != got
    # "expected" is what the log holds for that step (pair 0 is the start-up zero)
    log_tau = recorded_torques(log)[1 + step]
    assert expected == pytest.approx(log_tau, rel=1e-6)
    assert re.search(r"\d+ of 200 steps differ", r.stdout), r.stdout
    doc = json.loads(dualcan("replay", str(log), "--config", str(cfg), "--json").stdout)
    assert doc["exit_code"] == 1 and doc["first_mismatch"]["step"] == step
    assert doc["first_mismatch"]["expected"] == [float(x) for x in log_tau]
    assert doc["settings"]["config"] == str(cfg)


@pytest.mark.slow
def test_command_line_settings_override_the_summary(lockstep_run):
    r = dualcan("replay", str(lockstep_run / "can.log"), "--seed", "1")
    assert r.returncode == 1 and MISMATCH.search(r.stdout), r.stdout + r.stderr
    assert "seed from command line" in r.stdout


@pytest.mark.slow
def test_a_log_cut_mid_run_replays_up_to_where_it_stops(lockstep_run, tmp_path):
    data = (lockstep_run / "can.log").read_bytes()
    cut = data[: len(data) // 2]
    cut = cut[: cut.rindex(b"#") + 5]  # mid-line, inside a payload
    log = tmp_path / "cut.log"  # no summary.json here: flags and detection
    log.write_bytes(cut)
    r = dualcan("replay", str(log), "--mode", "dual", "--seed", "0")
    assert r.returncode == 0, r.stdout + r.stderr
    m = re.search(r"^match: (\d+) steps, torques bit-identical$", r.stdout, re.M)
    assert m, r.stdout
    assert 50 < int(m.group(1)) < 200
    assert "lockstep (detected" in r.stdout
    assert "truncated" in r.stderr or "ends before" in r.stderr


@pytest.mark.slow
@pytest.mark.parametrize("suffix", [".blf", ".asc", ".csv"])
def test_every_log_format_python_can_reads(lockstep_run, tmp_path, suffix):
    out = tmp_path / f"session{suffix}"
    with can.Logger(str(out)) as writer:
        for msg in can.LogReader(str(lockstep_run / "can.log")):
            writer.on_message_received(msg)
    r = dualcan("replay", str(out), "--clock", "lockstep")
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip().splitlines()[-1] == "match: 200 steps, torques bit-identical"


# --------------------------------------------------------------------- a realtime run


@pytest.mark.slow
def test_a_realtime_run_is_compared_not_matched(tmp_path):
    out = tmp_path / "rt"
    # limits too wide to bind: a changed gain must show from the first step on (a
    # saturated torque is the same for both gains)
    wide = tmp_path / "wide.toml"
    wide.write_text(  # 200 N·m and 20 turns/s at the wheel, through 10:1
        "gear_efficiency = 1.0\ntorque_lim = 20.0\ncurrent_lim = 120.0\n"
        "torque_constant = 2.0\nvel_limit = 200.0\n",
        encoding="utf-8",
    )
    r = dualcan("run", "--seconds", "3", "--clock", "realtime", "--out", str(out),
                "--no-progress", "--hardware", str(wide))  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    rep = dualcan("replay", str(out / "can.log"))
    assert rep.returncode == 0, rep.stdout + rep.stderr
    assert "realtime log:" in rep.stdout and "bit-identity is not expected" in rep.stdout
    assert re.search(r"max [0-9.e+-]+ N·m, median [0-9.e+-]+ N·m", rep.stdout), rep.stdout
    doc = json.loads(dualcan("replay", str(out / "can.log"), "--json").stdout)
    assert doc["settings"]["clock"] == "realtime" and doc["steps"] > 40
    strict = dualcan("replay", str(out / "can.log"), "--strict")
    assert strict.returncode == (1 if doc["mismatching_steps"] else 0), strict.stdout
    # another gain: compared, different from the first step on; --strict fails it
    cfg = tmp_path / "kd.toml"
    cfg.write_text("[controller]\nkd = 0.3\n", encoding="utf-8")
    changed = dualcan("replay", str(out / "can.log"), "--config", str(cfg), "--json")
    assert changed.returncode == 0, changed.stderr
    assert json.loads(changed.stdout)["first_mismatch"]["step"] == 0
    strict = dualcan("replay", str(out / "can.log"), "--config", str(cfg), "--strict")
    assert strict.returncode == 1 and MISMATCH.search(strict.stdout), strict.stdout
