"""The hardware profile: what the two motor controllers enforce, and the safety ceilings.

One frozen dataclass read by both the firmware (its torque saturation) and the plant
emulator (its ODrive-like axes); neither imports the other. Values are at the wheel,
in the units CANSimple frames carry (N·m, turns/s). The packaged profile
(``protocol/hardware.toml``) is argued in docs/hardware.md, "The hardware profile".

The semantics follow ODrive's firmware (Firmware/MotorControl/controller.cpp,
``Controller::update``): in torque mode the setpoint is clamped to ±torque_limit,
then, with ``enable_torque_mode_vel_limit``, to
[(−vel_limit − v)·vel_gain, (vel_limit − v)·vel_gain] (``limitVel``), then to
±torque_limit again; with ``enable_overspeed_error`` a wheel faster than
``vel_limit_tolerance · vel_limit`` sets the controller error OVERSPEED and the
axis error CONTROLLER_FAILED, and the axis disarms (IDLE).

The ceilings bound every safety timeout of the firmware node and the emulator
(docs/hardware.md, "Safety timeouts and their ceilings"): a configuration can make
fault detection slower, never switch it off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from protocol.configtools import ConfigError, from_mapping, load_toml

#: ``--hardware none``: no drive limits (the paper's simulation has none)
NO_LIMITS = "none"

#: Upper bounds [s] of the safety timeouts (docs/hardware.md gives the reasons).
CEILINGS: dict[str, float] = {
    "startup_timeout": 60.0,  # nothing is commanded while waiting for heartbeats
    "stale_floor": 2.0,
    "stale_limit": 2.0,  # max(stale_periods·T, stale_floor): feedback older is a fault
    "lockstep_timeout": 5.0,
    "heartbeat_timeout": 2.0,  # 20 heartbeats of an ODrive at its 100 ms rate
    "ack_timeout": 1.0,  # IDLE not acknowledged within this: Estop
    "sample_timeout": 0.5,  # and at most T/2
    "watchdog_timeout": 1.0,  # the drives' torque watchdog
}
#: stale_periods is a count: at most this many periods
STALE_PERIODS_MAX = 100


def check_timeout(name: str, value: object, ceiling: float | None = None) -> float:
    """``value`` as seconds if positive, finite and <= the ceiling; else ConfigError."""
    lim = CEILINGS[name] if ceiling is None else ceiling
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{name}: expected a number of seconds, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ConfigError(f"{name}: expected a positive, finite number of seconds, got {value!r}")
    if v > lim:
        raise ConfigError(
            f"{name}: expected at most {lim:g} s (its safety ceiling, docs/hardware.md), got {v:g}"
        )
    return v


@dataclass(frozen=True)
class HardwareProfile:
    """What the drives enforce, at the wheel (ODrive names in brackets).

    ``torque_limit`` [N·m] (motor.config.torque_lim × gear ratio × efficiency),
    ``vel_limit`` [turns/s] (controller.config.vel_limit ÷ gear ratio),
    ``vel_limit_tolerance`` [ratio] (controller.config.vel_limit_tolerance),
    ``enable_overspeed_error``, ``enable_torque_mode_vel_limit`` (controller.config),
    ``vel_gain`` [N·m/(turn/s)] (controller.config.vel_gain × ratio² × efficiency),
    the slope of the torque-mode velocity limiter, and ``watchdog_timeout`` [s]
    (axis.config.watchdog_timeout; the watchdog is always enabled).
    """

    name: str = "custom"
    torque_limit: float = 12.0
    vel_limit: float = 4.0
    vel_limit_tolerance: float = 1.2
    enable_overspeed_error: bool = True
    enable_torque_mode_vel_limit: bool = True
    vel_gain: float = 15.0
    watchdog_timeout: float = 0.5

    def __post_init__(self) -> None:
        for key in ("torque_limit", "vel_limit", "vel_gain"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError(f"{key}: expected a positive, finite number, got {v!r}")
        if not (math.isfinite(self.vel_limit_tolerance) and self.vel_limit_tolerance >= 1.0):
            raise ConfigError(
                "vel_limit_tolerance: expected a finite ratio >= 1 (ODrive trips above "
                f"vel_limit_tolerance·vel_limit), got {self.vel_limit_tolerance!r}"
            )
        check_timeout("watchdog_timeout", self.watchdog_timeout)

    @property
    def overspeed(self) -> float | None:
        """Wheel rate [turns/s] above which the drive trips (None: error disabled)."""
        if not self.enable_overspeed_error:
            return None
        return self.vel_limit_tolerance * self.vel_limit

    def applied_torque(self, torque: float, vel: float) -> float:
        """The torque the drive applies for setpoint ``torque`` [N·m] at wheel rate
        ``vel`` [turns/s] (controller.cpp: clamp, ``limitVel``, clamp)."""
        lim = self.torque_limit
        t = min(max(torque, -lim), lim)
        if self.enable_torque_mode_vel_limit:
            g = self.vel_gain
            t = min(max(t, (-self.vel_limit - vel) * g), (self.vel_limit - vel) * g)
        return min(max(t, -lim), lim)

    def describe(self) -> str:
        """One line for outputs: ``drive limits: <name> (±12 N·m, 4 turns/s, ...)``."""
        trip = self.overspeed
        return (
            f"drive limits: {self.name} (±{self.torque_limit:g} N·m, vel_limit "
            f"{self.vel_limit:g} turns/s, overspeed trip "
            + (f"{trip:g} turns/s" if trip is not None else "off")
            + f", watchdog {self.watchdog_timeout:g} s)"
        )


#: The line printed when a command runs without drive limits.
NO_LIMITS_LINE = "drive limits: none (the paper's simulation has none)"


def default_profile_path() -> Path:
    """The packaged profile, ``protocol/hardware.toml``."""
    return Path(str(resources.files("protocol").joinpath("hardware.toml")))


def load_profile(path: str | Path | None = None) -> HardwareProfile:
    """The profile in ``path`` (None: the packaged one); every key checked."""
    p = default_profile_path() if path is None else Path(path)
    data = load_toml(p)
    try:
        return from_mapping(HardwareProfile, data, "hardware")
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None


def resolve_profile(choice: str | None, default_on: bool) -> HardwareProfile | None:
    """``--hardware`` resolved: a file, ``none`` (no limits), or the default
    (the packaged profile when ``default_on``, else none)."""
    if choice is None:
        return load_profile() if default_on else None
    if choice == NO_LIMITS:
        return None
    if choice == "default":
        return load_profile()
    return load_profile(choice)
