"""An emulated ODrive axis in torque control (CANSimple semantics), pure.

State machine, as a real drive behaves for the commands dualcan uses:

* starts IDLE (Axis_State 1) with no error;
* ``Set_Axis_State`` CLOSED_LOOP_CONTROL (8) enters closed loop only when no error is
  latched (otherwise the request is refused and INVALID_STATE is latched, as
  ODrive does); IDLE (1) leaves it; any other requested state is refused the same way;
* ``Set_Controller_Mode``: Control_Mode 1 (torque) with Input_Mode 1 (passthrough)
  selects torque control; anything else leaves the torque input unused;
* ``Set_Input_Torque``: the setpoint, applied by zero-order hold while in closed
  loop and torque mode, and it feeds the watchdog. A non-finite torque is rejected:
  CONTROLLER_FAILED is latched and the axis drops to IDLE;
* the watchdog: in closed loop, no ``Set_Input_Torque`` for ``watchdog_timeout`` s →
  WATCHDOG_TIMER_EXPIRED, IDLE, zero torque;
* ``Estop``: ESTOP_REQUESTED latched, IDLE, zero torque;
* ``Clear_Errors``: clears the latched error (the axis stays IDLE);
* overspeed (reported by the node): CONTROLLER_FAILED, IDLE.

Time is passed in (monotonic seconds): the axis owns no clock.
"""

from __future__ import annotations

import math

from protocol import codec

#: ODrive 0.5 axis error bit for a controller fault (here: a non-finite torque input).
AXIS_ERROR_CONTROLLER_FAILED = 0x200


class EmulatedAxis:
    """One wheel's motor controller."""

    __slots__ = (
        "control_mode",
        "error",
        "events",
        "input_mode",
        "input_torque",
        "last_torque_time",
        "name",
        "state",
        "torque_commands",
        "torque_limit",
        "watchdog_timeout",
        "watchdog_trip_time",
    )

    def __init__(
        self, name: str, watchdog_timeout: float | None, torque_limit: float | None = None
    ) -> None:
        self.name = name
        self.watchdog_timeout = watchdog_timeout
        self.torque_limit = torque_limit
        self.state = codec.IDLE
        self.error = codec.AXIS_ERROR_NONE
        self.control_mode = 0
        self.input_mode = 0
        self.input_torque = 0.0
        self.last_torque_time = 0.0
        self.torque_commands = 0
        self.watchdog_trip_time: float | None = None  # monotonic time of the first trip
        self.events: list[str] = []  # human-readable transitions (bounded by the caller)

    # ------------------------------------------------------------------ commands
    def set_axis_state(self, requested: int, now: float) -> None:
        if requested == codec.CLOSED_LOOP_CONTROL:
            if self.error:
                self._latch(codec.AXIS_ERROR_INVALID_STATE, "closed loop refused: error latched")
                return
            if self.state != codec.CLOSED_LOOP_CONTROL:
                self.state = codec.CLOSED_LOOP_CONTROL
                self.last_torque_time = now  # the watchdog starts from entry
                self._event("CLOSED_LOOP_CONTROL")
        elif requested == codec.IDLE:
            if self.state != codec.IDLE:
                self._event("IDLE (requested)")
            self.state = codec.IDLE
            self.input_torque = 0.0
        else:
            self._latch(codec.AXIS_ERROR_INVALID_STATE, f"unsupported requested state {requested}")

    def set_controller_mode(self, control_mode: int, input_mode: int) -> None:
        self.control_mode = control_mode
        self.input_mode = input_mode

    def set_input_torque(self, torque: float, now: float) -> None:
        self.torque_commands += 1
        if not math.isfinite(torque):
            self._latch(AXIS_ERROR_CONTROLLER_FAILED, f"non-finite torque {torque!r} rejected")
            return
        lim = self.torque_limit
        if lim is not None:
            torque = min(max(torque, -lim), lim)
        self.input_torque = torque
        self.last_torque_time = now

    def overspeed(self, rate: float) -> None:
        """The wheel exceeds the drive's speed limit: the drive faults and disarms."""
        self._latch(AXIS_ERROR_CONTROLLER_FAILED, f"overspeed ({rate:.1f} rad/s)")

    def estop(self) -> None:
        self._latch(codec.AXIS_ERROR_ESTOP_REQUESTED, "Estop")

    def clear_errors(self) -> None:
        if self.error:
            self._event("errors cleared")
        self.error = codec.AXIS_ERROR_NONE

    # ----------------------------------------------------------------- behaviour
    def check_watchdog(self, now: float) -> bool:
        """Trip the watchdog if due; True if it tripped now."""
        wd = self.watchdog_timeout
        if (
            wd is not None
            and self.state == codec.CLOSED_LOOP_CONTROL
            and now - self.last_torque_time > wd
        ):
            if self.watchdog_trip_time is None:
                self.watchdog_trip_time = now
            self._latch(
                codec.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED,
                f"watchdog: no torque command for {now - self.last_torque_time:.3f} s",
            )
            return True
        return False

    @property
    def torque_mode(self) -> bool:
        return (
            self.control_mode == codec.TORQUE_CONTROL
            and self.input_mode == codec.INPUT_MODE_PASSTHROUGH
        )

    def applied_torque(self) -> float:
        """Torque on the wheel now [N·m]: the setpoint in closed-loop torque mode, else 0."""
        if self.state == codec.CLOSED_LOOP_CONTROL and self.torque_mode:
            return self.input_torque
        return 0.0

    def _latch(self, bit: int, why: str) -> None:
        self.error |= bit
        self.state = codec.IDLE
        self.input_torque = 0.0
        self._event(f"error {bit:#x}: {why}; IDLE, torque 0")

    def _event(self, text: str) -> None:
        if len(self.events) < 1000:
            self.events.append(f"axis {self.name}: {text}")
