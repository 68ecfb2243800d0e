"""Drive limits and bounded safety: the firmware never commands more than the torque
limit, the emulated axes clamp and trip as ODrive does, every safety timeout is bounded."""

from __future__ import annotations

import math
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from support import msg, vbus

from firmware.core.config import MODES, ControllerConfig, EstimatorConfig
from firmware.core.controller import Controller
from firmware.nodeconfig import NodeConfig
from hil.cli import main
from hil.nodeargs import check_table
from hil.runconfig import load_table
from hil.scenario import get_scenario, plant_config
from plant_emulator.axis import (
    AXIS_ERROR_CONTROLLER_FAILED,
    AXIS_ERROR_MOTOR_FAILED,
    CONTROLLER_ERROR_OVERSPEED,
)
from plant_emulator.config import EmulatorNodeConfig
from plant_emulator.node import EmulatorNode
from plant_emulator.physics.plant import Plant
from protocol import codec, frametable
from protocol.configtools import ConfigError
from protocol.hardware import CEILINGS, HardwareProfile, load_profile

# ----------------------------------------------------------- the firmware's saturation


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    mode=st.sampled_from(MODES),
    w0_seed=st.integers(0, 2**31 - 1),
    sigma_f=st.floats(0.0, 0.5),
    sigma_g=st.floats(0.0, 0.5),
    limit=st.one_of(st.sampled_from([12.0, 10.1, 0.3, 1e-3]), st.floats(1e-3, 50.0)),
    steps=st.lists(
        st.tuples(
            st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(-50, 50), st.floats(-50, 50)
        ),
        min_size=2,
        max_size=25,
    ),
)
# sigma**2 rounds one ulp below sigma*sigma, the prior-breadth rule's own product
@example(mode="dual", w0_seed=0, sigma_f=0.0, sigma_g=0.22883521797224943, limit=12.0,
         steps=[(0.0, 0.0, 0.0, 0.0)] * 2)  # fmt: skip
def test_commanded_torque_never_exceeds_the_limit(
    mode: str,
    w0_seed: int,
    sigma_f: float,
    sigma_g: float,
    limit: float,
    steps: list[tuple[float, float, float, float]],
) -> None:
    """Random encoder inputs, ŵ0 seeds and prior breadths, every mode: |τ| <= limit
    after float32 rounding; saturated steps and the law's peak are counted; the
    estimator's Γ is built from the torque actually commanded."""
    est = EstimatorConfig(
        p0_f=max(sigma_f * sigma_f, 1e-4), p0_g=max(sigma_g * sigma_g, 1e-4),
        w0_sigma_f=sigma_f, w0_sigma_g=sigma_g,
    )  # fmt: skip
    ctrl = Controller(
        ControllerConfig(mode=mode, torque_limit=limit, w0_seed=w0_seed, estimator=est)  # type: ignore[arg-type]
    )
    seen: list[tuple[float, float]] = []
    real_update = ctrl.estimator.update

    def spy(phi: np.ndarray, tr: float, tl: float, y0: float, y1: float) -> None:
        seen.append((tr, tl))
        real_update(phi, tr, tl, y0, y1)

    ctrl.estimator.update = spy  # type: ignore[method-assign]
    out: list[tuple[float, float]] = []
    over = [0, 0]
    for pr, pl, vr, vl in steps:
        before = ctrl.max_abs_law
        tau = ctrl.step(pr, pl, vr, vl)
        assert abs(tau[0]) <= limit and abs(tau[1]) <= limit
        assert float(np.float32(tau[0])) == tau[0] and float(np.float32(tau[1])) == tau[1]
        assert ctrl.max_abs_law >= before
        if ctrl.fault is None:
            over[0] += abs(tau[0]) == ctrl.lim32
            over[1] += abs(tau[1]) == ctrl.lim32
            out.append(tau)
    # a saturated wheel sits exactly at the float32 limit (law outputs that land on it
    # exactly are not counted as saturated: hence <=)
    assert ctrl.saturated[0] <= over[0] and ctrl.saturated[1] <= over[1]
    if ctrl.max_abs_law <= ctrl.lim32:
        assert ctrl.saturated == [0, 0]
    # Γ_k−1 of every Kalman update is the τ_k−1 that was output (adaptive modes)
    if mode != "tna" and ctrl.fault is None:
        assert seen == out[: len(seen)] and len(seen) == len(out) - 1


def test_a_limit_float32_cannot_represent_is_never_exceeded_on_the_wire() -> None:
    ctrl = Controller(ControllerConfig(mode="hce", torque_limit=10.1))
    assert float(np.float32(10.1)) > 10.1 and ctrl.lim32 < 10.1
    tau = ctrl.step(0.0, 0.0, 40.0, -40.0)  # a huge error: the law asks far beyond
    assert ctrl.saturated == [1, 1] and ctrl.max_abs_law > 10.1
    assert tau == (-ctrl.lim32, ctrl.lim32) or tau == (ctrl.lim32, -ctrl.lim32)


# ----------------------------------------------------------------- the ODrive semantics


def direct(**kw: object) -> HardwareProfile:
    """A direct-drive profile (ratio 1, η 1: the motor is the wheel) whose torque limit
    is 12 N·m: the drive's semantics seen without a gearbox."""
    base: dict[str, object] = {
        "gear_ratio": 1.0,
        "gear_efficiency": 1.0,
        "torque_lim": 12.0,
        "torque_constant": 0.5,
        "vel_limit": 4.0,
        "vel_gain": 15.0,
    }
    return HardwareProfile(**{**base, **kw})  # type: ignore[arg-type]


def test_profile_applies_odrive_clamp_and_torque_mode_velocity_limiter() -> None:
    hw = direct()
    assert hw.applied_torque(1e6, 0.0) == 12.0 and hw.applied_torque(-1e6, 0.0) == -12.0
    assert hw.applied_torque(math.inf, 0.0) == 12.0  # std::clamp takes ±inf to the bound
    # limitVel: Tmax = (vel_limit − v)·vel_gain, Tmin = (−vel_limit − v)·vel_gain
    assert hw.applied_torque(12.0, 3.6) == pytest.approx(0.4 * 15.0)
    assert hw.applied_torque(12.0, 4.0) == 0.0
    assert hw.applied_torque(12.0, 4.5) == pytest.approx(-0.5 * 15.0)  # beyond: it brakes
    assert hw.applied_torque(-12.0, 3.6) == -12.0  # braking is never limited
    off = direct(enable_torque_mode_vel_limit=False)
    assert off.applied_torque(12.0, 4.5) == 12.0
    assert hw.overspeed == pytest.approx(4.8)
    # motor.cpp max_available_torque: the current limit binds when current_lim·Kt is lower
    assert direct(current_lim=10.0).applied_torque(1e6, 0.0) == 5.0
    # geared (the default): all at the motor; the wheel's limits through N and η
    g = load_profile()
    assert g.applied_torque(1e6, 0.0) == g.torque_lim == pytest.approx(1.3334)
    assert g.applied_torque(1.0, 40.0) == 0.0  # vel_limit 40 turns/s at the motor
    assert g.torque_limit == pytest.approx(0.9 * 10 * 1.3334) and g.overspeed == pytest.approx(4.8)
    assert HardwareProfile(enable_overspeed_error=False).overspeed is None


def _emulator(
    ch: str, hw: HardwareProfile | None, **cfg: object
) -> tuple[EmulatorNode, threading.Thread]:
    plant = Plant(plant_config(get_scenario("paper"), 0))
    node = EmulatorNode(vbus(ch), plant, EmulatorNodeConfig(**cfg), log=lambda s: None,  # type: ignore[arg-type]
                        hardware=hw)  # fmt: skip
    t = threading.Thread(target=node.run, daemon=True)
    t.start()
    return node, t


def _wait(pred, timeout: float = 5.0) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return bool(pred())


def _closed_loop(host, node: EmulatorNode, node_id: int) -> None:  # type: ignore[no-untyped-def]
    buf = bytearray(8)
    base = node_id << 5
    host.send(msg(base | 0x0B, codec.encode_set_controller_mode(bytearray(8), 1, 1)))
    host.send(msg(base | 0x07, codec.encode_set_axis_state(buf, frametable.CLOSED_LOOP_CONTROL)))
    ax = node.axes[node_id]
    assert _wait(lambda: ax.state == frametable.CLOSED_LOOP_CONTROL and ax.torque_mode)


def test_emulator_clamps_a_forged_1e6_torque_frame_and_disarms_on_nan() -> None:
    ch = f"t-{uuid.uuid4()}"
    hw = load_profile()
    emu, et = _emulator(ch, hw, watchdog_timeout=1.0)
    host = vbus(ch)
    try:
        _closed_loop(host, emu, 0)
        _closed_loop(host, emu, 1)
        ax0, ax1 = emu.axes
        host.send(msg(0x00E, codec.encode_input_torque(bytearray(8), 1e6)))
        assert _wait(lambda: ax0.torque_commands == 1)
        lim = hw.max_available_torque()  # N·m at the motor
        assert ax0.applied_torque() == lim and ax0.clamped_commands == 1
        host.send(msg(0x02E, codec.encode_input_torque(bytearray(8), -math.inf)))
        assert _wait(lambda: ax1.torque_commands == 1)
        assert ax1.applied_torque() == -lim and ax1.state == 8  # clamped
        host.send(msg(0x00E, codec.encode_input_torque(bytearray(8), math.nan)))
        assert _wait(lambda: ax0.error & AXIS_ERROR_MOTOR_FAILED)
        assert ax0.state == frametable.IDLE and ax0.applied_torque() == 0.0
        s = emu.summary()
        assert s["clamped_commands"] == [1, 1]
        assert s["drive_limits"]["torque_lim"] == hw.torque_lim
    finally:
        emu.stop()
        et.join(5)
        host.shutdown()


def test_the_velocity_limiters_count_is_of_internal_steps_however_they_are_cut() -> None:
    """Realtime integrates a step h in pieces up to each event; the limiter's count stays
    one per internal step it cut (taken at the step's last piece)."""
    node = _armed_node(direct(vel_limit=0.5))
    node.axes[0].set_input_torque(12.0, 0.0)
    for _ in range(100):  # at the limit: the limiter cuts every step
        node._advance_T()
    h = node.plant.cfg.h
    before = node.axes[0].vel_limited_steps
    node._substeps(1, False)  # one whole step
    assert node.axes[0].vel_limited_steps == before + 1
    for dt in (0.3 * h, 0.2 * h):  # one step in three pieces
        node._substeps(1, False, piece=dt, completes=False)
    node._substeps(1, False, piece=0.5 * h, completes=True)
    assert node.axes[0].vel_limited_steps == before + 2
    assert node.plant.part == 0.0
    node.bus.shutdown()


def _armed_node(hw: HardwareProfile, log: list[str] | None = None) -> EmulatorNode:
    """An emulator node (not running) with both axes in closed-loop torque mode."""
    plant = Plant(plant_config(get_scenario("paper"), 0))
    lines = log if log is not None else []
    node = EmulatorNode(vbus(f"t-{uuid.uuid4()}"), plant, EmulatorNodeConfig(),
                        log=lines.append, hardware=hw)  # fmt: skip
    for ax in node.axes:
        ax.set_controller_mode(frametable.TORQUE_CONTROL, frametable.INPUT_MODE_PASSTHROUGH)
        ax.set_axis_state(frametable.CLOSED_LOOP_CONTROL, 0.0)
    return node


def test_overspeed_trips_the_axis_as_odrive_does_and_the_wheel_coasts() -> None:
    hw = direct(vel_limit=0.5, enable_torque_mode_vel_limit=False)
    log: list[str] = []
    node = _armed_node(hw, log)
    node.axes[0].set_input_torque(3.0, 0.0)  # the right wheel only
    for _ in range(200):
        node._advance_T()
        if node.axes[0].error:
            break
    ax0, ax1 = node.axes
    assert ax0.error == AXIS_ERROR_CONTROLLER_FAILED
    assert ax0.controller_error == CONTROLLER_ERROR_OVERSPEED and ax0.state == frametable.IDLE
    trip = [line for line in log if "overspeed" in line]
    assert len(trip) == 1 and "axis 0 (right)" in trip[0], log
    at = float(trip[0].split("overspeed (")[1].split(" turns/s")[0])
    # tripped at the first internal step above vel_limit_tolerance·vel_limit = 0.6, not
    # later: within one internal step's speed gain (about 0.03 turns/s here)
    assert 0.6 <= at < 0.65
    assert ax1.error == 0 and ax1.state == frametable.CLOSED_LOOP_CONTROL  # per axis, as ODrive
    node._advance_T()
    assert node.plant.nu[0] != 0.0  # disarmed: the wheel coasts, no brake
    assert node.summary()["controller_errors"] == [CONTROLLER_ERROR_OVERSPEED, 0]
    node.bus.shutdown()


def test_torque_mode_velocity_limit_holds_the_wheel_below_the_trip() -> None:
    hw = direct(vel_limit=0.5)
    node = _armed_node(hw)
    node.axes[0].set_input_torque(12.0, 0.0)
    for _ in range(100):
        node._advance_T()
    assert node.axes[0].error == 0
    assert abs(node.plant.nu[0] / (2 * math.pi)) <= 0.5 * 1.2
    assert node.axes[0].vel_limited_steps > 0
    off = _armed_node(direct(vel_limit=0.5, enable_overspeed_error=False,
                             enable_torque_mode_vel_limit=False))  # fmt: skip
    off.axes[0].set_input_torque(3.0, 0.0)
    for _ in range(40):
        off._advance_T()
    assert off.axes[0].error == 0 and off.plant.nu[0] / (2 * math.pi) > 0.6  # as configured
    node.bus.shutdown()
    off.bus.shutdown()


# ------------------------------------------------------------ bounded safety timeouts

NODE_TIMEOUTS = ("startup_timeout", "lockstep_timeout", "heartbeat_timeout", "ack_timeout",
                 "sample_timeout", "stale_floor")  # fmt: skip
BAD = {"zero": "0.0", "negative": "-0.1", "nan": "nan", "inf": "inf", "huge": "1e300"}


def _bad_cases() -> list[tuple[str, str, str]]:
    cases = []
    for name in NODE_TIMEOUTS:
        for label, text in BAD.items():
            if name == "stale_floor" and label == "zero":
                continue  # 0 = no floor: the limit is stale_periods·T (docs/hardware.md)
            cases.append(("node", name, text))
        cases.append(("node", name, repr(CEILINGS[name] * 1.5)))
    for text in BAD.values():
        cases.append(("emulator", "watchdog_timeout", text))
    cases.append(("emulator", "watchdog_timeout", repr(CEILINGS["watchdog_timeout"] * 1.5)))
    for text in ("0", "-1", "101", "1e11"):
        cases.append(("node", "stale_periods", text))
    return cases


@pytest.mark.parametrize(("table", "key", "value"), _bad_cases())
def test_every_timeout_rejects_zero_negative_nan_inf_and_above_ceiling(
    tmp_path: Path, table: str, key: str, value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text(f"[{table}]\n{key} = {value}\n")
    cls = NodeConfig if table == "node" else EmulatorNodeConfig
    with pytest.raises(ConfigError, match=key):
        check_table(cls, load_table(str(cfg), table), table)
    commands = {"node": ("controller", "run", "jitter"), "emulator": ("emulator", "run")}[table]
    for cmd in commands:
        capsys.readouterr()
        code = main([cmd, "--config", str(cfg), "--seconds", "1", "--interface", "virtual",
                     "--channel", f"t-{uuid.uuid4()}"])  # fmt: skip
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2, (cmd, err)
        assert len(err) == 1 and err[0].startswith(f"dualcan {cmd}: error: ") and key in err[0]


def test_the_resulting_stale_limit_is_bounded(capsys: pytest.CaptureFixture[str]) -> None:
    # 50 periods of 50 ms = 2.5 s: above the 2 s ceiling of the stale limit
    code = main(["controller", "--stale-periods", "50", "--interface", "virtual",
                 "--channel", f"t-{uuid.uuid4()}"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "stale limit" in err and "ceiling" in err
    # 40 × 50 ms = 2 s is at the ceiling: accepted (checked without a bus)
    from firmware.nodeconfig import check_period_timeouts

    assert check_period_timeouts(NodeConfig(stale_periods=40), 0.05) == pytest.approx(2.0)


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--watchdog", "2s"],
        ["run", "--watchdog", "1e300"],
        ["emulator", "--watchdog", "1.5"],
        ["controller", "--stale-periods", "0"],
        ["controller", "--torque-limit", "nan"],
        ["controller", "--torque-limit", "inf"],
        ["controller", "--torque-limit", "-1"],
        ["controller", "--torque-limit", "13"],  # above the drives' 12 N·m
        ["run", "--torque-limit", "inf"],
        ["run", "--torque-limit", "0"],
        ["jitter", "--torque-limit", "13"],
        ["run", "--clock", "realtime", "--hardware", "none"],
        ["controller", "--clock", "realtime", "--hardware", "none"],
        ["jitter", "--hardware", "none"],
    ],
)
def test_bad_flags_exit_2_with_one_line(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    code = main([*argv, "--seconds", "1", "--interface", "virtual",
                 "--channel", f"t-{uuid.uuid4()}"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) in (1, 2) and err[-1].startswith(f"dualcan {argv[0]}: error: "), err


def test_profile_file_is_checked_strictly(tmp_path: Path) -> None:
    bad = tmp_path / "hw.toml"
    for text, key in (("torque_lim = inf", "torque_lim"), ("vel_limit = 0", "vel_limit"),
                      ("watchdog_timeout = 5.0", "watchdog_timeout"),
                      ("vel_limit_tolerance = 0.9", "vel_limit_tolerance"),
                      ("enable_watchdog = false", "enable_watchdog")):  # fmt: skip
        bad.write_text(text + "\n")
        with pytest.raises(ConfigError, match=key):
            load_profile(bad)
    assert load_profile().name == "odrive-d5065-10to1"


def test_every_command_to_the_axis_feeds_the_watchdog_as_on_odrive() -> None:
    """CANSimple::do_command feeds the watchdog before it looks at the command: the
    estimate RTRs keep an axis alive; silence, or frames for another node, do not."""
    now = [0.0]
    plant = Plant(plant_config(get_scenario("paper"), 0))
    cfg = EmulatorNodeConfig(watchdog_timeout=0.2)
    node = EmulatorNode(vbus(f"t-{uuid.uuid4()}"), plant, cfg, log=lambda s: None,
                        clock=lambda: now[0], hardware=load_profile())  # fmt: skip
    for ax in node.axes:
        ax.set_controller_mode(frametable.TORQUE_CONTROL, frametable.INPUT_MODE_PASSTHROUGH)
        ax.set_axis_state(frametable.CLOSED_LOOP_CONTROL, 0.0)
    rtr = can.Message(arbitration_id=0x009, is_extended_id=False, is_remote_frame=True, dlc=8)
    other = msg(frametable.arbitration_id(5, frametable.CMD_SET_INPUT_TORQUE), bytes(8))
    for _ in range(10):  # 1 s: RTRs to axis 0 every 0.1 s, only foreign frames for axis 1
        now[0] += 0.1
        node.handle(rtr)
        node.handle(other)
        node._check_watchdogs(now[0])
    assert node.axes[0].state == frametable.CLOSED_LOOP_CONTROL and node.axes[0].error == 0
    assert node.axes[1].error == frametable.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED
    node.bus.shutdown()
