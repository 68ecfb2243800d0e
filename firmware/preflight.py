"""The firmware node's pre-flight: what it checks of each axis before any torque.

Its own room because it changes with what a careful engineer checks on a bench
(docs/hardware.md, "6. What the controller does on the bus"): the latched axis,
motor and encoder errors, the bus voltage against the profile, a finite encoder
estimate, each by RTR with a bounded wait and a named refusal (exit 6); then the
profile's Set_Limits.
"""

from __future__ import annotations

import time
from typing import NoReturn

from firmware.faults import Fault
from firmware.nodestate import PREFLIGHT_GETS, SIDE, StopError
from firmware.wire import WireEdge
from protocol import codec, frametable

#: ODrive axis error bits and states, for messages
AXIS_ERROR_NAMES = {
    0x1: "INVALID_STATE",
    0x40: "MOTOR_FAILED",
    0x200: "CONTROLLER_FAILED",
    0x800: "WATCHDOG_TIMER_EXPIRED",
    0x4000: "ESTOP_REQUESTED",
}
AXIS_STATE_NAMES = {0: "UNDEFINED", 1: "IDLE", 8: "CLOSED_LOOP_CONTROL"}


def describe_axis(state: int, error: int) -> str:
    """``state 1 (IDLE), error 0x800 (WATCHDOG_TIMER_EXPIRED)`` for messages."""
    names = [n for bit, n in AXIS_ERROR_NAMES.items() if error & bit]
    rest = error & ~sum(b for b in AXIS_ERROR_NAMES if error & b)
    if rest:
        names.append(f"{rest:#x}")
    err = f"error {error:#x}" + (f" ({'|'.join(names)})" if error else "")
    return f"state {state} ({AXIS_STATE_NAMES.get(state, '?')}), {err}"


#: the pre-flight asks again for what is unanswered after this long [s] (a lost frame
#: is not a refusal), until ``preflight_timeout``
PREFLIGHT_RETRY = 0.1


class PreFlight(WireEdge):
    """The bench checks before torque: each axis answers, no latched error, the
    bus voltage in range, a finite estimate; then the profile's limits."""

    # long because its docstring is the bench checklist, in order (docs/hardware.md)
    def _preflight(self) -> None:
        """What a careful engineer checks on a bench before torque, each a named reason
        and exit 6 (start-up) when it fails; nothing but zero/IDLE is ever commanded
        before it passes. Both heartbeats are present (the caller waited); then per
        axis: no latched axis error (its heartbeat), motor error and encoder error
        (RTR Get_Motor_Error, Get_Encoder_Error), the bus voltage within the profile's
        vbus_min..vbus_max (RTR Get_Bus_Voltage_Current), an encoder estimate that
        answers this request and is finite (RTR Get_Encoder_Estimates); every wait at
        most ``preflight_timeout``, asking again every ``PREFLIGHT_RETRY`` for what is
        unanswered (a bus that loses a frame is not a refused axis); with the realtime
        ``cyclic`` feedback source the estimate is the drives' cyclic stream's, not
        requested (the loop will rely on that stream, so that is what pre-flight
        checks). Then the profile's limits
        (Set_Limits: vel_limit, current_lim) go to both axes. ``preflight`` records what
        it found."""
        for s in (0, 1):
            self.preflight[s]["axis_error"] = self.hb_error[s]
            if self.hb_error[s]:
                self._refuse(
                    s, f"latched axis error: {describe_axis(self.hb_state[s], self.hb_error[s])}"
                )
        self.motor_error = [None, None]
        self.encoder_error = [None, None]
        self.bus_vi = [None, None]
        seen, bad = list(self.enc_count), list(self.enc_nonfinite)
        streamed = self.cfg.clock == "realtime" and self.asked_feedback == "cyclic"

        def has(cmd: int, s: int) -> bool:
            if cmd == frametable.CMD_GET_MOTOR_ERROR:
                return self.motor_error[s] is not None
            if cmd == frametable.CMD_GET_ENCODER_ERROR:
                return self.encoder_error[s] is not None
            if cmd == frametable.CMD_GET_BUS_VOLTAGE_CURRENT:
                return self.bus_vi[s] is not None
            return self.enc_count[s] > seen[s] or self.enc_nonfinite[s] > bad[s]

        def ask() -> None:  # what is still unanswered (a request or reply may be lost)
            for cmd in PREFLIGHT_GETS:
                if streamed and cmd == frametable.CMD_GET_ENCODER_ESTIMATES:
                    continue
                for s in (0, 1):
                    if not has(cmd, s):
                        self._send(self.m_get[cmd][s])

        def answered() -> bool:
            return all(has(cmd, s) for cmd in PREFLIGHT_GETS for s in (0, 1))

        t_end = time.monotonic() + self.cfg.preflight_timeout
        ask()
        while not self._wait(answered, min(PREFLIGHT_RETRY, t_end - time.monotonic())):
            if time.monotonic() >= t_end:
                break
            ask()
        for s in (0, 1):
            self._check_axis(s, self.enc_count[s] > seen[s], self.enc_nonfinite[s] > bad[s])
        self.enc_used[0], self.enc_used[1] = self.enc_count[0], self.enc_count[1]
        hw = self.hardware
        if hw is not None:
            vel_limit, current_lim = hw.wire_limits
            for s in (0, 1):
                codec.encode_set_limits(self.m_limits[s].data, vel_limit, current_lim)
                self._send(self.m_limits[s])
                self.preflight[s]["limits_sent"] = {
                    "vel_limit": vel_limit, "current_lim": current_lim
                }  # fmt: skip

    def _check_axis(self, s: int, estimate: bool, nonfinite: bool) -> None:
        """One axis' pre-flight replies against the profile; records them."""
        rec, t = self.preflight[s], self.cfg.preflight_timeout
        me, ee, vi = self.motor_error[s], self.encoder_error[s], self.bus_vi[s]
        rec.update(motor_error=me, encoder_error=ee)
        if me is None:
            self._refuse(s, f"no reply to Get_Motor_Error within {t:g} s")
        if me:
            self._refuse(s, f"latched motor error {me:#x}")
        if ee is None:
            self._refuse(s, f"no reply to Get_Encoder_Error within {t:g} s")
        if ee:
            self._refuse(s, f"latched encoder error {ee:#x}")
        if vi is None:
            self._refuse(s, f"no reply to Get_Bus_Voltage_Current within {t:g} s")
        rec.update(bus_voltage=vi[0], bus_current=vi[1])
        hw = self.hardware
        if hw is not None and not hw.vbus_min <= vi[0] <= hw.vbus_max:  # also NaN
            self._refuse(
                s,
                f"bus voltage {vi[0]:.2f} V outside the profile's "
                f"{hw.vbus_min:g}..{hw.vbus_max:g} V",
            )
        if not estimate:
            why = "non-finite" if nonfinite else f"no encoder estimate within {t:g} s"
            self._refuse(s, f"{why} (Get_Encoder_Estimates)" if nonfinite else why)
        rec["estimate"] = [self.enc_pos[s], self.enc_vel[s]]

    def _refuse(self, s: int, why: str) -> NoReturn:
        """A failed pre-flight check: recorded, and start-up stops (exit 6)."""
        self.preflight[s]["refused"] = why
        raise StopError(Fault.STARTUP, f"pre-flight: axis {SIDE[s]}: {why}")
