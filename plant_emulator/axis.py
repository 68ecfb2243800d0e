"""An emulated ODrive axis in torque control (CANSimple semantics), pure.

State machine, as a real drive behaves for the commands dualcan uses:

* starts IDLE (Axis_State 1) with no error;
* ``Set_Axis_State`` CLOSED_LOOP_CONTROL (8) enters closed loop only when no error is
  latched (otherwise the request is refused and INVALID_STATE is latched, as
  ODrive does); IDLE (1) leaves it; any other requested state is refused the same way;
* ``Set_Controller_Mode``: Control_Mode 1 (torque) with Input_Mode 1 (passthrough)
  selects torque control; anything else leaves the torque input unused;
* ``Set_Input_Torque``: the setpoint [N·m at the motor], applied by zero-order hold
  while in closed loop and torque mode, and it feeds the watchdog. With a hardware
  profile the applied torque is what ODrive's ``Controller::update`` makes of it
  (:meth:`protocol.hardware.HardwareProfile.applied_torque`: clamp at
  ±max_available_torque = min(current_lim·Kt, torque_lim), the torque-mode velocity
  limiter at the axis' vel_limit, clamp again); setpoints beyond the limit are
  counted (``clamped_commands``);
* ``Set_Limits``: the axis' controller.config.vel_limit [turns/s at the motor] and
  motor.config.current_lim [A], as can_simple.cpp ``set_limits_callback`` assigns
  them (a non-finite value is refused and counted: it would make ODrive's clamps
  NaN). ±inf is clamped like any other
  value (``std::clamp`` does so on the drive). NaN passes ODrive's clamps and makes
  the FOC modulation NaN: the motor error MODULATION_IS_NAN disarms the axis, axis
  error MOTOR_FAILED, IDLE, torque 0 (Firmware/MotorControl/foc.cpp). Without a
  profile any non-finite setpoint is latched the same way;
* the watchdog: in closed loop, no command to the axis for ``watchdog_timeout`` s →
  WATCHDOG_TIMER_EXPIRED, IDLE, zero torque. As on ODrive, every CANSimple command
  addressed to the axis feeds it (``CANSimple::do_command`` calls
  ``watchdog_feed()`` first), the remote requests for its estimates included;
* ``Estop``: ESTOP_REQUESTED latched, IDLE, zero torque; the same when another node
  sends with the drive's own ids (a second master, :mod:`protocol.onemaster`);
* ``Clear_Errors``: clears the latched error (the axis stays IDLE);
* overspeed (checked by the node after every internal step): with the profile's
  ``enable_overspeed_error``, |vel| > vel_limit_tolerance·vel_limit sets the
  controller error OVERSPEED and the axis error CONTROLLER_FAILED, IDLE: the
  motor is disarmed and the wheel coasts (controller.cpp, main.cpp).

Everything here is at the motor shaft (turns/s, N·m at the motor), as on an ODrive;
the node's gearbox (:mod:`plant_emulator.gearbox`) turns it into the wheel's.
Time is passed in (monotonic seconds): the axis owns no clock.
"""

from __future__ import annotations

import math

from protocol import frametable
from protocol.hardware import HardwareProfile

TWO_PI = 2.0 * math.pi

#: ODrive 0.5 axis error bits: the motor disarmed (here: NaN torque, MODULATION_IS_NAN)
AXIS_ERROR_MOTOR_FAILED = 0x40
#: ... and the controller failed (here: OVERSPEED)
AXIS_ERROR_CONTROLLER_FAILED = 0x200
#: ODrive 0.5 controller error bit: |vel| > vel_limit_tolerance·vel_limit
CONTROLLER_ERROR_OVERSPEED = 0x1
#: ODrive 0.5 motor error bit (odrive-interface.yaml, Motor.Error bit 16)
MOTOR_ERROR_MODULATION_IS_NAN = 0x10000


class EmulatedAxis:
    """One wheel's motor controller."""

    __slots__ = (
        "applied",
        "clamped_commands",
        "control_mode",
        "controller_error",
        "current_lim",
        "encoder_error",
        "error",
        "events",
        "input_mode",
        "input_torque",
        "last_torque_time",
        "limits",
        "motor_error",
        "motor_vel",
        "name",
        "refused_limits",
        "sensorless_error",
        "state",
        "torque_commands",
        "vel_limit",
        "vel_limited_steps",
        "watchdog_timeout",
        "watchdog_trip_time",
    )

    def __init__(
        self, name: str, watchdog_timeout: float, limits: HardwareProfile | None = None
    ) -> None:
        self.name = name
        self.watchdog_timeout = watchdog_timeout
        self.limits = limits
        self.state = frametable.IDLE
        self.error = frametable.AXIS_ERROR_NONE
        self.controller_error = 0
        self.motor_error = 0  # motor.error (u64 on ODrive 0.5.x)
        self.encoder_error = 0
        self.sensorless_error = 0
        # the drive's own limits (float32, as its config holds them): Set_Limits sets them
        self.vel_limit, self.current_lim = limits.wire_limits if limits else (math.inf, math.inf)
        self.refused_limits = 0  # Set_Limits frames with a non-finite value
        self.applied = 0.0  # the torque [N·m at the motor] applied at the last step
        self.motor_vel = 0.0  # the motor's rate [turns/s] at the last step
        self.clamped_commands = 0  # setpoints beyond ±torque_limit
        self.vel_limited_steps = 0  # internal steps where the velocity limiter cut torque
        self.control_mode = 0
        self.input_mode = 0
        self.input_torque = 0.0
        self.last_torque_time = 0.0
        self.torque_commands = 0
        self.watchdog_trip_time: float | None = None  # monotonic time of the first trip
        self.events: list[str] = []  # human-readable transitions (bounded by the caller)

    # ------------------------------------------------------------------ commands
    def set_axis_state(self, requested: int, now: float) -> None:
        if requested == frametable.CLOSED_LOOP_CONTROL:
            if self.error:
                self._latch(
                    frametable.AXIS_ERROR_INVALID_STATE, "closed loop refused: error latched"
                )
                return
            if self.state != frametable.CLOSED_LOOP_CONTROL:
                self.state = frametable.CLOSED_LOOP_CONTROL
                self.last_torque_time = now  # the watchdog starts from entry
                self._event("CLOSED_LOOP_CONTROL")
        elif requested == frametable.IDLE:
            if self.state != frametable.IDLE:
                self._event("IDLE (requested)")
            self.state = frametable.IDLE
            self.input_torque = 0.0
        else:
            self._latch(
                frametable.AXIS_ERROR_INVALID_STATE, f"unsupported requested state {requested}"
            )

    def set_controller_mode(self, control_mode: int, input_mode: int) -> None:
        self.control_mode = control_mode
        self.input_mode = input_mode

    def set_input_torque(self, torque: float, now: float) -> None:
        self.torque_commands += 1
        self.feed(now)
        lim = self.limits
        if math.isnan(torque) or (lim is None and not math.isfinite(torque)):
            self.motor_error |= MOTOR_ERROR_MODULATION_IS_NAN
            self._latch(AXIS_ERROR_MOTOR_FAILED, f"torque {torque!r}: modulation NaN, disarmed")
            return
        if lim is not None and abs(torque) > self.max_torque:
            self.clamped_commands += 1
        self.input_torque = torque

    def set_limits(self, vel_limit: float, current_lim: float) -> None:
        """Set_Limits (can_simple.cpp ``set_limits_callback``): both assigned."""
        if not (math.isfinite(vel_limit) and math.isfinite(current_lim)):
            self.refused_limits += 1
            self._event(f"Set_Limits ({vel_limit!r}, {current_lim!r}) refused: not finite")
            return
        self.vel_limit, self.current_lim = vel_limit, current_lim
        self._event(f"limits: vel_limit {vel_limit:g} turns/s, current_lim {current_lim:g} A")

    @property
    def max_torque(self) -> float:
        """motor.cpp ``max_available_torque`` with this axis' current_lim [N·m]."""
        lim = self.limits
        return math.inf if lim is None else lim.max_available_torque(self.current_lim)

    def feed(self, now: float) -> None:
        """A command addressed to this axis arrived: feed the watchdog."""
        self.last_torque_time = now

    def overspeed(self, rate: float) -> None:
        """The wheel exceeds the drive's speed limit: the drive faults and disarms."""
        self.controller_error |= CONTROLLER_ERROR_OVERSPEED
        self._latch(AXIS_ERROR_CONTROLLER_FAILED, f"overspeed ({rate:.3f} turns/s)")

    def check_overspeed(self, vel: float) -> bool:
        """Trip on the overspeed limit at motor rate ``vel`` [turns/s]."""
        if self.state != frametable.CLOSED_LOOP_CONTROL:
            return False
        lim = self.limits
        trip = lim.overspeed_at(self.vel_limit) if lim is not None else None
        if trip is not None and abs(vel) > trip:
            self.overspeed(vel)
            return True
        return False

    def estop(self) -> None:
        self._latch(frametable.AXIS_ERROR_ESTOP_REQUESTED, "Estop")

    def second_sender(self, what: str) -> None:
        """Another node sends with this drive's ids: it stops as on an Estop (latched
        until Clear_Errors). A real ODrive 0.5 ignores such frames (docs/protocol.md)."""
        why = f"second sender ({what}), stopped as on Estop"
        self._latch(frametable.AXIS_ERROR_ESTOP_REQUESTED, why)

    def clear_errors(self) -> None:
        """Clear_Errors: the axis' errors and its motor's, encoder's and controller's."""
        if self.error:
            self._event("errors cleared")
        self.error = frametable.AXIS_ERROR_NONE
        self.motor_error = self.encoder_error = self.sensorless_error = 0
        self.controller_error = 0

    # ----------------------------------------------------------------- behaviour
    def check_watchdog(self, now: float) -> bool:
        """Trip the watchdog if due; True if it tripped now."""
        wd = self.watchdog_timeout
        if self.state == frametable.CLOSED_LOOP_CONTROL and now - self.last_torque_time > wd:
            if self.watchdog_trip_time is None:
                self.watchdog_trip_time = now
            self._latch(
                frametable.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED,
                f"watchdog: no command to the axis for {now - self.last_torque_time:.3f} s",
            )
            return True
        return False

    @property
    def torque_mode(self) -> bool:
        return (
            self.control_mode == frametable.TORQUE_CONTROL
            and self.input_mode == frametable.INPUT_MODE_PASSTHROUGH
        )

    def _drive(self, vel: float) -> tuple[float, float]:
        """(torque on the motor [N·m], the clamp it was held to) at motor rate ``vel``
        [turns/s]: in closed-loop torque mode the setpoint through the drive's limits
        (one call into the profile: its clamp comes back with the torque), else
        (0, :attr:`max_torque`)."""
        if (
            self.state == frametable.CLOSED_LOOP_CONTROL
            and self.control_mode == frametable.TORQUE_CONTROL  # torque_mode, inlined
            and self.input_mode == frametable.INPUT_MODE_PASSTHROUGH
        ):
            lim = self.limits
            if lim is None:
                return self.input_torque, math.inf
            return lim.drive_torque(self.input_torque, vel, self.vel_limit, self.current_lim)
        return 0.0, self.max_torque

    def applied_torque(self, vel: float = 0.0) -> float:
        """Torque on the motor now [N·m] at motor rate ``vel`` [turns/s]: in closed-loop
        torque mode the setpoint through the drive's limits, else 0."""
        return self._drive(vel)[0]

    def applied_torque_counted(self, vel: float, count: bool = True) -> float:
        """:meth:`applied_torque`, counting the steps the velocity limiter cut it (``count``:
        an internal step's last piece, realtime), and remembering the torque and the rate
        (Get_IQ, the bus current)."""
        t, most = self._drive(vel)
        if count and self.limits is not None and abs(t) < abs(self.input_torque) and abs(t) < most:
            self.vel_limited_steps += 1
        self.applied, self.motor_vel = t, vel
        return t

    def iq(self) -> float:
        """Iq [A] = applied torque / torque_constant (motor.cpp; 0 when disarmed)."""
        lim = self.limits
        if lim is None or self.state != frametable.CLOSED_LOOP_CONTROL:
            return 0.0
        return self.applied / lim.torque_constant

    def electrical_power(self) -> float:
        """Power the axis draws from the bus [W]: mechanical τ·ω plus the copper loss
        R·Iq² (an ideal inverter; negative when braking regenerates)."""
        lim = self.limits
        if lim is None:
            return 0.0
        iq = self.iq()
        mech = self.applied * TWO_PI * self.motor_vel if iq else 0.0
        return mech + lim.phase_resistance * iq * iq

    def _latch(self, bit: int, why: str) -> None:
        self.error |= bit
        self.state = frametable.IDLE
        self.input_torque = 0.0
        self.applied = 0.0
        self._event(f"error {bit:#x}: {why}; IDLE, torque 0")

    def _event(self, text: str) -> None:
        if len(self.events) < 1000:
            self.events.append(f"axis {self.name}: {text}")
