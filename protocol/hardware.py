"""The hardware profile: the drives as configured, and the safety ceilings.

One frozen dataclass read by both the firmware (its torque saturation and its wire
units) and the plant emulator (its ODrive-like axes); neither imports the other.
Values are in ODrive's names and units, AT THE MOTOR SHAFT, as an ODrive's config
holds them and its CANSimple frames carry them (turns, turns/s, N·m at the motor);
``gear_ratio`` and ``gear_efficiency`` give the wheel's. :class:`WireUnits` is the
one conversion wire <-> wheel. The packaged profiles (``protocol/hardware.toml``,
``default``: a D5065 behind 10:1; ``protocol/hardware-hub.toml``, ``hub``: a
direct-drive hub motor) are argued in docs/hardware.md, "The hardware profile".

The semantics follow ODrive's firmware 0.5.x (Firmware/MotorControl/controller.cpp,
``Controller::update``; motor.cpp ``max_available_torque``): in torque mode the
setpoint is clamped to ±min(current_lim·Kt, torque_lim), then, with
``enable_torque_mode_vel_limit``, to [(−vel_limit − v)·vel_gain, (vel_limit −
v)·vel_gain] (``limitVel``), then clamped again; with ``enable_overspeed_error`` a
motor faster than ``vel_limit_tolerance · vel_limit`` sets the controller error
OVERSPEED and the axis error CONTROLLER_FAILED, and the axis disarms (IDLE).

The ceilings bound every safety timeout of the firmware node and the emulator
(docs/hardware.md, "Safety timeouts and their ceilings"): a configuration can make
fault detection slower, never switch it off; every physical field is bounded too
(:data:`PROFILE_CEILINGS`).
"""

from __future__ import annotations

import functools
import math
import struct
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
    "preflight_timeout": 5.0,  # pre-flight: each RTR request's replies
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


#: Upper bounds of the profile's physical fields (docs/hardware.md, "The hardware
#: profile"): each must be positive, finite and at most this.
PROFILE_CEILINGS: dict[str, float] = {
    "gear_ratio": 100.0,  # motor turns per wheel turn
    "gear_efficiency": 1.0,  # η: wheel torque = η · ratio · motor torque
    "torque_lim": 20.0,  # N·m at the motor (an ODrive v3.6 at 120 A with a Kt of 0.15)
    "current_lim": 120.0,  # A: an ODrive v3.6's hardware current ceiling
    "vel_limit": 200.0,  # turns/s at the motor (12 000 rpm)
    "vel_gain": 100.0,  # N·m/(turn/s) at the motor (a direct-drive hub: 15)
    "vel_limit_tolerance": 10.0,  # ratio to vel_limit (at least 1)
    "torque_constant": 2.0,  # N·m/A (8.27 / KV: KV >= 4.1)
    "phase_resistance": 10.0,  # Ω
    "pole_pairs": 64,
    "encoder_cpr": 1 << 24,  # counts per motor turn (int32 shadow counts)
    "vbus_ocv": 60.0,  # V: above an ODrive v3.6's 56-V rating
    "vbus_resistance": 10.0,  # Ω
    "vbus_min": 60.0,
    "vbus_max": 60.0,
}
#: fields that are counts (integers >= 1)
_COUNTS = ("pole_pairs", "encoder_cpr")


def check_bounded(name: str, value: object) -> float:
    """``value`` if a positive, finite number at most its ceiling; else ConfigError."""
    lim = PROFILE_CEILINGS[name]
    if name in _COUNTS:
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= lim:
            raise ConfigError(f"{name}: expected an integer >= 1 and <= {lim:g}, got {value!r}")
        return float(value)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{name}: expected a number, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ConfigError(f"{name}: expected a positive, finite number, got {value!r}")
    if v > lim:
        raise ConfigError(
            f"{name}: expected at most {lim:g} (its ceiling, docs/hardware.md), got {v:g}"
        )
    return v


def f32(x: float) -> float:
    """``x`` rounded to float32 (what an ODrive's float config and the wire hold)."""
    try:
        return float(struct.unpack("<f", struct.pack("<f", x))[0])
    except OverflowError:
        return math.copysign(math.inf, x)


def f32_at_most(x: float) -> float:
    """The largest float32 <= ``x`` (x finite)."""
    r = f32(x)
    if r <= x:
        return r
    bits = struct.unpack("<i", struct.pack("<f", r))[0]  # one float32 step towards -inf
    step = -1 if r > 0 else 1
    return float(struct.unpack("<f", struct.pack("<i", bits + step))[0])


@dataclass(frozen=True)
class HardwareProfile:
    """The drives as configured, in ODrive's names and units: AT THE MOTOR.

    The gearbox: ``gear_ratio`` N (motor turns per wheel turn; 1 = direct drive) and
    ``gear_efficiency`` η in (0, 1] (wheel torque = η·N·motor torque).

    The drive (ODrive 0.5.x config, motor-shaft units): ``torque_lim`` [N·m]
    (motor.config.torque_lim), ``current_lim`` [A] (motor.config.current_lim; what
    Set_Limits sets), ``torque_constant`` [N·m/A] (motor.config.torque_constant),
    ``phase_resistance`` [Ω] and ``pole_pairs`` (motor.config), ``encoder_cpr``
    [counts per motor turn] (encoder.config.cpr), ``vel_limit`` [turns/s]
    (controller.config.vel_limit; Set_Limits sets it), ``vel_gain`` [N·m/(turn/s)]
    (controller.config.vel_gain: the slope of the torque-mode velocity limiter),
    ``vel_limit_tolerance`` [ratio], ``enable_overspeed_error``,
    ``enable_torque_mode_vel_limit`` (controller.config) and ``watchdog_timeout`` [s]
    (axis.config.watchdog_timeout; the watchdog is always enabled).

    The supply: a battery of open-circuit voltage ``vbus_ocv`` [V] and internal
    resistance ``vbus_resistance`` [Ω] (what Get_Bus_Voltage_Current reports), and the
    bus-voltage range ``vbus_min``..``vbus_max`` [V] the firmware's pre-flight accepts.
    """

    name: str = "custom"
    gear_ratio: float = 10.0
    gear_efficiency: float = 0.9
    torque_lim: float = 1.3334
    current_lim: float = 50.0
    torque_constant: float = 8.27 / 270
    phase_resistance: float = 0.039
    pole_pairs: int = 7
    encoder_cpr: int = 8192
    vel_limit: float = 40.0
    vel_gain: float = 1.0 / 6.0
    vel_limit_tolerance: float = 1.2
    enable_overspeed_error: bool = True
    enable_torque_mode_vel_limit: bool = True
    watchdog_timeout: float = 0.5
    vbus_ocv: float = 24.0
    vbus_resistance: float = 0.05
    vbus_min: float = 21.0
    vbus_max: float = 26.0

    def __post_init__(self) -> None:
        for key in PROFILE_CEILINGS:
            check_bounded(key, getattr(self, key))
        if not self.vel_limit_tolerance >= 1.0:
            raise ConfigError(
                "vel_limit_tolerance: expected a finite ratio >= 1 (ODrive trips above "
                f"vel_limit_tolerance·vel_limit), got {self.vel_limit_tolerance!r}"
            )
        if not self.vbus_min < self.vbus_max:
            raise ConfigError(
                f"vbus_min: expected below vbus_max ({self.vbus_max:g} V), got {self.vbus_min:g}"
            )
        check_timeout("watchdog_timeout", self.watchdog_timeout)

    # ------------------------------------------------------------- the drive (motor)
    @functools.cached_property
    def wire_limits(self) -> tuple[float, float]:
        """(vel_limit [turns/s], current_lim [A]) as float32: what the drive holds and
        what Set_Limits carries."""
        return f32(self.vel_limit), f32(self.current_lim)

    def max_available_torque(self, current_lim: float | None = None) -> float:
        """motor.cpp ``Motor::max_available_torque``: clamp(current_lim·Kt, 0,
        torque_lim) [N·m at the motor]."""
        cl = self.wire_limits[1] if current_lim is None else current_lim
        t = cl * self.torque_constant
        t = 0.0 if t < 0.0 else t  # max(t, 0.0), as drive_torque writes it
        tl = self.torque_lim
        return tl if tl < t else t  # min(t, torque_lim)

    def overspeed_at(self, vel_limit: float | None = None) -> float | None:
        """Motor rate [turns/s] above which the drive trips (None: error disabled)."""
        if not self.enable_overspeed_error:
            return None
        return self.vel_limit_tolerance * (self.wire_limits[0] if vel_limit is None else vel_limit)

    def applied_torque(
        self,
        torque: float,
        vel: float,
        vel_limit: float | None = None,
        current_lim: float | None = None,
    ) -> float:
        """The torque [N·m at the motor] the drive applies for setpoint ``torque`` at
        motor rate ``vel`` [turns/s] (controller.cpp ``Controller::update``: clamp at
        ±max_available_torque, ``limitVel``, clamp again). ``vel_limit`` and
        ``current_lim``: the axis' own (Set_Limits), default the profile's."""
        vl = self.wire_limits[0] if vel_limit is None else vel_limit
        cl = self.wire_limits[1] if current_lim is None else current_lim
        return self.drive_torque(torque, vel, vl, cl)[0]

    def drive_torque(
        self, torque: float, vel: float, vel_limit: float, current_lim: float
    ) -> tuple[float, float]:
        """:meth:`applied_torque` with the axis' own limits given, and the clamp it used
        (:meth:`max_available_torque` of ``current_lim``): (applied, clamp) in one call,
        the emulated drive's path at every internal step."""
        # Each min(max(x, lo), hi) is written out as the builtins decide: max(a, b) is
        # ``b if b > a else a`` and min(a, b) is ``b if b < a else a`` (the first
        # argument unless the second compares strictly beyond it, NaN and -0.0 alike),
        # the same floats without the calls, which were most of the drive's time.
        lim = self.max_available_torque(current_lim)
        lo = -lim
        t = lo if lo > torque else torque
        t = lim if lim < t else t
        if self.enable_torque_mode_vel_limit:
            g = self.vel_gain
            lo, hi = (-vel_limit - vel) * g, (vel_limit - vel) * g
            t = lo if lo > t else t
            t = hi if hi < t else t
        lo = -lim
        t = lo if lo > t else t
        return (lim if lim < t else t), lim

    # -------------------------------------------------------------- at the wheel
    @property
    def torque_limit(self) -> float:
        """The drive's torque limit at the wheel [N·m]: η·N·max_available_torque."""
        return self.gear_efficiency * self.gear_ratio * self.max_available_torque()

    @property
    def wheel_vel_limit(self) -> float:
        """vel_limit at the wheel [turns/s]."""
        return self.vel_limit / self.gear_ratio

    @property
    def overspeed(self) -> float | None:
        """Wheel rate [turns/s] above which the drive trips (None: error disabled)."""
        trip = self.overspeed_at()
        return None if trip is None else trip / self.gear_ratio

    def describe(self) -> str:
        """One line for outputs: ``drive limits: <name> (±12 N·m at the wheel, ...)``."""
        trip = self.overspeed
        return (
            f"drive limits: {self.name} (gear {self.gear_ratio:g}:1, η {self.gear_efficiency:g};"
            f" ±{self.torque_limit:.4g} N·m at the wheel = ±{self.max_available_torque():.4g}"
            f" N·m at the motor, vel_limit {self.vel_limit:g} turns/s at the motor "
            f"({self.wheel_vel_limit:g} at the wheel), overspeed trip "
            + (f"{trip:g} turns/s at the wheel" if trip is not None else "off")
            + f", watchdog {self.watchdog_timeout:g} s)"
        )


class WireUnits:
    """Wire (motor shaft: turns, turns/s, N·m at the motor) <-> wheel, in ONE place.

    The firmware's edge (and every path that must compute what the firmware does:
    the in-process trial, replay) converts with this; its core stays in wheel units.
    Positions and speeds ÷ N; torques ÷ (N·η), rounded to float32 (what the frame
    carries) and held within the drive's max_available_torque (a rounding above it
    would be clamped by the drive and counted). ``None``: no profile, the identity
    (the wire is at the wheel, the paper's simulation).
    """

    __slots__ = ("_lim", "_per_wheel", "ratio")

    def __init__(self, hw: HardwareProfile | None) -> None:
        self.ratio = hw.gear_ratio if hw is not None else 1.0
        self._per_wheel = (hw.gear_ratio * hw.gear_efficiency) if hw is not None else 1.0
        self._lim = f32_at_most(hw.max_available_torque()) if hw is not None else math.inf

    def wheel(self, motor: float) -> float:
        """A position [turns] or speed [turns/s] at the wheel from the motor's."""
        return motor / self.ratio

    def motor_torque(self, wheel_torque: float) -> float:
        """The Set_Input_Torque value [N·m at the motor] for ``wheel_torque`` [N·m]."""
        t = f32(wheel_torque / self._per_wheel)
        lim = self._lim
        if t > lim:
            return lim
        if t < -lim:
            return -lim
        return t


#: The line printed when a command runs without drive limits.
NO_LIMITS_LINE = "drive limits: none (the paper's simulation has none)"


#: ``--hardware NAME``: the packaged profiles, by name
PACKAGED: dict[str, str] = {"default": "hardware.toml", "hub": "hardware-hub.toml"}


def default_profile_path(name: str = "default") -> Path:
    """A packaged profile: ``default`` (protocol/hardware.toml) or ``hub``."""
    return Path(str(resources.files("protocol").joinpath(PACKAGED[name])))


def load_profile(path: str | Path | None = None) -> HardwareProfile:
    """The profile in ``path`` (None: the packaged one); every key checked."""
    p = default_profile_path() if path is None else Path(path)
    data = load_toml(p)
    try:
        return from_mapping(HardwareProfile, data, "hardware")
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None


def resolve_profile(choice: str | None, default_on: bool) -> HardwareProfile | None:
    """``--hardware`` resolved: a file, a packaged profile's name (``default``,
    ``hub``), ``none`` (no limits), or unset: the default profile when
    ``default_on``, else none."""
    if choice is None:
        return load_profile() if default_on else None
    if choice == NO_LIMITS:
        return None
    if choice in PACKAGED:
        return load_profile(default_profile_path(choice))
    return load_profile(choice)
