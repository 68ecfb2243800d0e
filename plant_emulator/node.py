"""The plant-emulator node: two ODrive-like axes and the robot behind them, on CAN.

Two clocks (DESIGN.md):

Cyclic messages, as an ODrive 0.5.x sends them (:mod:`plant_emulator.cyclic`):
Heartbeat every ``heartbeat_rate_ms`` and Get_Encoder_Estimates every
``encoder_rate_ms`` (defaults 100 and 10, 0 = off), in every axis state, from the
moment the node starts.

* **lockstep**: once both axes are in CLOSED_LOOP_CONTROL the node publishes the
  encoder estimates of step 0; from then on it advances the robot by exactly T of
  simulated time when it has received a torque command for *both* axes since its
  last publication, then publishes both estimates of the next step: that pair is
  the step's sample, and the cyclic encoder stream while the robot steps (the
  instants inside an interval are never observed). Heartbeats follow simulated
  time while stepping; whenever the robot does not step (before closed loop, after
  it; heartbeats also whenever none went out for a heartbeat period of wall time)
  the cyclic frames follow wall time, reporting the robot as it stands (docs/architecture.md,
  "Departures"). Same seed ⇒ the same frames while stepping, on any transport.
* **realtime**: from the moment both axes are in closed loop the robot is integrated
  in wall time, one internal step h per tick on an absolute monotonic grid (ticks
  missed in a stall are caught up: the robot keeps moving while we were not
  looking); torques are applied by zero-order hold as they arrive; the cyclic
  frames follow wall time in every state; a remote (RTR) request for
  Get_Encoder_Estimates is answered at once with the robot integrated up to that
  instant, as CANSimple allows (the firmware's ``rtr`` feedback source samples this
  way at each deadline; its ``cyclic`` source uses the newest cyclic estimate).
  The true pose is recorded on the simulated-time grid k·T.

The axes speak what an ODrive with the hardware profile's configuration speaks:
motor-shaft units (turns, turns/s, N·m at the motor) through the profile's gearbox
(:mod:`plant_emulator.gearbox`; the physics stays at the wheel), every ``Get_`` request
of ODrive's DBC answered (RTR or DLC 0), ``Set_Limits`` applied.

The torque watchdog runs on wall time in both clocks, as a drive's runs on the drive:
after a freeze of this process longer than the watchdog the axes come back with it
expired, before any queued command is taken or any step integrated (:meth:`_wake`).
Frames for other nodes are ignored; malformed frames are counted and dropped. The true
pose is published (Sim_Pose frames) for logs and kept, at float64, for the run's cost
(``truth``).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections.abc import Callable

import can
import numpy as np

from plant_emulator import cansimple
from plant_emulator.axis import EmulatedAxis
from plant_emulator.config import EmulatorNodeConfig
from plant_emulator.cyclic import Periodic
from plant_emulator.gearbox import Gearbox, battery
from plant_emulator.physics.plant import Plant
from protocol import codec, framekinds, frametable, telemetry
from protocol.hardware import HardwareProfile, load_profile
from protocol.onemaster import SecondSenderWatch, emulator_own_ids, emulator_request_ids
from protocol.status import StatusWriter

TWO_PI = 2.0 * math.pi
#: ODrive 0.5's ``ODrive.Can.Error`` DUPLICATE_CAN_IDS: another node uses our ids
CAN_ERROR_DUPLICATE_CAN_IDS = 0x1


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


class EmulatorNode:
    """Run the emulator on ``bus`` until stopped; see the module docstring."""

    def __init__(
        self,
        bus: can.BusABC,
        plant: Plant,
        cfg: EmulatorNodeConfig,
        status: StatusWriter | None = None,
        log: Callable[[str], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        hardware: HardwareProfile | None = None,
    ) -> None:
        self.bus, self.plant, self.cfg = bus, plant, cfg
        self.hardware = hardware  # None: no drive limits (the paper's simulation)
        self.status = status or StatusWriter(None, "emulator")
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.now = clock
        self.classifier = framekinds.FrameClassifier(right=cfg.right_node, left=cfg.left_node)
        wd = cfg.watchdog_timeout
        if wd is None:
            wd = (hardware or load_profile()).watchdog_timeout
        self.watchdog_timeout = wd
        self.axes = (EmulatedAxis("0 (right)", wd, hardware),
                     EmulatedAxis("1 (left)", wd, hardware))  # fmt: skip
        own = emulator_own_ids(self.classifier)
        #: one master per identifier: frames with our drives' (or truth) ids, not ours
        self.one_master = SecondSenderWatch(
            own, names=own, request_ids=emulator_request_ids(self.classifier)
        )
        self.can_error = 0  # ODrive's ODrive.Can.Error bits (DUPLICATE_CAN_IDS)
        #: the gearbox between each axis and its wheel (identity without a profile)
        self.gearbox = Gearbox(hardware)
        #: the battery behind both axes (the packaged profile's without a profile)
        self.supply = hardware or load_profile()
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
        self._alive = self.now()  # the last instant this process ran (freeze detection)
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
        self.fresh = [False, False]  # lockstep: torque received since last publication
        self.armed = False
        self.sim_step = 0  # whole intervals T simulated since arming
        self.published = 0
        self.tx_errors = 0
        self._stop = False
        self.exit_reason = "running"
        self._last_rx = self.now()
        n = cfg.truth_capacity
        # step, x, y, φ, τ_r, τ_l (τ applied after the pose), t: the instant of the pose
        # (lockstep: simulated s; realtime: CLOCK_MONOTONIC s, one row per step h)
        self.truth = np.zeros((n, 7))
        self.truth_rows = 0
        #: the cyclic messages: on the wall clock, and (heartbeats) on the simulated clock
        self.hb_wall = Periodic(cfg.heartbeat_rate_ms)
        self.enc_wall = Periodic(cfg.encoder_rate_ms)
        self.hb_sim = Periodic(cfg.heartbeat_rate_ms)
        self.cyclic_estimates = 0  # estimate pairs sent by the wall-clock schedule
        self.clean_idle = False  # idle exit after a controller left the axes IDLE, no error
        self.rtr_replies = 0
        self.rtr_ignored = 0
        self.skipped_ticks = 0
        self._h = plant.cfg.h
        self._n_per_T = round(plant.cfg.T / plant.cfg.h)
        self._max_catchup = max(1, round(1.0 / plant.cfg.h))
        self._t0 = 0.0
        self._tick = 0
        enc_period = cfg.encoder_rate_ms / 1000.0 or plant.cfg.T
        self._truth_every = max(1, round(cfg.truth_period / enc_period))
        # Every estimate sent: side, payload (little-endian u64), wall time before the
        # send, and how many torque commands of that axis the state it reports has
        # integrated (the axis' command count at the last integration step): the
        # firmware's "torque sent -> estimate that reflects it" latency (hil.timing.e2e).
        m = cfg.estimate_capacity
        self.est_side = np.zeros(m, dtype=np.int8)
        self.est_data = np.zeros(m, dtype=np.uint64)
        self.est_wall_ns = np.zeros(m, dtype=np.int64)
        self.est_applied = np.zeros(m, dtype=np.int64)
        self.est_rows = 0
        self._integrated = [0, 0]  # torque commands per axis integrated into the state

    # ------------------------------------------------------------------ control
    def stop(self, reason: str = "stopped") -> None:
        """Ask the node to stop (safe from a signal handler)."""
        self.exit_reason = reason
        self._stop = True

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

    def _sync(self) -> None:
        """Realtime: the robot integrated up to now before a reading."""
        if self.cfg.clock == "realtime" and self.armed:
            self._catch_up(self.now())

    def _wake(self, now: float) -> bool:
        """A drive's watchdog runs on the drive. If this process did not run for longer
        than the watchdog (a freeze: SIGSTOP, a stalled VM), the twin froze with it
        and comes back as a drive whose watchdog expired: trip every axis whose last
        feed is older than the watchdog NOW, before any queued command is taken or
        any torque applied. True if a freeze was detected."""
        frozen = now - self._alive > self.watchdog_timeout
        self._alive = now
        if frozen:
            for ax in self.axes:
                if ax.check_watchdog(now):
                    self._drain_events()
                    self.send_heartbeats()
        return frozen

    def _settle(self) -> None:
        """After a freeze: the commands queued behind it, in order, before the robot
        is integrated again (at most 1000: a flood cannot hold the loop)."""
        for _ in range(1000):
            msg = self._recv(0.0)
            if msg is None:
                return
            self.handle(msg)

    def _drain_events(self) -> None:
        for ax in self.axes:
            if ax.events:
                for e in ax.events:
                    self.log(f"dualcan emulator: {e}")
                ax.events.clear()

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

    def publish(self) -> None:
        """Lockstep: estimates of both axes for the current step, truth, and the record."""
        self._publish_estimates()
        if self.cfg.publish_truth and (self.published - 1) % self._truth_every == 0:
            self._publish_truth_frames()
        self._record_truth(self.sim_step * self.plant.cfg.T)
        self.fresh[0] = self.fresh[1] = False

    def _record_torque(self, tr: float, tl: float) -> None:
        i = self.truth_rows - 1
        if 0 <= i < self.truth.shape[0]:
            self.truth[i, 4], self.truth[i, 5] = tr, tl

    # --------------------------------------------------------------------- runs
    @property
    def closed_loop(self) -> bool:
        return all(ax.state == frametable.CLOSED_LOOP_CONTROL for ax in self.axes)

    def _check_watchdogs(self, now: float) -> None:
        if self._wake(now):
            self._settle()
            now = self.now()
        wd = self.watchdog_timeout
        if any(
            ax.state == frametable.CLOSED_LOOP_CONTROL and now - ax.last_torque_time > wd
            for ax in self.axes
        ):
            # About to trip: torque commands that arrived in time may still be queued
            # behind a stall of this process (a drive reads its CAN FIFO at once).
            for _ in range(1000):
                msg = self._recv(0.0)
                if msg is None:
                    break
                self.handle(msg)
            now = self.now()
        for ax in self.axes:
            if ax.check_watchdog(now):
                self._drain_events()
                self.send_heartbeats()  # report the error promptly

    def _check_one_master(self) -> None:
        """Another node sent with our drives' ids (or our truth ids): both drives stop
        as on an Estop, once, and say so at once in a heartbeat (DESIGN.md, "One
        master per identifier"; a real ODrive 0.5 ignores them: docs/protocol.md)."""
        if not self.one_master.seen or self.can_error & CAN_ERROR_DUPLICATE_CAN_IDS:
            return
        self.can_error |= CAN_ERROR_DUPLICATE_CAN_IDS
        what = self.one_master.describe()
        first = self.one_master.first or {"id": 0}
        for ax in self.axes:
            ax.second_sender(f"id {first['id']:#05x}")
        self._drain_events()
        self.log(f"dualcan emulator: FAULT second-sender: {what}; axes IDLE, torque 0")
        self.send_heartbeats()

    def _sim_done(self) -> bool:
        m = self.cfg.max_sim_seconds
        return m is not None and self.sim_step * self.plant.cfg.T >= m - 1e-12

    def _idle(self, now: float) -> bool:
        ie = self.cfg.idle_exit
        if ie is not None and now - self._last_rx > ie:
            # A clean end: the controller ran the axes and left them IDLE without error.
            self.clean_idle = self.armed and all(
                ax.state == frametable.IDLE and not ax.error for ax in self.axes
            )
            self.stop(f"no frame received for {ie:.1f} s")
            return True
        return False

    def _update_status(self) -> None:
        fault = next((f"axis-error-{ax.error:#x}" for ax in self.axes if ax.error), None)
        if self.can_error:
            fault = "second-sender"
        self.status.update(
            state="armed" if self.armed else "waiting",
            clock=self.cfg.clock,
            sim_time=self.sim_step * self.plant.cfg.T,
            axis_states=[ax.state for ax in self.axes],
            axis_errors=[ax.error for ax in self.axes],
            fault=fault,
        )

    def run(self) -> int:
        """Run until stopped; returns the exit code (0 on a requested stop)."""
        try:
            if self.cfg.clock == "lockstep":
                self._run_lockstep()
            else:
                self._run_realtime()
        finally:
            self._drain_events()
            self.status.update(force=True, state="stopped", reason=self.exit_reason)
        if self.exit_reason.startswith("bus error"):
            self._bus_lost()
            return 1
        if self.can_error:
            return 1  # another master drove our ids: never a clean end
        if self.exit_reason.startswith("no frame"):
            return 0 if self.clean_idle else 1
        return 0

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=max(0.0, timeout))
        except (can.CanError, OSError, ValueError) as exc:
            self.stop(f"bus error: {exc}")
            return None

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

    @property
    def stepping(self) -> bool:
        """Lockstep: the robot steps (armed, both axes in closed loop)."""
        return self.armed and self.closed_loop

    def _lockstep_wall_frames(self, now: float) -> float:
        """Lockstep: the heartbeats that follow wall time (the simulated ones defer them
        while stepping); returns the seconds until the next one falls due. The encoder
        stream is on the simulated clock alone: one pair per step, and none while the
        robot does not step (simulated time stands still; docs/protocol.md says why)."""
        if self.hb_wall.due(now):
            self.send_heartbeats()
        return self.hb_wall.wait(now, 1.0)

    def _lockstep_heartbeats(self, now: float) -> None:
        """Lockstep, at each step instant: the heartbeats due on the simulated clock
        (ODrive's schedule serviced at the instants k·T). Each one sent puts the wall
        clock's off by a period: wall-time heartbeats fill in only while simulated ones
        are more than a period of wall time apart (a slow peer, or a lockstep slower
        than real time: at T = 1 ms, 100 steps between heartbeats), because the
        firmware watches heartbeats on its wall clock."""
        if self.hb_sim.due(self.sim_step * self.plant.cfg.T):
            self.send_heartbeats()
            self.hb_wall.defer(now)

    def _run_lockstep(self) -> None:
        now = self.now()
        T = self.plant.cfg.T
        while not self._stop:
            wait = self._lockstep_wall_frames(now)
            msg = self._recv(min(wait, self.watchdog_timeout / 4))
            if msg is not None:
                self.handle(msg)
            now = self.now()
            self._check_watchdogs(now)
            self._check_one_master()
            if not self.armed and self.closed_loop:
                self.armed = True
                self.log("dualcan emulator: both axes in closed loop: lockstep starts")
                self._lockstep_heartbeats(now)
                self.publish()
            elif self.stepping and self.fresh[0] and self.fresh[1]:
                self._advance_T()
                self._integrated[0] = self.axes[0].torque_commands
                self._integrated[1] = self.axes[1].torque_commands
                self.sim_step += 1
                self._lockstep_heartbeats(now)
                if self._sim_done():
                    self.stop(f"simulated {self.sim_step * T:.3f} s")
                    break
                self.publish()
            if msg is None:
                self._idle(now)
            self._update_status()

    def _catch_up(self, now: float) -> bool:
        """Realtime: integrate every internal step h whose tick time has passed.

        Ticks missed in a stall are integrated in a burst (the robot kept moving),
        at most one second of them (a longer stall skips the rest, counted).
        Returns True if at least one step was integrated.
        """
        self._wake(now)  # a freeze trips the watchdogs before a step is integrated
        due = int((now - self._t0) / self._h) - self._tick
        if due <= 0:
            return False
        if due > self._max_catchup:
            self.skipped_ticks += due - self._max_catchup
            self._tick += due - self._max_catchup
            due = self._max_catchup
        for _ in range(due):
            # every step h, at the instant its state represents (a stall's burst is
            # late, its states are not): the firmware's grid is placed by time
            self._record_truth(self._t0 + self._tick * self._h)
            self._substep(True)
            self._tick += 1
            if self._tick % self._n_per_T == 0:
                self.sim_step += 1
        self._integrated[0] = self.axes[0].torque_commands
        self._integrated[1] = self.axes[1].torque_commands
        return True

    def _advance_T(self) -> None:
        """Lockstep: one interval T, internal step by internal step (the drives limit
        and check every step); without a profile in one call (the same arithmetic)."""
        if self.hardware is None:
            tr, tl = self.axes[0].applied_torque(), self.axes[1].applied_torque()
            self._record_torque(tr, tl)
            self.plant.advance(tr, tl)
            self._guard_overspeed()
            return
        for i in range(self._n_per_T):
            self._substep(i == 0)

    def _substep(self, record: bool) -> None:
        """One internal step h: the drives apply their torques at the motors' rates,
        the gearbox turns them into the wheels' (hil.trial does the same arithmetic)."""
        nr, nl = self.plant.nu
        ax, gear = self.axes, self.gearbox
        tr = gear.wheel_torque(ax[0].applied_torque_counted(gear.motor_rate(nr)))
        tl = gear.wheel_torque(ax[1].applied_torque_counted(gear.motor_rate(nl)))
        if record:
            self._record_torque(tr, tl)
        self.plant.advance(tr, tl, n_steps=1)
        nr, nl = self.plant.nu
        if ax[0].check_overspeed(gear.motor_rate(nr)) | ax[1].check_overspeed(gear.motor_rate(nl)):
            self._drain_events()
            self.send_heartbeats()  # report the error promptly, as the drive would
        self._guard_overspeed()

    def _guard_overspeed(self) -> None:
        """Divergence guard: a numerically exploding robot trips both drives, stopped."""
        nr, nl = self.plant.nu
        lim = self.cfg.overspeed
        if not (abs(nr) <= lim and abs(nl) <= lim):  # also catches NaN
            for ax in self.axes:
                ax.overspeed(max(abs(nr), abs(nl)) / TWO_PI)
            self.plant.stop_wheels()
            self._drain_events()

    def _record_truth(self, t: float) -> None:
        i = self.truth_rows
        if i < self.truth.shape[0]:
            x, y, phi = self.plant.true_pose
            row = self.truth[i]
            row[0], row[1], row[2], row[3], row[6] = self.sim_step, x, y, phi, t
            self.truth_rows = i + 1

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
        self._record_estimate(side, msg)
        self._send(msg)
        self.rtr_replies += 1

    def _publish_estimates(self) -> None:
        pr, pl, vr, vl = self.gearbox.encoders(self.plant)
        codec.encode_encoder_estimates(self._enc[0].data, pr, vr)
        codec.encode_encoder_estimates(self._enc[1].data, pl, vl)
        self._record_estimate(0, self._enc[0])
        self._send(self._enc[0])
        self._record_estimate(1, self._enc[1])
        self._send(self._enc[1])
        self.published += 1

    def _record_estimate(self, side: int, msg: can.Message) -> None:
        i = self.est_rows
        if i < self.est_side.shape[0]:
            self.est_side[i] = side
            self.est_data[i] = int.from_bytes(msg.data, "little")
            self.est_wall_ns[i] = time.time_ns()
            self.est_applied[i] = self._integrated[side]
            self.est_rows = i + 1

    def _publish_truth_frames(self) -> None:
        x, y, phi = self.plant.true_pose
        telemetry.encode_sim_pose_xy(self._pose_xy.data, x, y)
        telemetry.encode_sim_pose_phi(self._pose_phi.data, phi, self.sim_step)
        self._send(self._pose_xy)
        self._send(self._pose_phi)

    def _realtime_cyclic(self, now: float) -> float:
        """Realtime: the cyclic frames due at ``now`` (every state, from the start);
        returns the seconds until the next one falls due (at most 50 ms)."""
        if self.hb_wall.due(now):
            self.send_heartbeats()
        if self.enc_wall.due(now):
            if self.armed:
                self._catch_up(now)
            self._publish_estimates()
            self.cyclic_estimates += 1
        return self.enc_wall.wait(now, self.hb_wall.wait(now, 0.05))

    def _run_realtime(self) -> None:
        cfg = self.cfg
        next_truth = self.now()
        while not self._stop:
            now = self.now()
            if self._wake(now):  # a freeze: watchdogs and queued commands first
                self._settle()
            if self.armed:
                self._catch_up(now)
            wake = now + self._realtime_cyclic(now)
            if self.armed:
                if cfg.publish_truth and now >= next_truth:
                    self._publish_truth_frames()
                    next_truth = max(next_truth + cfg.truth_period, now)
                if self._sim_done():
                    self.stop(f"simulated {self.sim_step * self.plant.cfg.T:.3f} s")
                    break
                wake = min(wake, self._t0 + (self._tick + 1) * self._h)
            msg = self._recv(wake - self.now())
            while msg is not None:
                self.handle(msg)
                msg = self._recv(0.0) if self.now() < wake else None
            now = self.now()
            self._check_watchdogs(now)
            self._check_one_master()
            if not self.armed and self.closed_loop:
                self.armed = True
                self._t0, self._tick = now, 0
                next_truth = now
                self.log("dualcan emulator: both axes in closed loop: realtime starts")
            self._idle(now)
            self._update_status()

    # ------------------------------------------------------------------ results
    def summary(self) -> dict[str, object]:
        return {
            "exit_reason": self.exit_reason,
            "fault": "second-sender" if self.can_error else None,
            "can_error": self.can_error,
            "second_sender": self.one_master.summary(),
            "clock": self.cfg.clock,
            "sim_steps": self.sim_step,
            "published": self.published,
            "rx_total": self.rx_total,
            "rx_by_kind": {
                **{framekinds.kind_name(k): int(n) for k, n in enumerate(self.counts) if n},
                **{f"{name} (not emulated)": n for name, n in self.not_emulated.items()},
            },
            "dropped": {"bad-length": int(self.dropped[0]), "unknown-id": int(self.dropped[1])},
            "consumed": self.consumed,
            "foreign": self.foreign,
            "not_emulated": dict(self.not_emulated),
            "answered": dict(self.answered),
            "limits": [
                {"vel_limit": ax.vel_limit, "current_lim": ax.current_lim} for ax in self.axes
            ],
            "refused_limits": [ax.refused_limits for ax in self.axes],
            "motor_errors": [ax.motor_error for ax in self.axes],
            "gear_ratio": self.gearbox.ratio,
            "tx_errors": self.tx_errors,
            "axis_errors": [ax.error for ax in self.axes],
            "axis_states": [ax.state for ax in self.axes],
            "torque_commands": [ax.torque_commands for ax in self.axes],
            "controller_errors": [ax.controller_error for ax in self.axes],
            "drive_limits": dataclasses.asdict(self.hardware) if self.hardware else None,
            "watchdog_timeout": self.watchdog_timeout,
            "clamped_commands": [ax.clamped_commands for ax in self.axes],
            "vel_limited_steps": [ax.vel_limited_steps for ax in self.axes],
            "rtr_replies": self.rtr_replies,
            "rtr_ignored": self.rtr_ignored,
            "skipped_ticks": self.skipped_ticks,
            "cyclic": {
                "heartbeat_rate_ms": self.cfg.heartbeat_rate_ms,
                "encoder_rate_ms": self.cfg.encoder_rate_ms,
                "heartbeats_on_schedule": self.hb_wall.sent + self.hb_sim.sent,
                "estimate_pairs_on_schedule": self.cyclic_estimates,
            },
            "watchdog_trips": [ax.watchdog_trip_time for ax in self.axes],
            "config": dataclasses.asdict(self.cfg),
        }

    def estimate_arrays(self) -> dict[str, np.ndarray]:
        """Per-estimate send records (``estimate_capacity`` rows at most), oldest first."""
        n = self.est_rows
        return {
            "est_side": self.est_side[:n].copy(),
            "est_data": self.est_data[:n].copy(),
            "est_wall_ns": self.est_wall_ns[:n].copy(),
            "est_applied": self.est_applied[:n].copy(),
        }

    def truth_arrays(self) -> dict[str, np.ndarray]:
        """Recorded truth: step, pose (x, y, φ) [m, m, rad] float64, applied τ [N·m], and
        ``t`` [s], the instant of each pose: simulated time in lockstep (one row per
        T), CLOCK_MONOTONIC in realtime (one row per internal step h), the clock the
        firmware's deadline grid is on (:mod:`hil.grid`)."""
        t = self.truth[: self.truth_rows]
        return {
            "step": t[:, 0].astype(np.int64),
            "pose": t[:, 1:4].copy(),
            "tau": t[:, 4:6].copy(),
            "t": t[:, 6].copy(),
            "clock": np.array(self.cfg.clock),
        }
