"""Pre-flight before torque: the firmware checks what a careful engineer checks on a
bench, and refuses with a named reason and exit 6, having commanded nothing but zero
torque and IDLE. One test per refusal, each against an emulated drive that is wrong in
exactly that way; and a passing pre-flight records what it found and sends the limits."""

from __future__ import annotations

import dataclasses
import math
import threading
import uuid

import pytest
from support import Sniffer, vbus

from firmware.core.controller import Controller
from firmware.faults import Fault
from firmware.node import FirmwareNode
from firmware.nodeconfig import NodeConfig
from hil.scenario import controller_config, get_scenario, plant_config
from plant_emulator.config import EmulatorNodeConfig
from plant_emulator.node import EmulatorNode
from plant_emulator.physics.plant import Plant
from protocol import codec, frametable
from protocol.hardware import HardwareProfile, load_profile


class SilentEncoder(EmulatorNode):
    """A drive whose encoder estimates never answer (an unplugged encoder; run with its
    cyclic stream off, so that it is silent in every frame)."""

    def reply_rtr(self, side: int) -> None:
        if side == 1:
            return
        super().reply_rtr(side)


class NanEncoder(EmulatorNode):
    """A drive whose encoder estimate is NaN (a broken encoder; run with its cyclic
    stream off, so that the only estimate it gives is the NaN one)."""

    def reply_rtr(self, side: int) -> None:
        m = self._enc[side]
        codec.encode_encoder_estimates(m.data, math.nan, 0.0)
        self._send(m)


def _run(
    emulator: type[EmulatorNode] = EmulatorNode,
    drive: HardwareProfile | None = None,
    left_node: int = frametable.AXIS_LEFT,
    spoil: str | None = None,
    encoder_rate_ms: float = 10.0,
) -> tuple[FirmwareNode, Sniffer]:
    """A lockstep firmware against an emulator on a virtual bus, 0.4 s of run."""
    ch = f"pf-{uuid.uuid4()}"
    hw = load_profile()
    plant = Plant(plant_config(get_scenario("paper"), 0))
    emu = emulator(vbus(ch), plant, EmulatorNodeConfig(left_node=left_node, idle_exit=None,
                                                encoder_rate_ms=encoder_rate_ms),
                   log=lambda s: None, hardware=drive or hw)  # fmt: skip
    if spoil == "motor":
        emu.axes[1].motor_error = 0x10000
    elif spoil == "encoder":
        emu.axes[0].encoder_error = 0x2
    elif spoil == "axis":
        emu.axes[0].error = frametable.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED
    sniff = Sniffer(ch)
    et = threading.Thread(target=emu.run, daemon=True)
    et.start()
    ctrl = Controller(controller_config(get_scenario("paper"), "dual", 0,
                                        torque_limit=hw.torque_limit))  # fmt: skip
    fw = FirmwareNode(vbus(ch), ctrl, NodeConfig(seconds=0.4, startup_timeout=1.0,
                      preflight_timeout=0.5), log=lambda s: None, hardware=hw)  # fmt: skip
    try:
        fw.run()
    finally:
        emu.stop()
        et.join(5)
        sniff.close()
    return fw, sniff


def _commanded_nothing(sniff: Sniffer) -> None:
    """Only zero torques and IDLE went to the axes; no limits, no closed loop."""
    assert all(t == 0.0 for t in sniff.torques())
    for arb in (frametable.ID_SET_AXIS_STATE_RIGHT, frametable.ID_SET_AXIS_STATE_LEFT):
        assert all(codec.decode_set_axis_state(m.data) == frametable.IDLE for m in sniff.of(arb))
    assert not sniff.of(frametable.arbitration_id(0, frametable.CMD_SET_LIMITS))


@pytest.mark.parametrize(
    ("case", "reason"),
    [
        ("missing", "no heartbeat from axis 1 (left)"),
        ("axis", "pre-flight: axis 0 (right): latched axis error"),
        ("motor", "pre-flight: axis 1 (left): latched motor error 0x10000"),
        ("encoder", "pre-flight: axis 0 (right): latched encoder error 0x2"),
        ("voltage", "pre-flight: axis 0 (right): bus voltage 18.00 V outside"),
        ("silent", "pre-flight: axis 1 (left): no encoder estimate within 0.5 s"),
        ("nan", "pre-flight: axis 0 (right): non-finite (Get_Encoder_Estimates)"),
    ],
)
def test_each_refusal_is_a_named_startup_fault_with_nothing_commanded(
    case: str, reason: str
) -> None:
    kw: dict[str, object] = {}
    if case == "missing":
        kw["left_node"] = 5  # the left drive is not on the bus
    elif case in ("axis", "motor", "encoder"):
        kw["spoil"] = case
    elif case == "voltage":
        kw["drive"] = dataclasses.replace(load_profile(), vbus_ocv=18.0)  # a flat battery
    elif case == "silent":
        kw["emulator"], kw["encoder_rate_ms"] = SilentEncoder, 0.0
    elif case == "nan":
        kw["emulator"], kw["encoder_rate_ms"] = NanEncoder, 0.0
    fw, sniff = _run(**kw)  # type: ignore[arg-type]
    assert fw.fault == Fault.STARTUP and int(fw.fault) == 6
    assert fw.why.startswith(reason), fw.why
    assert fw.cycles == 0
    _commanded_nothing(sniff)
    if case == "voltage":
        assert fw.summary()["preflight"][0]["bus_voltage"] == pytest.approx(18.0)  # type: ignore[index]


def test_a_passing_preflight_records_what_it_found_and_sends_the_limits() -> None:
    fw, sniff = _run()
    assert fw.fault == Fault.NONE, fw.why
    hw = load_profile()
    for side, rec in enumerate(fw.summary()["preflight"]):  # type: ignore[arg-type]
        assert rec["axis_error"] == rec["motor_error"] == rec["encoder_error"] == 0
        assert rec["bus_voltage"] == pytest.approx(hw.vbus_ocv)
        assert all(math.isfinite(v) for v in rec["estimate"])
        assert rec["limits_sent"] == {"vel_limit": 40.0, "current_lim": 50.0}
        (lim,) = sniff.of(frametable.arbitration_id(side, frametable.CMD_SET_LIMITS))
        assert codec.decode_set_limits(lim.data) == (40.0, 50.0)
    # the limits and torque mode go out before closed loop is requested
    cmds = (0x07, 0x0B, 0x0F)
    order = [m.arbitration_id & 0x1F for m in sniff.frames if m.arbitration_id >> 5 == 0
             and not m.is_remote_frame and m.arbitration_id & 0x1F in cmds]  # fmt: skip
    assert order[:3] == [frametable.CMD_SET_LIMITS, frametable.CMD_SET_CONTROLLER_MODE,
                         frametable.CMD_SET_AXIS_STATE]  # fmt: skip


def test_the_request_frames_are_remote_frames_odrive_answers() -> None:
    _fw, sniff = _run()
    rtr = {m.arbitration_id for m in sniff.frames if m.is_remote_frame}
    for side in (0, 1):
        for cmd in (0x03, 0x04, 0x09, 0x17):
            assert frametable.arbitration_id(side, cmd) in rtr


class LossyReplies(EmulatorNode):
    """A drive on a bus that lost its first answer to each Get_ request of the left axis."""

    lost: set[int]

    def _answer(self, side: int, cmd: int) -> None:
        if side == 1 and cmd not in self.__dict__.setdefault("lost", set()):
            self.lost.add(cmd)  # this reply never reaches the firmware
            return
        super()._answer(side, cmd)


def test_a_lost_reply_is_asked_again_not_a_refused_axis() -> None:
    fw, sniff = _run(emulator=LossyReplies)
    assert fw.fault == Fault.NONE, fw.why
    for cmd in (frametable.CMD_GET_MOTOR_ERROR, frametable.CMD_GET_BUS_VOLTAGE_CURRENT):
        asked = [
            m
            for m in sniff.frames
            if m.arbitration_id == frametable.arbitration_id(1, cmd) and m.is_remote_frame
        ]
        assert len(asked) >= 2  # asked again after PREFLIGHT_RETRY
