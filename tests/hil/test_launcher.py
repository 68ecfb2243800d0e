"""The launcher over CAN: lockstep runs over the default bus equal the in-process trial,
a realtime run keeps its period, ``dualcan run`` end to end, SocketCAN."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest
from support import ROOT

from hil.launcher import RunOptions, run_hil
from hil.launcher.canlog import log_frames
from hil.scenario import get_scenario
from hil.trial import run_trial
from protocol import frametable
from protocol.hardware import WireUnits, load_profile

# ------------------------------------------------------------- lockstep equality


@pytest.mark.parametrize(
    ("limits", "interface", "seconds"),
    [("profile", None, 20), ("none", None, 20), ("tight", None, 20), ("profile", "remote", 5)],
)
def test_lockstep_over_the_default_bus_equals_the_in_process_trial(
    tmp_path: Path, limits: str, interface: str | None, seconds: int
) -> None:
    """Two real processes over the relay bus (the default; its process writes can.log),
    and over python-can-remote (a logger client writes it): torques, cost and saturation
    counts bit for bit against the in-process trial with the same drive limits: the
    packaged profile (the run's default), none (the paper's simulation), and a profile
    whose limits bind often (its torque limit, velocity limiter and all). The frames
    carry the motor's units: the trial's wheel torques through the firmware's edge."""
    hw_file = tmp_path / "tight.toml"  # 4 N·m and 2 turns/s at the wheel, through 10:1 at 0.9
    hw_file.write_text(
        'name = "tight"\ntorque_lim = 0.44445\nvel_limit = 20.0\nvel_gain = 0.11111\n'
    )
    flag = {"profile": (), "none": ("--hardware", "none"), "tight": ("--hardware", str(hw_file))}
    hw = {"profile": load_profile(), "none": None, "tight": load_profile(hw_file)}[limits]
    out = tmp_path / "run"
    extra_c = (*flag[limits], *(("--torque-limit", "4.0") if limits == "tight" else ()))
    code, s = run_hil(
        RunOptions(mode="dual", seconds=seconds, seed=3, out=str(out), progress=False,
                   extra_controller=extra_c, extra_emulator=flag[limits], interface=interface)
    )  # fmt: skip
    assert code == 0, s["processes"]
    assert s["options"]["interface"] == interface
    # the relay writes can.log itself, on remote a logger client does; either names the bus
    first = (out / "can.log").read_text().split("\n", 1)[0].split()
    assert first[1].endswith("/bus.sock") if interface is None else first[1].startswith("ws://")
    assert interface is not None or f"relay bus on {first[1]}" in (out / "bus.out").read_text()
    over = {"torque_limit": 4.0} if limits == "tight" else None
    trial = run_trial("dual", seed=3, seconds=seconds, record=True, hardware=hw,
                      controller_overrides=over)  # fmt: skip
    assert trial.series is not None
    assert s["cost"] == trial.cost
    tr, tl = log_frames(out / "can.log")["torques"]
    n = trial.steps
    # start-up zero, the n commanded torques, the safe-stop zero
    assert len(tr) == len(tl) == n + 2
    to_wire = np.vectorize(WireUnits(hw).motor_torque)
    assert np.array_equal(np.array([tr[1 : n + 1], tl[1 : n + 1]]).T, to_wire(trial.series["tau"]))
    assert s["cycles"] == n
    sat = s["saturation"]
    assert sat["torque_limit"] == trial.torque_limit
    assert sat["saturated_steps"] == list(trial.saturated_steps)
    # the law's unsaturated peak never goes on the wire (float64, the core's own)
    assert sat["max_abs_law_torque"] == pytest.approx(trial.max_abs_law_torque, rel=1e-12)
    if limits == "tight":  # the case is not vacuous: the limits did bind
        assert min(trial.saturated_steps) > 0 and max(sat["vel_limited_steps"]) > 0
        assert hw is not None and trial.torque_limit is not None
        assert max(abs(t) for t in tr + tl) <= hw.max_available_torque()
        assert trial.torque_limit == 4.0 < hw.torque_limit < 4.0002  # at the wheel
    if limits == "none":
        assert sat["torque_limit"] is None and sat["drive_limits"] is None
    assert_no_second_sender(s)


def assert_no_second_sender(s: dict[str, object]) -> None:
    """A clean run: neither node saw a frame of its own ids from another sender (no false
    positive on this transport), every torque frame on the bus finite and in bounds."""
    ctl, emu = s["controller"], s["emulator"]
    assert isinstance(ctl, dict) and isinstance(emu, dict)
    assert ctl["second_sender"]["frames"] == 0 and emu["second_sender"]["frames"] == 0
    assert emu["fault"] is None and s["bus_fault"] is None
    tf = s["torque_frames"]
    assert isinstance(tf, dict) and tf["frames"] > 0
    assert tf["non_finite"] == 0 and tf["over_limit"] == 0


# ------------------------------------------------------------------- realtime


def test_realtime_run_keeps_its_period_and_accounts_for_every_cycle(tmp_path: Path) -> None:
    code, s = run_hil(RunOptions(mode="dual", seconds=10, clock="realtime", out=str(tmp_path),
                                 progress=False))  # fmt: skip
    assert code == 0, s["processes"]
    ctl = s["controller"]
    loop = ctl["loop"]
    T_ns = loop["period_ns"]
    with np.load(tmp_path / "timing.npz") as z:
        deadline = z["loop_deadline_ns"]
        k = z["loop_k"]
        lateness = z["loop_lateness_ns"]
        missed = z["loop_missed"]
        skipped = z["loop_skipped"]
    # every grid deadline 0 … n−1 was either run or skipped (counted): nothing lost.
    # Each record says how many deadlines were skipped just before it; a stall at the
    # very end skips past the last deadline (counted by the loop, no record follows).
    covered: set[int] = set()
    for k_i, s_i in zip(k.tolist(), skipped.tolist()):
        covered |= {k_i, *range(k_i - s_i, k_i)}
    assert covered == set(range(int(k[-1]) + 1)) and k[-1] < 200
    tail = loop["skipped"] - int(skipped.sum())
    assert tail >= 0 and int(k[-1]) + 1 + tail >= 200
    assert loop["cycles"] == len(k)
    # no drift: every deadline is on the original grid t0 + k·T
    assert np.array_equal(deadline - loop["t0_ns"], k * T_ns)
    assert np.all(lateness >= 0)
    # accounting: the reported misses are exactly the recorded ones (+ the tail's)
    assert loop["misses"] == int(missed.sum()) + int(skipped.sum()) + tail
    assert ctl["misses"] == loop["misses"]
    # the stale-feedback check ran and passed on every cycle (no fault); ages recorded
    assert ctl["fault"] is None and ctl["dropped"]["non-finite"] == 0
    assert_no_second_sender(s)


def test_cyclic_feedback_source_runs_the_robot_without_a_request(tmp_path: Path) -> None:
    """``--feedback cyclic``: the firmware sends no RTR (the emulator answered none),
    applies torque, and learns on the majority of its intervals from the drives' 5-ms
    stream (two estimates per 5-ms sample window at T = 50 ms). Accounting, not
    timing: every instant is counted once by reason, every coasted one is a late
    sample."""
    cfg = tmp_path / "c.toml"
    cfg.write_text("[emulator]\nencoder_rate_ms = 5\n")
    code, s = run_hil(RunOptions(mode="dual", seconds=5, clock="realtime", out=str(tmp_path / "r"),
                                 progress=False, config=str(cfg),
                                 extra_controller=("--feedback", "cyclic")))  # fmt: skip
    assert code == 0, s["processes"]
    ctl, emu = s["controller"], s["emulator"]
    assert ctl["feedback"] == "cyclic" and ctl["config"]["feedback"] == "cyclic"
    by = ctl["intervals"]["by_reason"]
    assert sum(by.values()) == ctl["cycles"] > 50  # 100 deadlines; a stall may skip some
    assert ctl["intervals"]["learnt"] == by["regular"] > ctl["cycles"] // 2, by
    assert ctl["intervals"]["coasted"] == by["stale-sample"] == ctl["late_samples"]
    assert emu["rtr_replies"] == 0 and "ENCODER_RIGHT" not in emu["rx_by_kind"]  # no request
    assert ctl["max_abs_torque"] > 0.5 and min(emu["torque_commands"]) >= ctl["cycles"]
    assert emu["cyclic"]["encoder_rate_ms"] == 5
    assert emu["cyclic"]["estimate_pairs_on_schedule"] >= 5.0 / 0.005 * 0.5
    # the deadlines follow the stream: 50 ms is ten of its periods, measured before the
    # loop; the grid passes through the decided phase and stays absolute
    phase, loop = ctl["phase"], ctl["loop"]
    assert phase["locked"], phase
    assert phase["stream_period_ns"] == pytest.approx(5e6, rel=0.2)
    assert (loop["t0_ns"] - phase["phase_ns"]) % loop["period_ns"] == 0
    # watched with the axes IDLE, before they were armed: the robot stood still meanwhile
    lines = (tmp_path / "r" / "controller.out").read_text().splitlines()
    said = [i for i, ln in enumerate(lines) if "deadline phase:" in ln]
    armed = [i for i, ln in enumerate(lines) if "axes in closed loop" in ln]
    assert said and armed and said[0] < armed[0], lines


@pytest.mark.parametrize(
    ("rate_ms", "source"),
    [(10, "cyclic"), (7, "rtr")],  # ODrive's default stream; one T = 50 ms is no multiple of
)
def test_auto_feedback_is_the_stream_if_the_deadlines_lock_to_it(
    rate_ms: int, source: str, tmp_path: Path
) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text(f"[emulator]\nencoder_rate_ms = {rate_ms}\n")
    code, s = run_hil(RunOptions(mode="dual", seconds=3, clock="realtime", out=str(tmp_path / "r"),
                                 progress=False, config=str(cfg),
                                 extra_controller=("--feedback", "auto")))  # fmt: skip
    assert code == 0, s["processes"]
    ctl, emu = s["controller"], s["emulator"]
    assert ctl["config"]["feedback"] == "auto" and ctl["feedback"] == source, ctl["phase"]
    assert ctl["phase"]["locked"] is (source == "cyclic"), ctl["phase"]
    if source == "cyclic":
        assert emu["rtr_replies"] <= 2  # the pre-flight's request of each axis; none after
    else:
        assert emu["rtr_replies"] >= ctl["cycles"] > 0  # RTR at each deadline
        assert "RTR at each deadline" in ctl["phase"]["why"]


@pytest.mark.parametrize(
    ("rate_ms", "source"),
    [(2, "cyclic"), (10, "rtr")],  # the drives streaming at T; ODrive's default stream
)
def test_unset_feedback_below_5_ms_is_auto(rate_ms: int, source: str, tmp_path: Path) -> None:
    """At T = 2 ms an unset ``[node] feedback`` is ``auto``: the drives' stream when the
    grid locks to it, else RTR at each deadline, with the reason said."""
    cfg = tmp_path / "c.toml"
    cfg.write_text(f"[emulator]\nencoder_rate_ms = {rate_ms}\n")
    opts = RunOptions(mode="dual", seconds=2, clock="realtime", period=0.002,
                      out=str(tmp_path / "r"), progress=False, config=str(cfg))  # fmt: skip
    code, s = run_hil(opts)
    assert code == 0, s["processes"]
    ctl = s["controller"]
    assert ctl["config"]["feedback"] is None and ctl["feedback"] == source, ctl["phase"]
    assert ctl["phase"]["locked"] is (source == "cyclic"), ctl["phase"]
    if source == "rtr":
        assert "slower than the loop" in ctl["phase"]["why"], ctl["phase"]


# ------------------------------------------------------------------ the CLI


def test_dualcan_run_end_to_end_from_the_cli(tmp_path: Path) -> None:
    out = tmp_path / "run"
    cfg = tmp_path / "my.toml"
    cfg.write_text("[scenario]\neps_sigma = 0.02\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run(
        [sys.executable, "-m", "hil", "run", "--seconds", "5", "--out", "run", "--no-progress",
         "--config", "my.toml", "--status-file", "run.status.json"],
        capture_output=True, text=True, env=env, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    # the config travels with the run (absolute path to a copy), and the cost honours it
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert Path(summary["options"]["config"]) == (out / "config.toml").resolve()
    assert (out / "config.toml").read_text() == cfg.read_text()
    from hil.scenario import with_fields

    quieter = with_fields(get_scenario("paper"), eps_sigma=0.02, seconds=5)
    # the run's default is the packaged hardware profile: the trial with the same limits
    assert summary["cost"] == run_trial("dual", seed=0, scenario=quieter,
                                        hardware=load_profile()).cost  # fmt: skip
    assert "drive limits: odrive-d5065-10to1" in r.stdout
    status = json.loads((tmp_path / "run.status.json").read_text())
    assert status["node"] == "run" and status["state"] == "stopped" and status["cycles"] == 100
    assert "ok:" in r.stdout
    for name in ("can.log", "summary.json", "path.png"):
        assert (out / name).stat().st_size > 0, name
    db = frametable.load_dbc()
    decoded = 0
    for frame in can.LogReader(str(out / "can.log")):
        if frame.is_remote_frame:  # the pre-flight's requests (RTR): an id, no data
            assert frame.arbitration_id in {m.frame_id for m in db.messages}
            continue
        db.decode_message(frame.arbitration_id, frame.data)  # raises on an unknown frame
        decoded += 1
    assert decoded > 100


# ------------------------------------------------------------------ SocketCAN


@pytest.mark.skipif(
    not Path("/sys/class/net/vcan0").exists(), reason="kernel vcan0 absent (no vcan module)"
)
def test_socketcan_vcan0_lockstep_equals_sim(tmp_path: Path) -> None:
    code, s = run_hil(RunOptions(seconds=5, interface="socketcan", channel="vcan0",
                                 out=str(tmp_path), progress=False))  # fmt: skip
    assert code == 0
    assert s["cost"] == run_trial("dual", seed=0, seconds=5, hardware=load_profile()).cost
