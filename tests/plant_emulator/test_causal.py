"""The realtime twin is causal: a torque command moves the robot from its arrival, and an
estimate reports the robot at its instant, not at the last internal step h.

An ODrive applies a torque command in its next control cycle (8 kHz) and updates its
encoder estimate as often, so against a step h of 5 ms both are exact. The twin, on a
fake clock, is compared with a plant integrated by hand piece by piece."""

from __future__ import annotations

import copy
import struct

import can

from hil.scenario import get_scenario, plant_config
from plant_emulator.config import EmulatorNodeConfig
from plant_emulator.node import EmulatorNode
from plant_emulator.physics.plant import Plant
from protocol import codec, frametable

H = 0.005  # the paper scenario's internal step h [s]


class _Bus:
    """What the node sends, kept; nothing to receive (frames are handed to ``handle``)."""

    def __init__(self) -> None:
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                                     is_extended_id=False))  # fmt: skip

    def recv(self, timeout: float | None = None) -> None:
        return None


def _frame(node: int, cmd: int, data: bytes = b"", rtr: bool = False) -> can.Message:
    return can.Message(arbitration_id=node << 5 | cmd, data=data, is_extended_id=False,
                       is_remote_frame=rtr, dlc=8 if rtr else len(data))  # fmt: skip


def _twin() -> tuple[EmulatorNode, _Bus, list[float]]:
    """A realtime twin in closed loop, its robot started at fake time 0 (as its loop
    starts it once both axes are in closed loop)."""
    clock, bus = [0.0], _Bus()
    node = EmulatorNode(
        bus,  # type: ignore[arg-type]
        Plant(plant_config(get_scenario("paper"), 0)),
        EmulatorNodeConfig(
            clock="realtime", idle_exit=None, watchdog_timeout=1.0, estimate_capacity=16
        ),
        log=lambda s: None,
        clock=lambda: clock[0],
    )
    for n in (0, 1):
        node.handle(_frame(n, 0x0B, struct.pack("<II", 1, 1)))  # torque control
        node.handle(_frame(n, 0x07, struct.pack("<I", frametable.CLOSED_LOOP_CONTROL)))
    assert node.closed_loop
    node.armed, node._t0, node._tick = True, 0.0, 0  # what _run_realtime does on arming
    return node, bus, clock


def _torque_at(node: EmulatorNode, clock: list[float], t: float, tau: float) -> None:
    clock[0] = t
    for n in (0, 1):
        node.handle(_frame(n, 0x0E, codec.encode_input_torque(bytearray(8), tau)))


def test_a_torque_moves_the_robot_from_its_arrival_not_from_its_step() -> None:
    node, _bus, clock = _twin()
    ref, retro = copy.deepcopy(node.plant), copy.deepcopy(node.plant)  # noise stream too
    _torque_at(node, clock, 0.0, 0.5)
    _torque_at(node, clock, 0.4 * H, -0.5)  # inside the first step h
    clock[0] = H
    node._catch_up(H)

    # +0.5 until the command at 0.4 h, -0.5 after it
    ref.advance_piece(0.5, 0.5, 0.4 * H, completes=False)
    ref.advance_piece(-0.5, -0.5, H - 0.4 * H, completes=True)
    assert node.plant.state == ref.state
    assert node.plant.steps == 1 and node.plant.part == 0.0

    # the new command over the whole step: what integrating by whole steps did
    retro.advance(-0.5, -0.5, n_steps=1)
    assert node.plant.state != retro.state


def test_an_estimate_reports_the_robot_at_its_instant() -> None:
    node, bus, clock = _twin()
    ref = copy.deepcopy(node.plant)
    _torque_at(node, clock, 0.0, 0.5)
    clock[0] = 1.7 * H  # between two steps h
    node.handle(_frame(0, 0x09, rtr=True))  # Get_Encoder_Estimates, remote frame

    ref.advance_piece(0.5, 0.5, H, completes=True)
    at_tick = copy.deepcopy(ref).encoders()  # what a reading of the last step h would say
    ref.advance_piece(0.5, 0.5, 1.7 * H - H, completes=False)
    pos, vel = codec.decode_encoder_estimates(bus.sent[-1].data)
    pr, _pl, vr, _vl = ref.encoders()
    assert (pos, vel) == (pr, vr)
    assert vel != at_tick[2]  # (the position, in whole encoder counts, has not moved yet)
    assert node.plant.steps == 1 and node.plant.part > 0.0


def test_an_estimate_counts_a_command_only_once_time_has_passed_under_it() -> None:
    node, _bus, clock = _twin()
    _torque_at(node, clock, 0.3 * H, 0.5)  # the robot integrated to 0.3 h, then it acts
    node.handle(_frame(0, 0x09, rtr=True))  # the same instant: nothing ran under it yet
    clock[0] = 0.3 * H + 1e-4
    node.handle(_frame(0, 0x09, rtr=True))  # 100 µs later: the state holds it
    applied = node.records.estimate_arrays()["est_applied"]
    assert list(applied[-2:]) == [0, 1]
