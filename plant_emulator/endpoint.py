"""The CANSimple endpoint of the emulated drives: what comes in, what is answered.

The one place the emulator speaks the protocol, as ``communication/can/can_simple.cpp``
is on an ODrive: every received frame is classified and dropped, counted or handed
to its axis (:meth:`CanSimpleEndpoint.handle`); every ``Get_`` request of ODrive's DBC
is answered (RTR or DLC 0) in motor-shaft units; and every frame the node sends
(heartbeats, encoder estimates, Sim_Pose truth, the last heartbeats when the bus is
lost) is encoded and sent here. What an
ODrive accepts beyond the DBC is :mod:`plant_emulator.cansimple`'s; when a frame is
sent is the clocks' (:mod:`plant_emulator.stepping`). Its own room because it changes
with the protocol, not with the physics or the clocks.

A mixin of :class:`plant_emulator.node.EmulatorNode`: its methods are the node's own,
so the per-frame and per-step paths call them without a layer in between.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import can
import numpy as np

from plant_emulator import cansimple
from plant_emulator.gearbox import battery
from protocol import codec, framekinds, frametable, telemetry

if TYPE_CHECKING:
    from plant_emulator.axis import EmulatedAxis
    from plant_emulator.config import EmulatorNodeConfig
    from plant_emulator.cyclic import Periodic
    from plant_emulator.gearbox import Gearbox
    from plant_emulator.physics.plant import Plant
    from plant_emulator.records import Records
    from protocol.hardware import HardwareProfile
    from protocol.onemaster import SecondSenderWatch

TWO_PI = 2.0 * math.pi

#: kinds of the commands an emulated axis acts on (right wheel; left is +1)
_COMMAND_KINDS = frozenset(
    (framekinds.ESTOP_RIGHT, framekinds.SET_AXIS_STATE_RIGHT, framekinds.SET_CONTROLLER_MODE_RIGHT,
     framekinds.TORQUE_RIGHT, framekinds.CLEAR_ERRORS_RIGHT, framekinds.SET_LIMITS_RIGHT)
)  # fmt: skip
#: the kind each Get_ request is counted under (its reply's kind, right wheel)
_GET_KIND = {
    frametable.CMD_GET_MOTOR_ERROR: framekinds.MOTOR_ERROR_RIGHT,
    frametable.CMD_GET_ENCODER_ERROR: framekinds.ENCODER_ERROR_RIGHT,
    frametable.CMD_GET_SENSORLESS_ERROR: framekinds.SENSORLESS_ERROR_RIGHT,
    frametable.CMD_GET_ENCODER_ESTIMATES: framekinds.ENCODER_RIGHT,
    frametable.CMD_GET_ENCODER_COUNT: framekinds.ENCODER_COUNT_RIGHT,
    frametable.CMD_GET_IQ: framekinds.IQ_RIGHT,
    frametable.CMD_GET_SENSORLESS_ESTIMATES: framekinds.SENSORLESS_ESTIMATES_RIGHT,
    frametable.CMD_GET_BUS_VOLTAGE_CURRENT: framekinds.BUS_VOLTAGE_CURRENT_RIGHT,
    frametable.CMD_GET_CONTROLLER_ERROR: framekinds.CONTROLLER_ERROR_RIGHT,
}


def _msg(arb_id: int, dlc: int = 8) -> can.Message:
    return can.Message(arbitration_id=arb_id, is_extended_id=False, data=bytearray(dlc))


class CanSimpleEndpoint:
    """The frames of both emulated axes, in and out (see the module docstring)."""

    if TYPE_CHECKING:  # the node's, set in EmulatorNode.__init__
        bus: can.BusABC
        plant: Plant
        cfg: EmulatorNodeConfig
        axes: tuple[EmulatedAxis, EmulatedAxis]
        gearbox: Gearbox
        supply: HardwareProfile
        one_master: SecondSenderWatch
        records: Records
        hb_wall: Periodic
        now: Callable[[], float]
        log: Callable[[str], None]
        fresh: list[bool]
        armed: bool
        sim_step: int
        published: int
        exit_reason: str
        _integrated: list[int]

        def stop(self, reason: str = "stopped") -> None: ...
        def _wake(self, now: float) -> bool: ...
        def _drain_events(self) -> None: ...
        def _catch_up(self, now: float) -> None: ...

    def _init_endpoint(self, cfg: EmulatorNodeConfig) -> None:
        """The classifier, the frames sent (allocated once) and the receive counters."""
        self.classifier = framekinds.FrameClassifier(right=cfg.right_node, left=cfg.left_node)
        ids = self.classifier.ids
        self._hb = (_msg(ids[framekinds.HEARTBEAT_RIGHT]), _msg(ids[framekinds.HEARTBEAT_LEFT]))
        self._enc = (_msg(ids[framekinds.ENCODER_RIGHT]), _msg(ids[framekinds.ENCODER_LEFT]))
        #: arbitration id of a Get_ request -> (side, command): answered as an ODrive does
        self._get_of = {
            self.classifier.axis_id(side, cmd): (side, cmd)
            for side in (0, 1)
            for cmd in frametable.GET_COMMANDS
        }
        self._reply = {cmd: _msg(0) for cmd in frametable.GET_COMMANDS}  # data set at reply
        #: Get_ requests answered, by ODrive name
        self.answered: dict[str, int] = {}
        self._node_side = {cfg.right_node: 0, cfg.left_node: 1}
        #: CANSimple commands received that the emulator does not emulate, by ODrive name
        self.not_emulated: dict[str, int] = {}
        self._pose_xy = _msg(frametable.ID_SIM_POSE_XY)
        self._pose_phi = _msg(frametable.ID_SIM_POSE_PHI)
        self.counts = np.zeros(framekinds.N_KINDS, dtype=np.int64)  # frames received per kind
        #: malformed frames dropped: [bad length, unknown id]; every frame is exactly one of
        #: dropped, consumed (a command to our axes, or an RTR for their estimates, counted
        #: under the encoder kind it requests) or foreign
        self.dropped = np.zeros(2, dtype=np.int64)
        self.consumed = 0
        self.rx_total = 0
        self.foreign = 0  # well-formed frames that are not commands to our axes
        self.tx_errors = 0
        self.rtr_replies = 0
        self.rtr_ignored = 0
        self._last_rx = self.now()

    # --------------------------------------------------------------- receiving
    def handle(self, msg: can.Message) -> None:
        """One received frame: classify, decode, act. Never raises on bad input."""
        self.rx_total += 1
        self._last_rx = self.now()
        self.one_master.check(msg)  # counted; the loop stops the drives (_check_one_master)
        self._wake(self._last_rx)
        if msg.is_remote_frame and not msg.is_extended_id:
            got = self._get_of.get(msg.arbitration_id)
            if got is not None:
                self._answer(*got)
                return
        kind = self.classifier.classify_message(msg)
        data: bytes | bytearray = msg.data
        if kind < framekinds.AXIS_KIND_FIRST and not (msg.is_extended_id or msg.is_error_frame):
            kind, data = self._as_odrive(msg, kind)
            if kind < 0:  # answered or counted by name
                return
        self.counts[kind] += 1
        if kind < framekinds.AXIS_KIND_FIRST:  # UNKNOWN or BAD_LENGTH
            self.dropped[0 if kind == framekinds.BAD_LENGTH else 1] += 1
            return
        side = kind & 1
        base = kind & ~1
        axis = self.axes[side] if base in _COMMAND_KINDS else None
        if axis is not None:
            self.consumed += 1  # a command to one of our axes (the classifier checked the DLC)
            self._sync(self._last_rx)  # realtime: the old command held until this one
            axis.feed(self._last_rx)
        if base == framekinds.TORQUE_RIGHT and axis is not None:
            t = codec.decode_input_torque(data)
            if t is not None:
                axis.set_input_torque(t, self.now())
                if math.isfinite(t):
                    self.fresh[side] = True
        elif base == framekinds.SET_AXIS_STATE_RIGHT and axis is not None:
            s = codec.decode_set_axis_state(data)
            if s is not None:
                axis.set_axis_state(s, self.now())
        elif base == framekinds.SET_CONTROLLER_MODE_RIGHT and axis is not None:
            m = codec.decode_set_controller_mode(data)
            if m is not None:
                axis.set_controller_mode(*m)
        elif base == framekinds.ESTOP_RIGHT and axis is not None:
            axis.estop()
        elif base == framekinds.CLEAR_ERRORS_RIGHT and axis is not None:
            axis.clear_errors()
        elif base == framekinds.SET_LIMITS_RIGHT and axis is not None:
            lims = codec.decode_set_limits(data)
            if lims is not None:
                axis.set_limits(*lims)
        else:  # heartbeats/encoders from someone else, telemetry, truth: not ours
            self.foreign += 1
        self._drain_events()

    def _as_odrive(self, msg: can.Message, kind: int) -> tuple[int, bytes | bytearray]:
        """A frame to one of our axes the DBC does not describe, taken as an ODrive would
        (plant_emulator.cansimple): (kind, payload), or kind -1 once it is answered or
        counted by name."""
        side = self._node_side.get(msg.arbitration_id >> 5)
        if side is None or msg.is_remote_frame:
            return kind, msg.data
        cmd = msg.arbitration_id & 0x1F
        verdict = cansimple.odrive_frame(cmd, len(msg.data))
        if verdict == cansimple.ACCEPT:
            return cansimple.kind_of(cmd, side), cansimple.padded(msg.data)
        if verdict == cansimple.NOT_EMULATED:
            self.axes[side].feed(self._last_rx)  # any command feeds ODrive's watchdog
        if verdict == cansimple.REQUEST:
            self._answer(side, cmd)
            return -1, msg.data
        if verdict == cansimple.NOT_EMULATED:
            name = cansimple.ODRIVE_COMMANDS[cmd]
            self.not_emulated[name] = self.not_emulated.get(name, 0) + 1
            self.foreign += 1  # well-formed, not a command this emulator acts on
            return -1, msg.data
        return kind, msg.data

    def _answer(self, side: int, cmd: int) -> None:
        """A Get_ request (RTR or DLC 0) to one axis: it feeds the watchdog
        (``do_command`` calls ``watchdog_feed()`` first) and is answered as
        can_simple.cpp's ``get_*_callback`` does, in motor-shaft units."""
        ax = self.axes[side]
        self.counts[_GET_KIND[cmd] + side] += 1
        self.consumed += 1
        ax.feed(self._last_rx)
        name = cansimple.ODRIVE_COMMANDS[cmd]
        self.answered[name] = self.answered.get(name, 0) + 1
        if cmd == frametable.CMD_GET_ENCODER_ESTIMATES:
            self.reply_rtr(side)
            return
        msg = self._reply[cmd]
        msg.arbitration_id = self.classifier.axis_id(side, cmd)
        self._encode_reply(side, cmd, msg.data)
        self._send(msg)

    def _encode_reply(self, side: int, cmd: int, buf: bytearray) -> None:
        ax = self.axes[side]
        if cmd == frametable.CMD_GET_MOTOR_ERROR:
            codec.encode_motor_error(buf, ax.motor_error)
        elif cmd == frametable.CMD_GET_ENCODER_ERROR:
            codec.encode_u32_reply(buf, ax.encoder_error)
        elif cmd == frametable.CMD_GET_SENSORLESS_ERROR:
            codec.encode_u32_reply(buf, ax.sensorless_error)
        elif cmd == frametable.CMD_GET_CONTROLLER_ERROR:
            codec.encode_u32_reply(buf, ax.controller_error)
        elif cmd == frametable.CMD_GET_IQ:
            iq = ax.iq()  # ideal current control: measured = setpoint
            codec.encode_iq(buf, iq, iq)
        elif cmd == frametable.CMD_GET_BUS_VOLTAGE_CURRENT:
            codec.encode_bus_voltage_current(
                buf, *battery(self.supply, sum(a.electrical_power() for a in self.axes))
            )
        else:  # the encoder's count and the sensorless PLL: from the state now
            self._sync()
            theta, nu = self.plant.state[3 + side], self.plant.state[5 + side]
            turns = theta / TWO_PI * self.gearbox.ratio
            if cmd == frametable.CMD_GET_ENCODER_COUNT:
                cpr = self.gearbox.cpr or self.plant.cfg.encoder.cpr
                shadow = math.floor(turns * cpr + 0.5)
                codec.encode_encoder_count(buf, shadow, shadow % cpr)
            else:  # Get_Sensorless_Estimates: electrical phase [rad], rate [turns/s]
                phase = math.remainder(TWO_PI * self.supply.pole_pairs * turns, TWO_PI)
                codec.encode_sensorless_estimates(buf, phase, self.gearbox.motor_rate(nu))

    def _sync(self, now: float | None = None) -> None:
        """Realtime: the robot integrated up to now (or ``now``) before a reading or a
        command: the old command held until then."""
        if self.cfg.clock == "realtime" and self.armed:
            self._catch_up(self.now() if now is None else now)

    def reply_rtr(self, side: int) -> None:
        """Answer a remote (RTR) request for Get_Encoder_Estimates of one axis, in motor
        units. Lockstep, once stepping: ignored (the node publishes by step; an extra
        pair would desync). Before the robot runs (the firmware's pre-flight) the wheels
        rest: the reading of the state the robot stands in, the same as the cyclic
        stream's and the first step's (its noise is drawn once), so the run's seeded
        noise stream is the same whoever asked."""
        if self.cfg.clock == "realtime" and self.armed:
            self._catch_up(self.now())
        elif self.cfg.clock == "lockstep" and self.armed:
            self.rtr_ignored += 1
            return
        pr, pl, vr, vl = self.gearbox.encoders(self.plant)
        msg = self._enc[side]
        codec.encode_encoder_estimates(msg.data, pl if side else pr, vl if side else vr)
        self.records.estimate(side, msg, self._integrated[side])
        self._send(msg)
        self.rtr_replies += 1

    # ------------------------------------------------------------------ sending
    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self.tx_errors += 1
            if self.tx_errors == 1:
                self.log(f"dualcan emulator: send failed: {exc}")
            if self.tx_errors > 100:
                self.stop(f"bus error: {exc}")

    def send_heartbeats(self) -> None:
        """Both axes' heartbeats (none if ``heartbeat_rate_ms`` is 0, as on an ODrive)."""
        if not self.hb_wall.on:
            return
        for ax, msg in zip(self.axes, self._hb):
            codec.encode_heartbeat(msg.data, ax.error, ax.state)
            self._send(msg)

    def _publish_estimates(self) -> None:
        pr, pl, vr, vl = self.gearbox.encoders(self.plant)
        codec.encode_encoder_estimates(self._enc[0].data, pr, vr)
        codec.encode_encoder_estimates(self._enc[1].data, pl, vl)
        self.records.estimate(0, self._enc[0], self._integrated[0])
        self._send(self._enc[0])
        self.records.estimate(1, self._enc[1], self._integrated[1])
        self._send(self._enc[1])
        self.published += 1

    def _publish_truth_frames(self) -> None:
        x, y, phi = self.plant.true_pose
        telemetry.encode_sim_pose_xy(self._pose_xy.data, x, y)
        telemetry.encode_sim_pose_phi(self._pose_phi.data, phi, self.sim_step)
        self._send(self._pose_xy)
        self._send(self._pose_phi)

    def _bus_lost(self) -> None:
        """The bus failed: both axes IDLE (torque 0), as a drive that loses its bus would
        under its watchdog; one last heartbeat saying so, and one line saying whether
        it could be sent."""
        now = self.now()
        for ax in self.axes:
            ax.set_axis_state(frametable.IDLE, now)
        self._drain_events()
        before = self.tx_errors
        for ax, msg in zip(self.axes, self._hb):
            codec.encode_heartbeat(msg.data, ax.error, ax.state)
            try:
                self.bus.send(msg)
            except Exception:  # the bus is gone: counted, said below
                self.tx_errors += 1
        sent = "sent" if self.tx_errors == before else "could not be sent"
        self.log(
            f"dualcan emulator: {self.exit_reason.removeprefix('bus error: ')}: the bus "
            f"connection was lost; axes IDLE, torque 0; their IDLE heartbeats {sent}"
        )
