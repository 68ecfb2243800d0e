"""The cyclic messages of an ODrive 0.5.x axis: their rates and their schedule.

ODrive's ``CANSimple::service_stack`` (Firmware/communication/can/can_simple.cpp,
fw-v0.5.6) sends, for every axis, each periodic message whose rate is not 0 once
``now - last_time >= rate``: Heartbeat every ``axis.config.can.heartbeat_rate_ms``
(default 100) and Get_Encoder_Estimates every ``axis.config.can.encoder_rate_ms``
(default 10), in every axis state, from power-on; 0 switches a message off. The
emulator's two axes share one pair of rates (``[emulator] heartbeat_rate_ms``,
``encoder_rate_ms``), in the same unit and with the same meaning.

:class:`Periodic` is that schedule on any clock (the wall clock in realtime, the
simulated clock while a lockstep robot steps), on an absolute grid: a message
falls due at t0, t0 + rate, ... and an instant that finds several due sends one
(skip, don't burst), as ODrive's own loop does when it was busy. Pure: no clock,
no I/O.
"""

from __future__ import annotations

import math

#: The ceiling of every cyclic rate [ms]: the firmware's heartbeat timeout is at most
#: 2 s (protocol.hardware.CEILINGS) and its stale limits are shorter, so a slower
#: stream could not keep a healthy run alive; 1 s is 10× ODrive's heartbeat default.
RATE_MS_MAX = 1000
#: ODrive 0.5.x defaults (axis.config.can.*)
HEARTBEAT_RATE_MS = 100
ENCODER_RATE_MS = 10
#: Keys of the ``[emulator]`` table that were renamed (old name: the message).
RENAMED_KEYS = {
    "heartbeat_period": "renamed heartbeat_rate_ms: milliseconds, as ODrive's "
    "axis.config.can.heartbeat_rate_ms (e.g. heartbeat_rate_ms = 100; 0 = off)",
    "encoder_period": "renamed encoder_rate_ms: milliseconds, as ODrive's "
    "axis.config.can.encoder_rate_ms (e.g. encoder_rate_ms = 10; 0 = off)",
}
_EPS = 1e-9  # [s]: k·T and j·rate on float grids that meet must meet


def check_rate_ms(name: str, value: object) -> float:
    """A cyclic rate [ms]: a finite number, 0 (off) or in (0, RATE_MS_MAX]; else
    ConfigError. Returns it as a float of milliseconds."""
    from protocol.configtools import ConfigError

    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{name}: expected a number of milliseconds (0 = off), got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and 0.0 <= v <= RATE_MS_MAX):
        raise ConfigError(
            f"{name}: expected 0 (off) or a number of milliseconds up to {RATE_MS_MAX} "
            f"(docs/protocol.md, 'Cyclic messages'), got {value!r}"
        )
    return v


class Periodic:
    """One cyclic message of an axis on one clock; ``rate_ms`` 0 = off."""

    def __init__(self, rate_ms: float) -> None:
        self.period = rate_ms / 1000.0  # [s]; 0: off
        self.next: float | None = None  # the next instant it falls due (None: at once)
        self.sent = 0

    @property
    def on(self) -> bool:
        return self.period > 0.0

    def due(self, now: float) -> bool:
        """True (and counted) if the message falls due at ``now``; the grid moves on,
        past ``now`` (several periods missed send one frame)."""
        if self.period <= 0.0:
            return False
        nxt = self.next
        if nxt is None:
            nxt = now
        elif now < nxt - _EPS:
            return False
        nxt += self.period
        if nxt <= now + _EPS:  # a stall: skip to the grid point after now
            nxt += math.floor((now + _EPS - nxt) / self.period + 1.0) * self.period
        self.next = nxt
        self.sent += 1
        return True

    def defer(self, now: float) -> None:
        """Start the grid again one period after ``now`` (nothing due before)."""
        self.next = now + self.period

    def wait(self, now: float, longest: float) -> float:
        """Seconds until the message falls due, at most ``longest`` (0 if due now)."""
        if self.period <= 0.0:
            return longest
        if self.next is None:
            return 0.0
        return max(0.0, min(longest, self.next - now))
