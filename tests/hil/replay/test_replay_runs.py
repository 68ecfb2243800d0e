"""``dualcan replay`` on real runs: a recorded run replays bit for bit; a firmware change
does not.

- a lockstep ``dualcan run`` (embedded bus, 10 s) replays as a full match, from the
  candump log and from the same frames as .blf/.asc/.csv;
- ``--config`` with another gain (``[scenario.gains] k1``, ``[controller] kd``) or
  another seed reports the first mismatching step, what the log has and what the
  firmware now computes, and exits 1;
- a log cut mid-run (even mid-line) replays up to where it stops;
- a realtime run (4 s), clean or with its controller frozen for 200 ms every second,
  replays bit for bit on its Controller_Instant frames, from can.log alone too; a
  changed gain gives the first differing step and exits 1.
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

from protocol import codec, framekinds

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
        kind = framekinds.classify_message(msg)
        if kind == framekinds.TORQUE_RIGHT:
            r.append(codec.decode_input_torque(msg.data))
        elif kind == framekinds.TORQUE_LEFT:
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


# -------------------------------------------------------------------- realtime runs


@pytest.fixture(scope="module")
def realtime_runs(tmp_path_factory) -> dict[str, Path]:
    """Two short realtime dry runs: a clean one, and one whose controller process is
    frozen for 200 ms every second (deadlines skipped, stale samples)."""
    base = tmp_path_factory.mktemp("rt")
    runs = {"clean": (), "stalled": ("--stall", "controller:200ms/1s")}
    out = {}
    for name, extra in runs.items():
        d = base / name
        r = dualcan("run", "--seconds", "4", "--clock", "realtime", "--out", str(d),
                    "--no-progress", *extra)  # fmt: skip
        assert r.returncode == 0, r.stdout + r.stderr
        out[name] = d
    return out


def instant_torques(log: Path) -> list[tuple[float, float]]:
    """The torque pair before each Controller_Instant frame, in order: the steps."""
    pairs, last = [], [0.0, 0.0]
    for msg in can.LogReader(str(log)):
        kind = framekinds.classify_message(msg)
        if kind in (framekinds.TORQUE_RIGHT, framekinds.TORQUE_LEFT):
            last[kind & 1] = codec.decode_input_torque(msg.data)  # type: ignore[call-overload]
        elif kind == framekinds.CONTROLLER_INSTANT:
            pairs.append((last[0], last[1]))
    return pairs


@pytest.mark.slow
@pytest.mark.parametrize("name", ["clean", "stalled"])
def test_a_realtime_run_replays_bit_for_bit(realtime_runs, name, tmp_path):
    run = realtime_runs[name]
    ctl = json.loads((run / "summary.json").read_text())["controller"]
    r = dualcan("replay", str(run / "can.log"))
    assert r.returncode == 0, r.stdout + r.stderr
    n = ctl["cycles"]
    assert r.stdout.strip().splitlines()[-1] == (
        f"match: {n} steps, torques and decisions bit-identical"
    ), r.stdout
    doc = json.loads(dualcan("replay", str(run / "can.log"), "--json").stdout)
    assert doc["exact"] is True and doc["bit_identical"] is True and doc["steps"] == n
    # every instant replayed with the decision the node counted
    counted = {k: v for k, v in ctl["intervals"]["by_reason"].items() if v}
    assert doc["by_reason"] == counted
    assert doc["skipped_deadlines"] == ctl["loop"]["skipped"]
    if name == "stalled":
        assert counted.get("skipped-deadline", 0) > 0 and doc["skipped_deadlines"] > 0
    # the log alone (as from a real can0: no summary.json, no timing.npz beside it)
    alone = tmp_path / "session.log"
    alone.write_bytes((run / "can.log").read_bytes())
    r = dualcan("replay", str(alone))
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip().splitlines()[-1].startswith(f"match: {n} steps"), r.stdout
    assert "realtime (detected: the firmware's Controller_Instant frames" in r.stdout


@pytest.mark.slow
def test_a_changed_gain_gives_the_first_differing_realtime_step(realtime_runs, tmp_path):
    log = realtime_runs["stalled"] / "can.log"
    cfg = tmp_path / "k1.toml"
    cfg.write_text("[scenario.gains]\nk1 = 1.0\n", encoding="utf-8")
    r = dualcan("replay", str(log), "--config", str(cfg))
    assert r.returncode == 1, r.stdout + r.stderr  # exact: a difference is a regression
    m = MISMATCH.search(r.stdout)
    assert m, r.stdout
    step = int(m.group(1))
    assert (float(m.group(2)), float(m.group(3))) == pytest.approx(
        instant_torques(log)[step], rel=1e-6
    )
    assert re.search(r"at deadline \d+ \(\S+\)", r.stdout), r.stdout
    doc = json.loads(dualcan("replay", str(log), "--config", str(cfg), "--json").stdout)
    first = doc["first_mismatch"]
    assert doc["exit_code"] == 1 and first["step"] == step and first["reason"] is not None
    # the first steps coincide only while both gains' torques are clipped at the limit
    assert step < 10, first
