"""The firmware node's configuration (the ``[node]`` table) and its bounds.

Its own room because it changes with the knobs and their safety ceilings
(docs/hardware.md "Bounds of every number", docs/config.md), not with how the node
runs: every value is checked here, before anything is allocated or sent, as an ODrive
checks its ``config_`` on ``apply_config``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from firmware.sampling import DEFAULT_TOLERANCE, FEEDBACK_SOURCES
from firmware.scheduler import GcPolicy
from protocol import frametable
from protocol.configtools import (
    MAX_SECONDS,
    ConfigError,
    check_positive,
    check_record_rows,
)
from protocol.hardware import (
    CEILINGS,
    STALE_PERIODS_MAX,
    check_timeout,
)

Clock = Literal["lockstep", "realtime"]
Feedback = Literal["rtr", "cyclic", "auto"]
DeadlinePhase = Literal["stream", "free"]
SIDE = ("0 (right)", "1 (left)")
#: Keys of the ``[node]`` table that an older release named otherwise (old: message).
RENAMED_KEYS = {
    "request_feedback": 'replaced by feedback = "rtr" (true: RTR at each deadline) '
    'or "cyclic" (the newest cyclic estimate; docs/architecture.md)',
}


@dataclass(frozen=True)
class NodeConfig:
    """Scheduling and safety limits of the firmware node (times in seconds).

    Stale feedback: in realtime an estimate older than ``max(stale_periods·T, stale_floor)``
    is a fault; in lockstep, waiting longer than ``lockstep_timeout`` for the next step's
    estimates is. The floor exists because shared virtual machines stall for ~140 ms now and
    then, more under load (docs/timing.md); on a real board set it to 0. ``max_speed``
    [turns/s] and ``max_position`` [turns] bound plausible encoder values, in the wire's
    units (the motor shaft's, with a hardware profile).
    """

    clock: Clock = "lockstep"
    seconds: float | None = None
    right_node: int = frametable.AXIS_RIGHT
    left_node: int = frametable.AXIS_LEFT
    startup_timeout: float = 5.0
    stale_periods: int = 5
    #: [s] the stale limit's floor: 0 (none: a real board, docs/hardware.md) up to 2 s
    stale_floor: float = 0.5
    lockstep_timeout: float = 1.0
    heartbeat_timeout: float = 1.0
    ack_timeout: float = 0.3
    telemetry_every: int | None = None  #: cycles between telemetry (default: 10 Hz)
    max_rx_per_cycle: int = 20_000
    #: realtime: the drain at the start of a cycle stops after this fraction of T (a
    #: flood cannot take the loop; frames left queued age, and the stale check sees it)
    rx_budget: float = 0.4
    #: a wheel estimate faster than this [turns/s] is implausible (a fault); positive,
    #: at most 1000 turns/s (docs/hardware.md, "Bounds of every number")
    max_speed: float = 200.0
    #: a wheel position beyond ± this [turns] is implausible (a fault); positive, at
    #: most 2^24 turns, the last whole turn CANSimple's float32 carries exactly
    max_position: float = 1e7
    #: [s] busy-wait this long before each deadline (0: pure sleep); at most T
    spin_margin: float = 200e-6
    #: [s] realtime: wake this long before the spin margin and warm the caches with a
    #: dry step of a shadow controller (the same code on arrays of its own) and a read of
    #: the estimator's P, then spin to the deadline; 0: only the read of P, at the
    #: spin's start; unset: 400 µs at T >= 5 ms, 0 below (a shorter sleep leaves them
    #: warm); at most T/4
    warm_lead: float | None = None
    gc_policy: GcPolicy = "freeze"
    cpu_affinity: tuple[int, ...] | None = None
    sched_fifo_priority: int | None = None
    record_capacity: int = 0
    #: rows of the per-estimate receive records (None: derived from ``record_capacity``,
    #: enough for both RTR replies per cycle plus cyclic estimates every 5 ms per axis)
    rx_record_capacity: int | None = None
    #: realtime feedback: "rtr" (request both estimates at each deadline; right with any
    #: encoder_rate_ms) or "cyclic" (the newest of the drives' cyclic estimates, no
    #: request, no round trip; needs T a whole multiple of encoder_rate_ms, with the
    #: deadlines on the stream's phase, or encoder_rate_ms <= 2 sample windows; docs/timing.md
    #: "Feedback source" has both measured) or "auto" (cyclic if the deadlines lock to
    #: the drives' stream, deadline_phase "stream", else rtr; said before the loop);
    #: unset: "auto" at T < 5 ms, where a round trip and a step do not fit T/4, "rtr" from
    #: 5 ms on
    feedback: Feedback | None = None
    #: realtime, cyclic feedback: "stream" puts the deadlines just after the drives'
    #: broadcasts (firmware/streamphase.py; a free grid when T is not a whole multiple
    #: of the stream's period), "free" starts the grid one period after the set-up
    deadline_phase: DeadlinePhase = "stream"
    #: the sample window (default min(T/4, 5 ms)): rtr replies must arrive within it
    #: after the deadline's request, a cyclic sample be taken within it of the deadline
    sample_timeout: float | None = None
    #: realtime: an interval is regular (the estimator learns) only if the previous
    #: torque was sent, and the samples are spaced, within this fraction of T
    #: (firmware/sampling.py, docs/architecture.md "Irregular sampling")
    regular_tolerance: float = DEFAULT_TOLERANCE
    #: pre-flight: how long to wait for the replies to each request [s] (ceiling 5 s)
    preflight_timeout: float = 1.0

    def __post_init__(self) -> None:
        if self.clock not in ("lockstep", "realtime"):
            raise ConfigError(f"clock: expected 'lockstep' or 'realtime', got {self.clock!r}")
        if self.seconds is not None and not 0 < self.seconds <= MAX_SECONDS:
            raise ConfigError(
                f"seconds: expected 0 < seconds <= 86400 (24 h), got {self.seconds!r}"
            )
        check_node_timeouts(self)
        if not 0.0 < self.rx_budget <= 1.0:
            raise ConfigError(
                f"rx_budget: expected a fraction of T in (0, 1], got {self.rx_budget!r}"
            )
        if self.max_rx_per_cycle < 1:
            raise ConfigError(
                f"max_rx_per_cycle: expected an integer >= 1, got {self.max_rx_per_cycle!r}"
            )
        if self.feedback is not None and self.feedback not in FEEDBACK_SOURCES:
            raise ConfigError(f"feedback: expected rtr, cyclic or auto, got {self.feedback!r}")
        if self.deadline_phase not in ("stream", "free"):
            raise ConfigError(
                f"deadline_phase: expected stream or free, got {self.deadline_phase!r}"
            )
        if self.gc_policy not in ("freeze", "disable", "off"):
            raise ConfigError(f"gc_policy: expected freeze, disable or off, got {self.gc_policy!r}")
        if not 0.0 < self.regular_tolerance < 1.0:  # also rejects NaN
            raise ConfigError(
                "regular_tolerance: expected a fraction of T in (0, 1), "
                f"got {self.regular_tolerance!r}"
            )
        check_plausibility_bounds(self)


#: ceilings of the encoder plausibility bounds (docs/hardware.md)
MAX_SPEED_CEILING, MAX_POSITION_CEILING = 1000.0, float(2**24)


def check_plausibility_bounds(cfg: NodeConfig) -> None:
    """The encoder plausibility bounds (a fault detector: loosened, never off) and the
    preallocated records' rows, bounded before anything is allocated."""
    check_positive("max_speed", cfg.max_speed, MAX_SPEED_CEILING, "turns/s")
    check_positive("max_position", cfg.max_position, MAX_POSITION_CEILING, "turns")
    sm = cfg.spin_margin
    if isinstance(sm, bool) or not isinstance(sm, int | float) or not 0.0 <= sm <= 1.0:
        raise ConfigError(f"spin_margin: expected 0 .. 1 s (and at most T), got {sm!r}")
    check_record_rows(cfg.record_capacity, "record_capacity")
    if cfg.rx_record_capacity is not None:
        check_record_rows(cfg.rx_record_capacity, "rx_record_capacity")


def check_node_timeouts(cfg: NodeConfig) -> None:
    """Every safety timeout positive, finite and under its ceiling (protocol.hardware);
    ``stale_floor`` may be 0 (no floor: the limit is then stale_periods·T alone)."""
    for name in ("startup_timeout", "lockstep_timeout", "heartbeat_timeout", "ack_timeout",
                 "preflight_timeout"):  # fmt: skip
        check_timeout(name, getattr(cfg, name))
    sp = cfg.stale_periods
    if isinstance(sp, bool) or not isinstance(sp, int) or not 1 <= sp <= STALE_PERIODS_MAX:
        raise ConfigError(
            f"stale_periods: expected an integer >= 1 and <= {STALE_PERIODS_MAX}, got {sp!r}"
        )
    sf = cfg.stale_floor
    if isinstance(sf, int | float) and not isinstance(sf, bool) and sf < 0:
        raise ConfigError(
            "stale_floor: expected 0 (no floor: the limit is stale_periods·T) or a positive "
            f"number of seconds, got {sf!r}"
        )
    if sf != 0:
        check_timeout("stale_floor", sf)
    if cfg.sample_timeout is not None:
        check_timeout("sample_timeout", cfg.sample_timeout)


#: the default warm lead [s] at T >= WARM_FROM [s] (NodeConfig.warm_lead)
WARM_LEAD, WARM_FROM = 400e-6, 5e-3


#: below this period [s] an unset ``feedback`` is "auto", from it on "rtr"
#: (NodeConfig.feedback; docs/timing.md, "Feedback source")
AUTO_FEEDBACK_BELOW = 5e-3


def feedback_source(cfg: NodeConfig, T: float) -> str:
    """The feedback source asked for at period T [s]: ``feedback``, or its default by T
    when unset ("auto" stays "auto": the node resolves it on the stream it watches)."""
    if cfg.feedback is not None:
        return cfg.feedback
    return "auto" if T < AUTO_FEEDBACK_BELOW - 1e-12 else "rtr"


def warm_lead(cfg: NodeConfig, T: float) -> float:
    """The warm lead the realtime loop uses at period T [s] (``warm_lead`` resolved)."""
    if cfg.warm_lead is not None:
        return float(cfg.warm_lead)
    return WARM_LEAD if T >= WARM_FROM - 1e-12 else 0.0


def check_period_timeouts(cfg: NodeConfig, T: float) -> float:
    """The stale limit max(stale_periods·T, stale_floor) [s], checked against its
    ceiling, and ``sample_timeout`` <= T/2; returns the realtime stale limit."""
    limit = max(cfg.stale_periods * T, cfg.stale_floor)
    if limit > CEILINGS["stale_limit"]:
        raise ConfigError(
            f"stale_periods: the stale limit max(stale_periods·T, stale_floor) = "
            f"{limit:g} s is above its safety ceiling of {CEILINGS['stale_limit']:g} s "
            "(docs/hardware.md)"
        )
    sm = cfg.spin_margin
    if not (isinstance(sm, int | float) and 0.0 <= sm <= T):  # also rejects NaN
        raise ConfigError(f"spin_margin: expected 0 .. T = {T:g} s of busy-wait, got {sm!r}")
    wl = cfg.warm_lead
    if wl is not None and not (
        isinstance(wl, int | float) and not isinstance(wl, bool) and 0.0 <= wl <= T / 4
    ):
        raise ConfigError(f"warm_lead: expected 0 .. T/4 = {T / 4:g} s, got {wl!r}")
    st = cfg.sample_timeout
    if st is not None and st > T / 2:
        raise ConfigError(f"sample_timeout: {st:g} s is more than half the period T = {T:g} s")
    return limit
