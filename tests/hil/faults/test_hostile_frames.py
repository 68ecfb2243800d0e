"""Hostile input into both nodes' receive paths (frames of hil.faults.fuzzframes).

* 10^5 seeded hostile frames into ``FirmwareNode.handle`` and ``EmulatorNode.handle``
  (in process, a stub bus): no exception escapes, every frame is counted once by kind
  and once as dropped/consumed/foreign; hypothesis adds arbitrary frames;
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware.core.controller import Controller
from firmware.node import FirmwareNode
from firmware.nodeconfig import NodeConfig
from hil.faults.fuzzframes import FrameFuzzer
from hil.scenario import controller_config, get_scenario, plant_config
from plant_emulator.axis import AXIS_ERROR_MOTOR_FAILED
from plant_emulator.config import EmulatorNodeConfig
from plant_emulator.node import EmulatorNode
from plant_emulator.physics.plant import Plant
from protocol import codec, framekinds, frametable

ROOT = Path(__file__).resolve().parents[3]
N_FUZZ = 100_000


class StubBus(can.BusABC):
    """Receives nothing; keeps what is sent."""

    def __init__(self) -> None:
        super().__init__(channel="stub")
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False


def firmware_node() -> FirmwareNode:
    sc = get_scenario("paper")
    ctrl = Controller(controller_config(sc, "dual", 0))
    return FirmwareNode(StubBus(), ctrl, NodeConfig(), log=lambda s: None)


def emulator_node(clock: str = "lockstep") -> EmulatorNode:
    plant = Plant(plant_config(get_scenario("paper"), 0))
    return EmulatorNode(StubBus(), plant, EmulatorNodeConfig(clock=clock), log=lambda s: None)


def assert_firmware_accounts(node: FirmwareNode, n: int) -> None:
    assert node.rx_total == n
    assert int(node.counts.sum()) == n  # one kind per frame
    assert int(node.dropped.sum()) + node.consumed + node.foreign == n
    s = node.summary()
    assert sum(s["rx_by_kind"].values()) == n
    assert sum(s["dropped"].values()) + s["consumed"] + s["foreign"] == n


def assert_emulator_accounts(node: EmulatorNode, n: int) -> None:
    assert node.rx_total == n
    assert int(node.counts.sum()) + sum(node.not_emulated.values()) == n  # one kind per frame
    assert int(node.dropped.sum()) + node.consumed + node.foreign == n
    s = node.summary()
    assert sum(s["rx_by_kind"].values()) == n
    assert sum(s["dropped"].values()) + s["consumed"] + s["foreign"] == n


# ------------------------------------------------------------ 2: receive paths


def test_firmware_receive_path_survives_1e5_hostile_frames() -> None:
    node = firmware_node()
    fz = FrameFuzzer("all", seed=11, error_frames=True, fd=True)
    sent = dict.fromkeys(fz.kinds, 0)
    t0 = time.perf_counter()
    for _ in range(N_FUZZ):
        kind, msg = fz.next()
        sent[kind] += 1
        node.handle(msg)  # must never raise
    dt = time.perf_counter() - t0
    assert_firmware_accounts(node, N_FUZZ)
    assert sum(sent.values()) == N_FUZZ and all(sent.values())
    # no hostile encoder estimate was ever stored (all are NaN/inf/absurd), and what the
    # firmware holds is finite
    assert node.enc_count == [0, 0]
    assert all(map(math.isfinite, node.enc_pos + node.enc_vel))
    d = node.summary()["dropped"]
    assert d["non-finite"] > 0 and d["out-of-range"] > 0 and d["bad-length"] > 0
    assert d["unknown-id"] > 0
    assert node.summary()["dropped"]["non-finite"] + d["out-of-range"] == sent["encoder"]
    assert node.hb_count[0] + node.hb_count[1] == sent["heartbeat"]  # forged, but well-formed
    assert not node.bus.sent  # receiving never sends
    print(f"firmware handle: {dt / N_FUZZ * 1e6:.1f} us/frame")


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_emulator_receive_path_survives_1e5_hostile_frames(clock: str) -> None:
    node = emulator_node(clock)
    fz = FrameFuzzer("all", seed=12, error_frames=True, fd=True)
    sent = dict.fromkeys(fz.kinds, 0)
    for i in range(N_FUZZ):
        kind, msg = fz.next()
        sent[kind] += 1
        node.handle(msg)
        if i % 1000 == 0:  # the node's own periodic work between frames
            node._check_watchdogs(node.now())
    assert_emulator_accounts(node, N_FUZZ)
    for ax in node.axes:
        assert math.isfinite(ax.input_torque) and math.isfinite(ax.applied_torque())
    # NaN torques disarmed the axes as on ODrive (MODULATION_IS_NAN: MOTOR_FAILED)
    assert all(ax.error & AXIS_ERROR_MOTOR_FAILED for ax in node.axes)
    # RTR requests for the estimates: answered (realtime) or counted as ignored (lockstep)
    rtr = node.rtr_replies + node.rtr_ignored
    assert 0 < rtr <= sent["rtr"]
    assert all(math.isfinite(v) for v in node.plant.nu)


def _message(draw_id: int, ext: bool, rtr: bool, err: bool, fd: bool, data: bytes) -> can.Message:
    return can.Message(
        arbitration_id=draw_id if ext else draw_id & 0x7FF,
        is_extended_id=ext,
        is_remote_frame=rtr and not fd,
        is_error_frame=err,
        is_fd=fd,
        dlc=len(data) if not rtr else min(len(data), 8),
        data=None if rtr and not fd else data,
    )


frames = st.lists(
    st.builds(
        _message,
        st.integers(0, 0x1FFFFFFF)
        | st.sampled_from(sorted(set(framekinds.DEFAULT_CLASSIFIER.ids))),
        st.booleans(),
        st.booleans(),
        st.booleans(),
        st.booleans(),
        st.binary(max_size=64),
    ),
    max_size=60,
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frames)
def test_any_frame_sequence_is_counted_exactly_once(batch: list[can.Message]) -> None:
    fw, emu = firmware_node(), emulator_node("realtime")
    for msg in batch:
        fw.handle(msg)
        emu.handle(msg)
    assert_firmware_accounts(fw, len(batch))
    assert_emulator_accounts(emu, len(batch))


def test_firmware_rejects_bad_estimates_at_decode() -> None:
    node = firmware_node()
    enc = frametable.ID_ENCODER_RIGHT
    for pos, vel, reason in [
        (math.nan, 0.0, "non-finite"),
        (0.0, math.inf, "non-finite"),
        (0.0, -math.inf, "non-finite"),
        (0.0, 1e4, "out-of-range"),  # > max_speed turns/s
        (2e7, 0.0, "out-of-range"),  # > max_position turns
    ]:
        before = dict(node.summary()["dropped"])
        data = codec.encode_encoder_estimates(bytearray(8), pos, vel)
        node.handle(can.Message(arbitration_id=enc, is_extended_id=False, data=data))
        after = node.summary()["dropped"]
        assert after[reason] == before[reason] + 1
    assert node.enc_count == [0, 0]
    data = codec.encode_encoder_estimates(bytearray(8), 1.5, -2.0)
    node.handle(can.Message(arbitration_id=enc, is_extended_id=False, data=data))
    assert node.enc_count == [1, 0] and node.enc_pos[0] == 1.5 and node.enc_vel[0] == -2.0


def test_emulator_nan_torque_latches_motor_failed_and_idle() -> None:
    node = emulator_node()
    for side in (0, 1):
        node.axes[side].set_controller_mode(
            frametable.TORQUE_CONTROL, frametable.INPUT_MODE_PASSTHROUGH
        )
        node.axes[side].set_axis_state(frametable.CLOSED_LOOP_CONTROL, node.now())
    tq = frametable.ID_TORQUE_LEFT
    node.handle(can.Message(arbitration_id=tq, is_extended_id=False,
                            data=codec.encode_input_torque(bytearray(8), 2.0)))  # fmt: skip
    assert node.axes[1].applied_torque() == 2.0
    nan = bytearray(b"\x00\x00\xc0\x7f") + bytearray(4)
    node.handle(can.Message(arbitration_id=tq, is_extended_id=False, data=nan))
    left, right = node.axes[1], node.axes[0]
    assert left.error & AXIS_ERROR_MOTOR_FAILED and left.state == frametable.IDLE
    assert left.applied_torque() == 0.0
    assert right.state == frametable.CLOSED_LOOP_CONTROL and right.error == 0  # only that axis
    # the latched error refuses closed loop until cleared (by a person)
    node.axes[1].set_axis_state(frametable.CLOSED_LOOP_CONTROL, node.now())
    assert left.state == frametable.IDLE


def test_emulator_ignores_frames_for_other_nodes() -> None:
    node = emulator_node()
    for side in (0, 1):
        node.axes[side].set_controller_mode(
            frametable.TORQUE_CONTROL, frametable.INPUT_MODE_PASSTHROUGH
        )
        node.axes[side].set_axis_state(frametable.CLOSED_LOOP_CONTROL, node.now())
    n = 0
    for other in (2, 5, 0x0F, 0x20, 0x3F):
        for cmd, data in [
            (frametable.CMD_ESTOP, b""),
            (
                frametable.CMD_SET_AXIS_STATE,
                codec.encode_set_axis_state(bytearray(8), frametable.IDLE),
            ),
            (frametable.CMD_SET_INPUT_TORQUE, b"\x00\x00\xc0\x7f" + bytes(4)),
        ]:
            node.handle(can.Message(arbitration_id=frametable.arbitration_id(other, cmd),
                                    is_extended_id=False, data=data))  # fmt: skip
            n += 1
    assert all(ax.state == frametable.CLOSED_LOOP_CONTROL and ax.error == 0 for ax in node.axes)
    assert node.summary()["dropped"]["unknown-id"] == n and node.consumed == 0


def test_emulator_watchdog_zeroes_torque() -> None:
    t = [100.0]
    plant = Plant(plant_config(get_scenario("paper"), 0))
    node = EmulatorNode(StubBus(), plant, EmulatorNodeConfig(watchdog_timeout=0.2),
                        log=lambda s: None, clock=lambda: t[0])  # fmt: skip
    for ax in node.axes:
        ax.set_controller_mode(frametable.TORQUE_CONTROL, frametable.INPUT_MODE_PASSTHROUGH)
        ax.set_axis_state(frametable.CLOSED_LOOP_CONTROL, t[0])
        ax.set_input_torque(3.0, t[0])
    t[0] += 0.19
    node._check_watchdogs(t[0])
    assert all(ax.applied_torque() == 3.0 for ax in node.axes)
    t[0] += 0.02
    node._check_watchdogs(t[0])
    for ax in node.axes:
        assert ax.state == frametable.IDLE and ax.applied_torque() == 0.0
        assert ax.error & frametable.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED
    assert node.summary()["watchdog_trips"] == [t[0], t[0]]
    # the error went out at once in a heartbeat
    hb = [m for m in node.bus.sent if m.arbitration_id == frametable.ID_HEARTBEAT_RIGHT]
    assert codec.decode_heartbeat(hb[-1].data) == (frametable.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED, 1)
