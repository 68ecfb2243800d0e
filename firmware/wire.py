"""The firmware node's edge to the bus: receiving, sending, telemetry, instants.

Its own room because it changes with the wire (CANSimple frames, their checks and
counts, the telemetry and Controller_Instant frames; protocol.framekinds classifies,
protocol.codec and protocol.telemetry encode and decode), as ODrive's
``communication/can/can_simple`` is the one place its protocol lives: a frame is
classified, validated and stored (``handle``), or encoded into a preallocated message
and sent; one master per identifier is watched here.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import can

from firmware.faults import Fault
from firmware.nodestate import (
    BAD_LENGTH,
    NON_FINITE,
    OUT_OF_RANGE,
    UNKNOWN_ID,
    NodeState,
    StopError,
)
from firmware.sampling import instant_flags
from protocol import codec, framekinds, frametable, telemetry

MODE_CODE = {name: i for i, name in enumerate(frametable.MODE_NAMES)}


def _monotonic_ns_of(wall: float, now_wall: float) -> int:
    """The monotonic instant [ns] of wall time ``wall`` (bus timestamps are wall time)."""
    return time.monotonic_ns() - int((now_wall - wall) * 1e9)


class WireEdge(NodeState):
    """The node's edge to the bus: every frame received is classified, checked and
    stored here, every frame sent leaves from here (CANSimple and the project's frames)."""

    # ================================================================ receiving
    # long because every kind's checks sit in one dispatch: the receive path of every
    # frame, one call deep, and sum(dropped) + consumed + foreign == rx_total in one view
    def handle(self, msg: can.Message) -> None:
        """Classify, validate and store one frame. Never raises on bad input."""
        self.rx_total += 1
        self.one_master.check(msg)  # counted; the loop stops on it (_check_one_master)
        kind = self.cls.classify_message(msg)
        self.counts[kind] += 1
        if kind == framekinds.ENCODER_RIGHT or kind == framekinds.ENCODER_LEFT:
            v = codec.decode_encoder_estimates(msg.data)
            if v is None:  # pragma: no cover - classify checked the length
                self.dropped[BAD_LENGTH] += 1
                return
            pos, vel = v
            if not (math.isfinite(pos) and math.isfinite(vel)):
                self.dropped[NON_FINITE] += 1
                self.enc_nonfinite[kind & 1] += 1
                return
            if abs(vel) > self.cfg.max_speed or abs(pos) > self.cfg.max_position:
                self.dropped[OUT_OF_RANGE] += 1
                return
            side = kind & 1
            self.enc_pos[side] = pos
            self.enc_vel[side] = vel
            now_wall = time.time()
            ts = msg.timestamp
            t_bus = ts if 0.0 < now_wall - ts < 10.0 else now_wall
            self.enc_time[side] = t_bus
            taken_ns = _monotonic_ns_of(t_bus, now_wall)
            self.cyclic.received(side, taken_ns)
            self.stream.received(side, taken_ns)
            self.enc_count[side] += 1
            self.enc_digest[side] = telemetry.sample_digest(msg.data)
            self.consumed += 1
            self.t_last_feedback = time.monotonic()
            j = self.rx_rows
            if j < self.rx_capacity:
                self.rx_side[j] = side
                self.rx_data[j] = int.from_bytes(msg.data, "little")
                self.rx_bus_ns[j] = int(t_bus * 1e9)
                self.rx_read_ns[j] = int(now_wall * 1e9)
                self.rx_rows = j + 1
            i = self._e2e_open
            if i >= 0 and t_bus >= self._last_tx_wall:
                self.rec_e2e_ns[i] = int((t_bus - self._last_tx_wall) * 1e9)
                self._e2e_open = -1
        elif kind == framekinds.HEARTBEAT_RIGHT or kind == framekinds.HEARTBEAT_LEFT:
            hb = codec.decode_heartbeat(msg.data)
            if hb is None:  # pragma: no cover
                self.dropped[BAD_LENGTH] += 1
                return
            side = kind & 1
            self.hb_error[side], self.hb_state[side] = hb
            self.hb_time[side] = time.monotonic()
            self.hb_count[side] += 1
            self.consumed += 1
        elif framekinds.MOTOR_ERROR_RIGHT <= kind <= framekinds.ENCODER_ERROR_LEFT:
            side = kind & 1
            if kind & ~1 == framekinds.MOTOR_ERROR_RIGHT:
                self.motor_error[side] = codec.decode_motor_error(msg.data)
            else:
                self.encoder_error[side] = codec.decode_u32_reply(msg.data)
            self.consumed += 1
        elif (
            kind == framekinds.BUS_VOLTAGE_CURRENT_RIGHT
            or kind == framekinds.BUS_VOLTAGE_CURRENT_LEFT
        ):
            self.bus_vi[kind & 1] = codec.decode_two_f32(msg.data)
            self.consumed += 1
        elif kind == framekinds.BAD_LENGTH:
            self.dropped[BAD_LENGTH] += 1
        elif kind == framekinds.UNKNOWN:
            self.dropped[UNKNOWN_ID] += 1
        else:  # well-formed frames we do not consume (our own kinds from others, truth)
            self.foreign += 1

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=max(0.0, timeout))
        except (can.CanError, OSError, ValueError) as exc:
            raise StopError(Fault.BUS_ERROR, f"receive failed: {exc}") from None

    def _poll_one(self) -> None:
        """Handle one frame if one is queued (the loop's spin calls this)."""
        msg = self._recv(0.0)
        if msg is not None:
            self.handle(msg)

    def _drain(self) -> None:
        """Handle everything queued, at most ``max_rx_per_cycle`` frames and
        ``rx_budget``·T of time (floods)."""
        t_end = time.perf_counter() + self.cfg.rx_budget * self.T
        for i in range(self.cfg.max_rx_per_cycle):
            msg = self._recv(0.0)
            if msg is None:
                return
            self.handle(msg)
            if i & 31 == 31 and time.perf_counter() > t_end:
                self.rx_budget_hits += 1
                return

    # ================================================================== sending
    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except (can.CanError, OSError, ValueError) as exc:
            self.tx_errors += 1
            raise StopError(Fault.BUS_ERROR, f"send failed: {exc}") from None

    def _send_quiet(self, msg: can.Message) -> None:
        """Send on the way down: a failure is counted, never raised."""
        try:
            self.bus.send(msg)
        except Exception:  # the safe stop must complete, whatever the bus does
            self.tx_errors += 1

    def _send_torques(self, tau_r: float, tau_l: float) -> None:
        """Both wheel torques [N·m], sent as the motors' (the wire's units)."""
        u = self.units
        codec.encode_input_torque(self.m_torque[0].data, u.motor_torque(tau_r))
        codec.encode_input_torque(self.m_torque[1].data, u.motor_torque(tau_l))
        self._send(self.m_torque[0])
        self._send(self.m_torque[1])
        self.torques_sent += 1

    def _send_status(self, quiet: bool = False) -> None:
        telemetry.encode_controller_status(
            self.m_status.data,
            self.state,
            MODE_CODE[self.ctrl.cfg.mode],
            self.fault_bits & 0xFFFF,
            self.cycles,
        )
        (self._send_quiet if quiet else self._send)(self.m_status)

    def _send_telemetry(self, lateness_ns: int, core_ns: int) -> None:
        ctrl = self.ctrl
        e = ctrl.e
        telemetry.encode_tracking_error(
            self.m_track.data, e[0], e[1], e[2], math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2)
        )
        i = ctrl.innovation
        telemetry.encode_estimator_health(
            self.m_health.data, ctrl.trace_P(), math.hypot(i[0], i[1])
        )
        telemetry.encode_controller_timing(
            self.m_timing.data, core_ns / 1000.0, lateness_ns / 1000.0, self.misses
        )
        self._send_status()
        self._send(self.m_track)
        self._send(self.m_health)
        self._send(self.m_timing)

    def _send_instant(self, k: int, reason: int) -> None:
        """Controller_Instant of the instant just sent (realtime; DESIGN.md "Replayable
        realtime"): the deadline k, the sampling decision, what the core did, and
        which estimates it ran on, so that a log of the bus alone replays it."""
        telemetry.encode_controller_instant(
            self.m_instant.data,
            k,
            reason,
            instant_flags(self.ctrl, reason),
            self.used_digest[0],
            self.used_digest[1],
        )
        self._send(self.m_instant)

    def _wait(self, until: Callable[[], bool], timeout: float, period: float = 0.1) -> bool:
        """Receive until ``until()`` holds or ``timeout`` passes; status every period."""
        t_end = time.monotonic() + timeout
        next_status = 0.0
        while not until():
            now = time.monotonic()
            if self._stop_reason is not None:
                raise StopError(Fault.INTERRUPTED, self._stop_reason)
            self._check_one_master()
            if now >= t_end:
                return False
            if now >= next_status:
                self._send_status()
                self.status.update(state=frametable.STATE_NAMES[self.state].lower())
                next_status = now + period
            msg = self._recv(min(t_end, next_status) - now)
            if msg is not None:
                self.handle(msg)
        return True

    def _check_one_master(self) -> None:
        """A frame with one of our transmit ids that we did not send: a second master
        is on the bus (DESIGN.md, "One master per identifier"): stop, safely."""
        if self.one_master.seen:
            raise StopError(Fault.SECOND_SENDER, self.one_master.describe())
