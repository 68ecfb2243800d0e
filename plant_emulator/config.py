"""The emulator node's configuration (the ``[emulator]`` table) and its bounds.

Its own room because it changes with what a user may set, not with how the node
runs: :mod:`hil.cli.configdoc` documents it and :mod:`hil.nodeconfigs` builds it from
files and options, without the node (docs/hardware.md, "Bounds of every number").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from plant_emulator.cyclic import ENCODER_RATE_MS, HEARTBEAT_RATE_MS, check_rate_ms
from protocol import frametable
from protocol.configtools import MAX_SECONDS, ConfigError, check_positive, check_record_rows
from protocol.hardware import check_timeout

Clock = Literal["lockstep", "realtime"]


@dataclass(frozen=True)
class EmulatorNodeConfig:
    """Behaviour of the emulator node (times in seconds)."""

    clock: Clock = "lockstep"
    #: the drives' torque watchdog [s]; None: the hardware profile's (never off)
    watchdog_timeout: float | None = None
    #: Heartbeat every this many ms, every state (axis.config.can.heartbeat_rate_ms; 0 = off)
    heartbeat_rate_ms: float = HEARTBEAT_RATE_MS
    #: Get_Encoder_Estimates every this many ms, every state (axis.config.can.encoder_rate_ms;
    #: 0 = off); lockstep sends the step's pair whatever the rate (docs/protocol.md)
    encoder_rate_ms: float = ENCODER_RATE_MS
    right_node: int = frametable.AXIS_RIGHT
    left_node: int = frametable.AXIS_LEFT
    publish_truth: bool = True
    #: Sim_Pose frames every this much simulated time [s], at most 1 s (the truth a
    #: run's verdict reads; ``publish_truth = false`` is the one way to stop it)
    truth_period: float = 0.1
    max_sim_seconds: float | None = None  #: stop when simulated time reaches this
    #: exit when no frame at all arrives for this long: code 0 if the axes had been run
    #: and left IDLE without error (the controller finished), else 1; at most 1 h
    #: [s]; unset: never
    idle_exit: float | None = 30.0
    truth_capacity: int = 200_000  #: preallocated rows of the recorded truth
    #: divergence guard [rad/s]: a wheel faster than this (or a non-finite state) trips
    #: both drives and stops the wheels, with or without a hardware profile (the
    #: profile's own overspeed trip is ODrive's, per axis, and much lower); at most
    #: 1000 rad/s: a guard can be loosened, never switched off
    overspeed: float = 300.0
    estimate_capacity: int = 0  #: rows of the per-estimate send records (timing; 0: none)
    #: realtime: busy-wait this long [s] before each cyclic estimate broadcast, so that it
    #: leaves on its instant as a drive's timer sends it, not a sleep's overshoot late
    #: (0: sleep to it); at most 5 ms
    broadcast_spin: float = 200e-6
    #: realtime: run the twin's loop SCHED_FIFO at this priority (1..99) if permitted, so
    #: that its broadcasts keep their instants as a drive's own timer does whatever the
    #: host runs beside it (a failure is reported, never raised); unset: SCHED_OTHER
    #: (``dualcan jitter --fifo PRIO`` sets it to PRIO − 1); lockstep never changes it
    sched_fifo_priority: int | None = None

    def __post_init__(self) -> None:
        if self.clock not in ("lockstep", "realtime"):
            raise ConfigError(f"clock: expected 'lockstep' or 'realtime', got {self.clock!r}")
        if self.watchdog_timeout is not None:
            check_timeout("watchdog_timeout", self.watchdog_timeout)
        check_rate_ms("heartbeat_rate_ms", self.heartbeat_rate_ms)
        check_rate_ms("encoder_rate_ms", self.encoder_rate_ms)
        m = self.max_sim_seconds
        if m is not None and not 0 < m <= MAX_SECONDS:
            raise ConfigError(f"max_sim_seconds: expected 0 < seconds <= 86400 (24 h), got {m!r}")
        check_emulator_bounds(self)
        b = self.broadcast_spin
        if isinstance(b, bool) or not isinstance(b, int | float) or not 0.0 <= b <= 5e-3:
            raise ConfigError(f"broadcast_spin: expected 0 .. 0.005 s, got {b!r}")
        q = self.sched_fifo_priority
        if q is not None and (isinstance(q, bool) or not isinstance(q, int) or not 1 <= q <= 99):
            raise ConfigError(f"sched_fifo_priority: expected a whole number 1 .. 99, got {q!r}")


#: ceilings (docs/hardware.md, "Bounds of every number"): divergence guard [rad/s],
#: Sim_Pose period [s], idle exit [s]
OVERSPEED_CEILING, TRUTH_PERIOD_CEILING, IDLE_EXIT_CEILING = 1000.0, 1.0, 3600.0


def check_emulator_bounds(cfg: EmulatorNodeConfig) -> None:
    """The divergence guard, the truth's period, the idle exit and the preallocated
    records: positive, finite, under their ceilings."""
    check_positive("overspeed", cfg.overspeed, OVERSPEED_CEILING, "rad/s")
    check_positive("truth_period", cfg.truth_period, TRUTH_PERIOD_CEILING, "s")
    if cfg.idle_exit is not None:
        check_positive("idle_exit", cfg.idle_exit, IDLE_EXIT_CEILING, "s")
    check_record_rows(cfg.truth_capacity, "truth_capacity")
    check_record_rows(cfg.estimate_capacity, "estimate_capacity")
