"""Faults end to end: what the system promises (DESIGN.md, "Faults"), through real frames.

1. ``--faults`` over the default bus (lockstep): jitter on the feedback changes nothing,
   bit for bit; a fault spec with every probability 0 equals the clean run; 5 % drop
   ends in a safe fault, bounded, with only finite torques on the bus (can.log).
2. Safety reactions in process: a non-finite estimate is a NON_FINITE safe stop (no
   non-finite torque ever on the bus), the torque limit holds, stale feedback with
   live drives is STALE_FEEDBACK with IDLE acknowledged.
3. kill -9 (realtime, T = 50 ms), repeated: of the emulator (the firmware is safe within
   the stale limit + one period of the last frame and exits non-zero with the cause),
   of the firmware (both axes' watchdogs zero the torque within the watchdog timeout).
4. The launcher: which process died and how (summary.json), and SIGINT/SIGTERM stop
   everything in order with the reasons recorded.

Timing bounds are on medians of repeats, with a looser bound (2x + 0.3 s) on the worst:
the machine is a shared VM that stalls now and then.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from support import Nodes, Sniffer, child_env, vbus

from firmware.core.controller import Controller
from firmware.faults import Fault
from firmware.node import FirmwareNode
from firmware.nodeconfig import NodeConfig
from hil.faults.faultybus import FaultyBus
from hil.launcher import RunOptions, run_hil
from hil.launcher.canlog import log_frames
from hil.scenario import controller_config, get_scenario, plant_config
from plant_emulator.config import EmulatorNodeConfig
from plant_emulator.node import EmulatorNode
from plant_emulator.physics.plant import Plant
from protocol import codec, frametable
from protocol.bus import EmbeddedBusServer

ROOT = Path(__file__).resolve().parents[3]
ENCODERS = "ids=0x009+0x029"
T = 0.05
STALE_LIMIT = 0.5  # max(stale_periods·T, stale_floor) with the defaults
WATCHDOG = 0.5  # the emulated axes' default
REPEATS = 5
FIGURES = os.environ.get("DUALCAN_FIGURES")  # a folder to keep the measured figures


def keep(name: str, data: object) -> None:
    print(name.upper(), json.dumps(data))
    if FIGURES:
        Path(FIGURES, f"{name}.json").write_text(json.dumps(data, indent=1))


def torques(out: Path) -> tuple[list[float], list[float]]:
    tr, tl = log_frames(out / "can.log")["torques"]
    return tr, tl


def assert_all_finite(tr: list[float], tl: list[float]) -> None:
    assert tr and tl
    assert all(map(math.isfinite, tr)) and all(map(math.isfinite, tl))


# ------------------------------------------------- 1: lockstep with faults, over CAN

SECONDS = 5.0


def lockstep(out: Path, faults: str | None = None, **kw: Any) -> tuple[int, dict[str, Any]]:
    return run_hil(RunOptions(mode="dual", seconds=SECONDS, seed=2, out=str(out),
                              faults=faults, progress=False, timeout=60, **kw))  # fmt: skip


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("clean")
    code, s = lockstep(out)
    assert code == 0, s["processes"]
    tr, tl = torques(out)
    return {"summary": s, "tr": tr, "tl": tl}


def test_zero_probability_spec_equals_the_clean_run(clean: dict[str, Any], tmp_path: Path):
    code, s = lockstep(tmp_path, f"drop=0,dup=0,reorder=0,delay=0,dir=recv,{ENCODERS},seed=4")
    assert code == 0, s["processes"]
    tr, tl = torques(tmp_path)
    assert (tr, tl) == (clean["tr"], clean["tl"])
    assert s["cost"] == clean["summary"]["cost"]


def test_feedback_jitter_changes_nothing_in_lockstep(clean: dict[str, Any], tmp_path: Path):
    """2 ms of uniform jitter on both encoder frames (controller's receive side)."""
    code, s = lockstep(tmp_path, f"delay=uniform:0:2ms,dir=recv,{ENCODERS},seed=1")
    assert code == 0, s["processes"]
    tr, tl = torques(tmp_path)
    assert_all_finite(tr, tl)
    assert (tr, tl) == (clean["tr"], clean["tl"])
    assert s["cost"] == clean["summary"]["cost"]


def test_emulator_faults_from_the_cli_end_to_end(clean: dict[str, Any], tmp_path: Path):
    """``dualcan run --emulator-faults``: jitter on the emulator's sending of estimates."""
    out = subprocess.run(
        [sys.executable, "-m", "hil", "run", "--seconds", str(SECONDS), "--seed", "2",
         "--out", str(tmp_path), "--no-progress",
         "--emulator-faults", f"delay=uniform:0:2ms,dir=send,{ENCODERS},seed=3"],
        capture_output=True, text=True, env=child_env(), timeout=90,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    assert (torques(tmp_path)) == (clean["tr"], clean["tl"])
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["options"]["emulator_faults"].startswith("delay=uniform")
    assert s["cost"] == clean["summary"]["cost"]


def test_dropped_feedback_ends_in_a_safe_fault_never_a_hang(clean: dict[str, Any], tmp_path):
    """5 % drop + 2 ms jitter on the feedback: lockstep cannot step without both
    estimates, so the run must end in a safe fault, in bounded time."""
    t0 = time.monotonic()
    code, s = lockstep(tmp_path, f"drop=0.05,delay=uniform:0:2ms,dir=recv,{ENCODERS},seed=1")
    wall = time.monotonic() - t0
    assert wall < 45  # bounded by the timeouts, not by the launcher's limit
    ctl = s["controller"]
    # the drives' watchdog (0.5 s) trips before the lockstep timeout (1 s): either way
    # it is a fault of its own class, with a message that says what happened
    assert code == Fault.RUN_FAILED, s["processes"]  # the run failed; the class is named
    assert ctl["exit_code"] in (Fault.STALE_FEEDBACK, Fault.AXIS_ERROR), s["processes"]
    assert s["fault"] == ctl["fault"] == Fault(ctl["exit_code"]).label
    if ctl["exit_code"] == Fault.AXIS_ERROR:
        assert "WATCHDOG_TIMER_EXPIRED" in ctl["reason"] and "while waiting" in ctl["reason"]
    else:
        assert "no encoder estimate" in ctl["reason"]
    assert ctl["cycles"] < clean["summary"]["cycles"]
    tr, tl = torques(tmp_path)
    assert_all_finite(tr, tl)
    # up to the fault the torques are exactly the clean run's (determinism), then zero
    n = ctl["cycles"]
    assert tr[: n + 1] == clean["tr"][: n + 1] and tl[: n + 1] == clean["tl"][: n + 1]
    assert tr[-1] == 0.0 and tl[-1] == 0.0
    assert ctl["rx_by_kind"]  # counters present
    assert s["emulator"]["axis_states"] == [frametable.IDLE, frametable.IDLE]


# ------------------------------------------------------ 2: safety reactions, in process


@contextlib.contextmanager
def emulator(ch: str, clock: str = "lockstep") -> Iterator[EmulatorNode]:
    node = EmulatorNode(vbus(ch), Plant(plant_config(get_scenario("paper"), 0)),
                        EmulatorNodeConfig(clock=clock), log=lambda s: None)  # fmt: skip
    t = threading.Thread(target=node.run, daemon=True)
    t.start()
    try:
        yield node
    finally:
        node.stop()
        t.join(5)


class PoisonedController(Controller):
    """The estimator's covariance turns NaN at step ``at`` (a numerical failure)."""

    at = 20

    def step(
        self, pos_r: float, pos_l: float, vel_r: float, vel_l: float, learn: bool = True
    ) -> tuple[float, float]:
        if self.k == self.at:
            self.estimator.kf.P[:] = math.nan
        return super().step(pos_r, pos_l, vel_r, vel_l, learn)


def test_non_finite_estimate_is_a_safe_stop_and_never_reaches_the_bus() -> None:
    ch = f"nf-{uuid.uuid4()}"
    sniff = Sniffer(ch)
    try:
        with emulator(ch) as emu:
            sc = get_scenario("paper", seconds=5.0)
            node = FirmwareNode(vbus(ch), PoisonedController(controller_config(sc, "dual", 0)),
                                NodeConfig(seconds=5.0), log=lambda s: None)  # fmt: skip
            assert node.run() == Fault.NON_FINITE
            time.sleep(0.2)
            assert emu.axes[0].state == frametable.IDLE and emu.axes[1].state == frametable.IDLE
            assert emu.axes[0].error == 0  # it never saw a NaN torque
        assert "non-finite" in node.why and node.cycles == PoisonedController.at
        state, _, bits, _ = sniff.await_status(frametable.STATE_FAULT)  # after the torques
        assert state == frametable.STATE_FAULT and bits & Fault.NON_FINITE.bit
        t = sniff.torques()
        assert all(map(math.isfinite, t)) and t[-2:] == [0.0, 0.0]
        assert node.acknowledged and not node.estop_sent
    finally:
        sniff.close()


def test_torque_limit_always_holds() -> None:
    ch = f"tl-{uuid.uuid4()}"
    sniff = Sniffer(ch)
    try:
        with emulator(ch):
            sc = get_scenario("paper", seconds=3.0)
            ctrl = Controller(controller_config(sc, "hce", 0, torque_limit=4.0))
            node = FirmwareNode(vbus(ch), ctrl, NodeConfig(seconds=3.0), log=lambda s: None)
            assert node.run() == Fault.NONE
        t = sniff.torques()
        assert len(t) == 2 * (1 + 60 + 1)
        assert max(map(abs, t)) <= 4.0 and max(map(abs, t)) == 4.0  # it bound, and held
        assert node.summary()["max_abs_torque"] <= 4.0
    finally:
        sniff.close()


def test_stale_feedback_with_live_drives_goes_idle_acknowledged() -> None:
    """Realtime; the estimates stop reaching the firmware (the drives still heartbeat)."""
    ch = f"st-{uuid.uuid4()}"
    sniff = Sniffer(ch)
    cut = threading.Event()
    enc = {frametable.ID_ENCODER_RIGHT, frametable.ID_ENCODER_LEFT}
    try:
        with emulator(ch, "realtime") as emu:
            bus = FaultyBus(vbus(ch), "drop=1,dir=recv",
                            match=lambda m: cut.is_set() and m.arbitration_id in enc)  # fmt: skip
            sc = get_scenario("paper")
            logs: list[str] = []
            cfg = NodeConfig(clock="realtime", seconds=30.0)
            ctrl = Controller(controller_config(sc, "tna", 0))
            node = FirmwareNode(bus, ctrl, cfg, log=logs.append)
            threading.Timer(1.5, cut.set).start()
            t0 = time.monotonic()
            fault = node.run()
            bus.shutdown()
            assert fault == Fault.STALE_FEEDBACK
            assert time.monotonic() - t0 < 1.5 + STALE_LIMIT + 2.0
            time.sleep(0.2)
            assert [ax.state for ax in emu.axes] == [frametable.IDLE, frametable.IDLE]
            assert [ax.error for ax in emu.axes] == [0, 0]  # a clean IDLE, no watchdog
        s = node.summary()
        assert s["acknowledged"] and not s["estop_sent"]
        assert s["reaction_s"] <= STALE_LIMIT + T + 0.3
        assert "old (limit" in s["reason"]
        faults = [line for line in logs if "FAULT" in line]
        assert len(faults) == 1 and "\n" not in faults[0] and "stale-feedback" in faults[0]
        state, _, bits, _ = sniff.await_status(frametable.STATE_FAULT)
        assert state == frametable.STATE_FAULT and bits == Fault.STALE_FEEDBACK.bit
        assert sniff.torques()[-2:] == [0.0, 0.0]
        states = [codec.decode_set_axis_state(m.data) for m in sniff.of(0x007)]
        assert states[-1] == frametable.IDLE
    finally:
        sniff.close()


# ------------------------------------------------------------------- 3: kill -9


@pytest.fixture(scope="module")
def bus_url() -> Iterator[str]:
    with EmbeddedBusServer(port=0, channel=f"kill-{uuid.uuid4()}") as srv:
        yield srv.url


def pair(nodes: Nodes, url: str, tag: str) -> tuple[subprocess.Popen[bytes], ...] | None:
    """Emulator + controller, realtime, running for a while; None if the run failed on
    its own first (on a loaded VM the first cycle can come later than the drives'
    watchdog: a safe AXIS_ERROR, but not the kill this is about)."""
    tmp = nodes.tmp
    emu = nodes.spawn(f"{tag}-emu", "emulator", "--channel", url, "--clock", "realtime",
                      "--summary", str(tmp / f"{tag}-emu.json"),
                      "--status-file", str(tmp / f"{tag}-emu.status"))  # fmt: skip
    status = tmp / f"{tag}-ctl.status"
    ctl = nodes.spawn(f"{tag}-ctl", "controller", "--channel", url, "--clock", "realtime",
                      "--seconds", "60", "--summary", str(tmp / f"{tag}-ctl.json"),
                      "--status-file", str(status))  # fmt: skip
    end = time.monotonic() + 30
    running = False
    while not running and time.monotonic() < end and ctl.poll() is None:
        with contextlib.suppress(OSError, ValueError):
            running = json.loads(status.read_text()).get("state") == "running"  # cycle 20
        time.sleep(0.02)
    time.sleep(0.2)
    if not running or ctl.poll() is not None or emu.poll() is not None:
        for p in (ctl, emu):
            if p.poll() is None:
                p.kill()
            p.wait(5)
        return None
    return emu, ctl


def repeat(nodes: Nodes, url: str, prefix: str) -> Iterator[tuple[str, Any, Any]]:
    """``REPEATS`` healthy pairs (tag, emulator, controller); at most 3 runs that
    failed on their own before the kill are retried (and reported)."""
    failed: list[str] = []
    done = 0
    i = 0
    while done < REPEATS:
        assert len(failed) <= 3, failed
        tag = f"{prefix}{i}"
        i += 1
        p = pair(nodes, url, tag)
        if p is None:
            lines = nodes.text(f"{tag}-ctl").strip().splitlines()
            failed.append(lines[-1] if lines else "no output")
            continue
        yield tag, p[0], p[1]
        done += 1
    if failed:
        print(f"{prefix}: {len(failed)} run(s) failed before the kill, retried: {failed}")


def summary(nodes: Nodes, name: str) -> dict[str, Any]:
    return json.loads((nodes.tmp / f"{name}.json").read_text())


def bounds(samples: list[float], typical: float) -> dict[str, float]:
    med, worst = statistics.median(samples), max(samples)
    assert med <= typical, samples
    assert worst <= 2 * typical + 0.3, samples
    return {"median_s": med, "worst_s": worst, "n": len(samples), "bound_median_s": typical,
            "bound_worst_s": 2 * typical + 0.3, "samples_s": samples}  # fmt: skip


@pytest.mark.slow
def test_kill_9_of_the_emulator_firmware_safe_within_stale_limit(nodes: Nodes, bus_url: str):
    reaction, from_kill = [], []
    for tag, emu, ctl in repeat(nodes, bus_url, "e"):
        t_kill = time.time()
        emu.kill()
        assert ctl.wait(STALE_LIMIT + 5) in (Fault.STALE_FEEDBACK, Fault.PEER_LOST)
        s = summary(nodes, f"{tag}-ctl")
        assert s["exit_code"] == ctl.returncode and s["fault"] in ("stale-feedback", "peer-lost")
        out = nodes.text(f"{tag}-ctl")
        assert out.count("FAULT") == 1 and "Traceback" not in out
        assert "encoder estimate" in out or "no heartbeat" in out
        assert s["estop_sent"]  # nobody acknowledged IDLE: Estop, as documented
        reaction.append(s["reaction_s"])  # from the last estimate to zero torques + IDLE
        from_kill.append(s["t_safe_wall"] - t_kill)
        assert s["t_safe_wall"] - t_kill <= s["reaction_s"] + 0.05  # the kill came after it
    keep("kill_emulator", {"reaction": bounds(reaction, STALE_LIMIT + T + 0.05),
                           "from_kill": bounds(from_kill, STALE_LIMIT + T + 0.05)})  # fmt: skip


@pytest.mark.slow
def test_kill_9_of_the_firmware_watchdog_zeroes_both_axes(nodes: Nodes, bus_url: str):
    trip = []
    for tag, emu, ctl in repeat(nodes, bus_url, "f"):
        t_kill = time.monotonic()  # CLOCK_MONOTONIC: the same clock in every process
        ctl.kill()
        status = nodes.tmp / f"{tag}-emu.status"
        end = time.monotonic() + WATCHDOG + 5
        while time.monotonic() < end:
            with contextlib.suppress(OSError, ValueError):
                if all(json.loads(status.read_text()).get("axis_errors") or [0]):
                    break
            time.sleep(0.02)
        emu.send_signal(signal.SIGTERM)
        assert emu.wait(10) == 0
        s = summary(nodes, f"{tag}-emu")
        assert s["axis_errors"] == [frametable.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED] * 2
        assert s["axis_states"] == [frametable.IDLE, frametable.IDLE]
        trips = s["watchdog_trips"]
        assert None not in trips
        trip.append(max(trips) - t_kill)
        assert nodes.text(f"{tag}-emu").count("watchdog: no command to the axis") == 2
    keep("kill_firmware", {"watchdog_trip": bounds(trip, WATCHDOG + 0.05)})


# ------------------------------------------------------------------ 4: the launcher


def test_launcher_reports_which_process_died_and_how(tmp_path: Path) -> None:
    code, s = run_hil(RunOptions(seconds=30, clock="realtime", out=str(tmp_path),
                                 progress=False, kill_child=("controller", 20)))  # fmt: skip
    assert code == Fault.RUN_FAILED
    assert s["died_first"] == "controller" and not s["ok"]
    p = s["processes"]["controller"]
    assert p["signal"] == "SIGKILL" and p["returncode"] == -9
    assert p["reason"].startswith("killed by SIGKILL")
    assert s["controller"] is None  # it never wrote its summary: it was killed
    # the drives went safe on their own, within the watchdog timeout of the death
    assert s["safety"]["axes_left_closed_loop_after_s"] <= WATCHDOG + 0.3
    assert s["emulator"]["axis_errors"] == [frametable.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED] * 2
    assert s["processes"]["emulator"]["reason"] == "SIGTERM"  # stopped afterwards, by us
    # both files complete and parseable up to the moment of death
    again = json.loads((tmp_path / "summary.json").read_text())
    assert again["died_first"] == "controller"
    frames = log_frames(tmp_path / "can.log")
    assert frames["total"] > 0 and frames["by_kind"].get("TORQUE_RIGHT", 0) >= 20
    assert_all_finite(*frames["torques"])


def launch(tmp_path: Path) -> subprocess.Popen[str]:
    p = subprocess.Popen(
        [sys.executable, "-m", "hil", "run", "--seconds", "60", "--clock", "realtime",
         "--out", str(tmp_path), "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env(),
        start_new_session=True,  # its own group, as a shell job: a Ctrl-C goes to it
    )  # fmt: skip
    end = time.monotonic() + 30
    while time.monotonic() < end and p.poll() is None:
        with contextlib.suppress(OSError):
            if "closed loop" in (tmp_path / "controller.out").read_text():
                break
        time.sleep(0.05)
    time.sleep(0.5)
    return p


@pytest.mark.parametrize("how", ["ctrl-c", "sigterm"])
def test_ctrl_c_and_sigterm_stop_everything_in_order(tmp_path: Path, how: str) -> None:
    p = launch(tmp_path)
    try:
        assert p.poll() is None
        if how == "ctrl-c":
            os.killpg(p.pid, signal.SIGINT)  # what the terminal does: the whole job
        else:
            p.send_signal(signal.SIGTERM)
        stdout, stderr = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)
    assert p.returncode == 130, stdout + stderr  # interrupted: the README's contract
    assert "Traceback" not in stderr
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["interrupted"] == ("SIGINT" if how == "ctrl-c" else "SIGTERM")
    assert s["died_first"] is None
    ctl, emu = s["processes"]["controller"], s["processes"]["emulator"]
    assert ctl["returncode"] == Fault.INTERRUPTED and ctl["signal"] is None
    assert ctl["reason"] == "SIGTERM"  # asked by the launcher, once
    assert emu["returncode"] == 0 and emu["reason"] == "SIGTERM"
    # the controller stopped first: the drives were alive to acknowledge IDLE
    assert s["controller"]["acknowledged"] and not s["controller"]["estop_sent"]
    assert s["emulator"]["axis_states"] == [frametable.IDLE, frametable.IDLE]
    assert s["emulator"]["axis_errors"] == [0, 0]
    frames = log_frames(tmp_path / "can.log")
    assert_all_finite(*frames["torques"])
    assert frames["torques"][0][-1] == 0.0
