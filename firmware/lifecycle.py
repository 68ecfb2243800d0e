"""The firmware node's life cycle: start-up into closed loop, and the safe stop.

Its own room because it changes with the drives' state machine (docs/hardware.md,
"6. What the controller does on the bus"): wait for both heartbeats, pre-flight,
Set_Controller_Mode, zero torque, CLOSED_LOOP_CONTROL confirmed; and the one way
every run ends: torques 0, axes IDLE, the fault on the status frame, Estop when IDLE
is not acknowledged (or a second master is on the bus).
"""

from __future__ import annotations

import dataclasses
import gc
import time

from firmware.faults import Fault
from firmware.nodestate import SIDE, StopError
from firmware.preflight import PreFlight
from firmware.streamphase import PhaseDecision, decide_phase
from protocol import codec, frametable

#: At most this long [s] watching the drives' stream before a realtime loop on its phase
#: (the 64 broadcasts of firmware.streamphase.HISTORY take 0.64 s of a 10-ms stream; a
#: stream slower than 250 ms gives fewer than four intervals, and the grid is then free,
#: said why).
STREAM_WATCH_S = 1.0


class LifeCycle(PreFlight):
    """Start-up (heartbeats, pre-flight, closed loop) and the safe stop every run
    ends in, as an ODrive axis's state machine: IDLE -> CLOSED_LOOP_CONTROL -> IDLE."""

    def startup(self) -> None:
        cfg = self.cfg
        if cfg.clock == "realtime" and cfg.gc_policy != "off":
            # the slow part of the loop's GC policy (a full collection, 0.8 s at load 9
            # here) before the axes are armed: their watchdogs are not fed meanwhile
            gc.collect()
            if cfg.gc_policy == "freeze" and gc.get_freeze_count() == 0:
                gc.freeze()
                self._gc_froze = True
        self.state = frametable.STATE_STARTUP
        self.t_start = time.monotonic()
        if not self._wait(lambda: min(self.hb_count) > 0, cfg.startup_timeout):
            missing = [SIDE[s] for s in (0, 1) if self.hb_count[s] == 0]
            raise StopError(
                Fault.STARTUP,
                f"no heartbeat from axis {' and '.join(missing)} within {cfg.startup_timeout:g} s",
            )
        self._preflight()
        if cfg.clock == "realtime":  # the axes IDLE: nothing moves while it watches
            self.phase = self._deadline_phase()
        for s in (0, 1):
            codec.encode_set_controller_mode(
                self.m_mode[s].data, frametable.TORQUE_CONTROL, frametable.INPUT_MODE_PASSTHROUGH
            )
            self._send(self.m_mode[s])
        self._send_torques(0.0, 0.0)
        for s in (0, 1):
            codec.encode_set_axis_state(self.m_state[s].data, frametable.CLOSED_LOOP_CONTROL)
            self._send(self.m_state[s])
        seen = list(self.hb_count)

        def confirmed() -> bool:
            return all(
                self.hb_count[s] > seen[s] and self.hb_state[s] == frametable.CLOSED_LOOP_CONTROL
                for s in (0, 1)
            )

        if not self._wait(confirmed, cfg.startup_timeout):
            bad = [s for s in (0, 1) if self.hb_state[s] != frametable.CLOSED_LOOP_CONTROL]
            s = bad[0] if bad else 0
            raise StopError(
                Fault.STARTUP,
                f"axis {SIDE[s]} did not enter CLOSED_LOOP_CONTROL within "
                f"{cfg.startup_timeout:g} s "
                f"(state {self.hb_state[s]}, error {self.hb_error[s]:#x})",
            )
        self._forget_estimates_before_closed_loop()
        self.state = frametable.STATE_RUNNING
        self.t_running = time.monotonic()
        self.log(
            f"dualcan controller: axes in closed loop after {self.t_running - self.t_start:.3f} s;"
            f" {self.cfg.clock} loop, T = {self.T * 1e3:g} ms, mode {self.ctrl.cfg.mode}"
        )

    def _deadline_phase(self) -> PhaseDecision | None:
        """Cyclic (or auto) feedback on a stream phase, before the axes are armed: watch
        the drives' broadcasts afresh (they come in every state) and decide the grid's
        phase (firmware.streamphase); ``auto`` becomes cyclic if the grid locks, else
        rtr (``self.feedback``). None: the free grid by choice."""
        asked = self.asked_feedback
        self.feedback = "rtr" if asked == "auto" else asked
        if asked == "rtr" or self.cfg.deadline_phase != "stream":
            return None
        self.stream.reset()  # the stream as it is now, not during the pre-flight's traffic
        self._wait(self.stream.full, STREAM_WATCH_S)  # at most: then what was watched
        phase = decide_phase(self.stream, round(self.T * 1e9), self.cyclic.window_ns)
        if asked == "auto":  # the cyclic stream only if the grid locks to it
            self.feedback = "cyclic" if phase.locked else "rtr"
            self.log(f"dualcan controller: feedback auto: {self.feedback}")
            if not phase.locked:
                phase = dataclasses.replace(phase, why=f"{phase.why}; RTR at each deadline")
        self.log(f"dualcan controller: deadline phase: {phase.why}"
                 + ("" if phase.locked else "; a free grid"))  # fmt: skip
        return phase

    def _forget_estimates_before_closed_loop(self) -> None:
        """Lockstep: the drives' cyclic estimates while IDLE are not a step's sample;
        the step's pairs come after the heartbeats that confirmed closed loop (one
        sender's frames keep their order on the bus)."""
        self.enc_used[0], self.enc_used[1] = self.enc_count[0], self.enc_count[1]

    def safe_stop(self, fault: Fault, why: str) -> None:
        """Torques 0, axes IDLE, fault on the status frame, Estop if unacknowledged."""
        self.fault = fault
        self.why = why
        self.fault_bits |= fault.bit
        if min(self.enc_count) > 0:
            self.feedback_at_stop = min(self.enc_time)
        self.state = frametable.STATE_STOPPED if fault == Fault.NONE else frametable.STATE_FAULT
        tx_before = self.tx_errors
        for s in (0, 1):
            codec.encode_input_torque(self.m_torque[s].data, 0.0)
            self._send_quiet(self.m_torque[s])
        for s in (0, 1):
            codec.encode_set_axis_state(self.m_state[s].data, frametable.IDLE)
            self._send_quiet(self.m_state[s])
        self.safe_frames_failed = self.tx_errors - tx_before  # of the 4 zero-torque + IDLE
        self.t_safe = time.monotonic()
        self.t_safe_wall = time.time()
        self._send_status(quiet=True)
        if min(self.hb_count) == 0:
            return  # never saw the axes: nothing to acknowledge
        seen = list(self.hb_count)
        t_end = time.monotonic() + self.cfg.ack_timeout
        try:
            while time.monotonic() < t_end:
                msg = self.bus.recv(timeout=max(0.0, t_end - time.monotonic()))
                if msg is not None:
                    self.handle(msg)
                if all(
                    self.hb_count[s] > seen[s] and self.hb_state[s] == frametable.IDLE
                    for s in (0, 1)
                ):
                    self.acknowledged = True
                    break
        except Exception:  # a broken bus cannot acknowledge: Estop below
            pass
        if not self.acknowledged or fault == Fault.SECOND_SENDER:
            # a second master could command the axes back into closed loop: the Estop
            # latches ESTOP_REQUESTED on the drives, until a person clears it
            tx_before = self.tx_errors
            for s in (0, 1):
                self._send_quiet(self.m_estop[s])
            self.estop_sent = self.tx_errors == tx_before
            self.estop_failed = not self.estop_sent
        self._send_status(quiet=True)

    def safe_state_note(self) -> str:
        """What of the safe stop reached the bus, for the one-line message."""
        if self.safe_frames_failed == 4:
            also = " and Estop" if self.estop_failed else ""
            return (
                f"; the bus connection was lost: zero torques, IDLE{also} could not be "
                "sent (the drives' watchdogs must stop them)"
            )
        if self.safe_frames_failed or self.estop_failed:
            return (
                f"; {self.safe_frames_failed} of 4 zero-torque/IDLE frames"
                + (" and the Estop" if self.estop_failed else "")
                + " could not be sent"
            )
        if self.estop_sent and self.fault == Fault.SECOND_SENDER:
            return "; Estop sent (the other master could command the axes back into closed loop)"
        return (
            ""
            if self.acknowledged or not self.estop_sent
            else ("; axes did not acknowledge IDLE: Estop sent")
        )
