"""The firmware node: the controller core behind a CAN interface, as on a drive board.

Start-up, as on real hardware (docs/hardware.md):

1. wait for a heartbeat from both axes (``startup_timeout``);
2. pre-flight (:meth:`FirmwareNode._preflight`): no latched axis, motor or encoder
   error, the bus voltage within the profile's range, encoder estimates arriving and
   finite (RTR requests, each wait bounded); a failed check is a named reason and
   exit 6, and errors are cleared on the drive by a person, not by us;
3. ``Set_Limits`` (the profile's vel_limit and current_lim), ``Set_Controller_Mode``
   torque/passthrough, ``Set_Input_Torque`` 0 and ``Set_Axis_State``
   CLOSED_LOOP_CONTROL to both axes;
4. confirm CLOSED_LOOP_CONTROL in a later heartbeat of each axis.

Units: the frames carry the motor shaft's (turns, turns/s, N·m at the motor), as an
ODrive does; :class:`protocol.hardware.WireUnits` converts them at this edge, from
the hardware profile (gear ratio and efficiency), and the core stays at the wheel.

Then one cycle per sampling instant k:

* **lockstep**: a cycle runs when a new encoder estimate of *both* axes has arrived;
* **lockstep**: estimates that arrive before both axes confirmed closed loop (the
  drives' cyclic stream while they are IDLE) are not a step's: the first step is the
  pair the emulator publishes when both axes are in closed loop;
* **realtime**: :class:`firmware.scheduler.FixedRateLoop` wakes on absolute monotonic
  deadlines; the cycle takes its sample from the ``feedback`` source: ``rtr``
  requests fresh estimates of both axes (CANSimple remote/RTR frames for
  Get_Encoder_Estimates, which an ODrive answers at once) and waits for them at most
  ``sample_timeout``; ``cyclic`` takes the newest of the estimates the drives
  broadcast every ``encoder_rate_ms``, listening at most ``sample_timeout`` past the
  deadline if the newest is older than that before it (no request, no round trip;
  :class:`firmware.sampling.CyclicFeedback`). Sampling within the window of the
  deadline keeps the feedback delay small against T: the dead-beat laws (7) and
  (14) assume none. Irregular samples
  follow :mod:`firmware.sampling`: the estimator learns only from regular
  intervals; a stale sample (late replies) coasts (zero torque); deadlines skipped
  in a stall advance the reference clock (:meth:`Controller.skip`).

A cycle: check the peers (heartbeat age, axis state and error, feedback age), run the
pure core, send both torques, send telemetry (status, tracking error, estimator
health, timing). Messages and arrays are allocated once.

Every fault path ends the same way (:meth:`FirmwareNode.safe_stop`): both torques 0,
both axes IDLE, the status frame with state FAULT and the fault bit, Estop if the
axes do not acknowledge IDLE within ``ack_timeout``, one line naming the cause, and
the :class:`firmware.faults.Fault` as exit code.

Every received frame is counted by kind; malformed ones (wrong length, unknown id,
non-finite or out-of-range values) are counted by reason and dropped. Every frame is
exactly one of: dropped (by reason), consumed (an encoder estimate or heartbeat of our
axes that was stored) or foreign (well-formed, not for us):
``sum(dropped) + consumed + foreign == rx_total``.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, NoReturn

import can
import numpy as np

from firmware.faults import Fault
from firmware.sampling import (
    DEFAULT_TOLERANCE,
    FEEDBACK_SOURCES,
    REGULAR,
    CyclicFeedback,
    SamplingPolicy,
    control_instant,
    instant_flags,
    skip_to,
)
from firmware.scheduler import FixedRateLoop, GcPolicy
from firmware.steplog import StepLog
from protocol import codec, framekinds, frametable, telemetry
from protocol.configtools import (
    MAX_RECORD_ROWS,
    MAX_SECONDS,
    ConfigError,
    check_positive,
    check_record_rows,
)
from protocol.hardware import (
    CEILINGS,
    STALE_PERIODS_MAX,
    HardwareProfile,
    WireUnits,
    check_timeout,
)
from protocol.onemaster import SecondSenderWatch, firmware_own_ids
from protocol.status import StatusWriter

if TYPE_CHECKING:  # the node is given a built controller; NodeConfig alone needs no filterpy
    from firmware.core.controller import Controller

Clock = Literal["lockstep", "realtime"]
Feedback = Literal["rtr", "cyclic"]
SIDE = ("0 (right)", "1 (left)")
#: Keys of the ``[node]`` table that an older release named otherwise (old: message).
RENAMED_KEYS = {
    "request_feedback": 'replaced by feedback = "rtr" (true: RTR at each deadline) '
    'or "cyclic" (the newest cyclic estimate; docs/architecture.md)',
}
#: Reasons a frame is dropped (index into ``FirmwareNode.dropped``).
DROP_REASONS = ("bad-length", "unknown-id", "non-finite", "out-of-range")
BAD_LENGTH, UNKNOWN_ID, NON_FINITE, OUT_OF_RANGE = range(4)
MODE_CODE = {name: i for i, name in enumerate(frametable.MODE_NAMES)}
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


@dataclass(frozen=True)
class NodeConfig:
    """Scheduling and safety limits of the firmware node (times in seconds).

    Stale feedback: in realtime an estimate older than ``max(stale_periods·T, stale_floor)``
    is a fault; in lockstep, waiting longer than ``lockstep_timeout`` for the next step's
    estimates is. The floor exists because shared virtual machines stall for ~140 ms now and
    then, more under load (docs/timing.md); on a real board set it to 0. ``max_speed``
    [turns/s] and ``max_position`` [turns] bound plausible encoder values, in the wire's
    units (the motor shaft's, with a hardware profile).
    ``inject_stall_at``/``inject_stall_s`` put a sleep into the core step of one cycle: a
    test hook for the timing machinery.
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
    gc_policy: GcPolicy = "freeze"
    cpu_affinity: tuple[int, ...] | None = None
    sched_fifo_priority: int | None = None
    record_capacity: int = 0
    #: rows of the per-estimate receive records (None: derived from ``record_capacity``,
    #: enough for both RTR replies per cycle plus cyclic estimates every 5 ms per axis)
    rx_record_capacity: int | None = None
    #: realtime feedback: "rtr" (request both estimates at each deadline; the default: right
    #: with any encoder_rate_ms) or "cyclic" (the newest of the drives' cyclic estimates, no
    #: request, no round trip; needs encoder_rate_ms <= 2 sample windows, e.g. 5 ms at
    #: T = 50 ms; docs/timing.md "Feedback source" has both measured)
    feedback: Feedback = "rtr"
    #: the sample window (default min(T/4, 5 ms)): rtr replies must arrive within it
    #: after the deadline's request, a cyclic sample be taken within it of the deadline
    sample_timeout: float | None = None
    #: realtime: an interval is regular (the estimator learns) only if the previous
    #: torque was sent, and the samples are spaced, within this fraction of T
    #: (firmware/sampling.py, docs/architecture.md "Irregular sampling")
    regular_tolerance: float = DEFAULT_TOLERANCE
    #: pre-flight: how long to wait for the replies to each request [s] (ceiling 5 s)
    preflight_timeout: float = 1.0
    inject_stall_at: int | None = None
    inject_stall_s: float = 0.0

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
        if self.feedback not in FEEDBACK_SOURCES:
            raise ConfigError(f"feedback: expected rtr or cyclic, got {self.feedback!r}")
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
    st = cfg.sample_timeout
    if st is not None and st > T / 2:
        raise ConfigError(f"sample_timeout: {st:g} s is more than half the period T = {T:g} s")
    return limit


#: what pre-flight requests of each axis (RTR), in this order
#: the pre-flight asks again for what is unanswered after this long [s] (a lost frame
#: is not a refusal), until ``preflight_timeout``
PREFLIGHT_RETRY = 0.1
_PREFLIGHT_GETS = (frametable.CMD_GET_MOTOR_ERROR, frametable.CMD_GET_ENCODER_ERROR,
                   frametable.CMD_GET_BUS_VOLTAGE_CURRENT,
                   frametable.CMD_GET_ENCODER_ESTIMATES)  # fmt: skip


class _StopError(Exception):
    """Internal: leave the loop with a fault (or a clean end)."""

    def __init__(self, fault: Fault, why: str) -> None:
        super().__init__(why)
        self.fault, self.why = fault, why


def _msg(arb_id: int, dlc: int = 8) -> can.Message:
    return can.Message(arbitration_id=arb_id, is_extended_id=False, data=bytearray(dlc))


def _monotonic_ns_of(wall: float, now_wall: float) -> int:
    """The monotonic instant [ns] of wall time ``wall`` (bus timestamps are wall time)."""
    return time.monotonic_ns() - int((now_wall - wall) * 1e9)


class FirmwareNode:
    """The controller firmware on one bus. ``run()`` returns the exit :class:`Fault`."""

    def __init__(
        self,
        bus: can.BusABC,
        controller: Controller,
        cfg: NodeConfig,
        status: StatusWriter | None = None,
        log: Callable[[str], None] | None = None,
        hardware: HardwareProfile | None = None,
    ) -> None:
        self.bus, self.ctrl, self.cfg = bus, controller, cfg
        #: the drives' profile (None: no limits, the wire carries wheel units)
        self.hardware = hardware
        #: the one conversion wire (motor shaft) <-> wheel; the core is in wheel units
        self.units = WireUnits(hardware)
        self.T = controller.T
        self.status = status or StatusWriter(None, "controller")
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.cls = framekinds.FrameClassifier(right=cfg.right_node, left=cfg.left_node)
        #: one master per identifier: frames with our transmit ids that we did not send
        own = firmware_own_ids(self.cls)
        self.one_master = SecondSenderWatch(own, names=own)
        ids = self.cls.ids
        self.n_cycles = None if cfg.seconds is None else round(cfg.seconds / self.T)
        self.telemetry_every = cfg.telemetry_every or max(1, round(0.1 / self.T))
        self._status_every = max(1, round(0.5 / self.T))  # status file at ~2 Hz, any T
        rt_stale_limit = check_period_timeouts(cfg, self.T)
        if cfg.clock == "realtime":
            self.stale_limit = rt_stale_limit
        else:
            self.stale_limit = cfg.lockstep_timeout
        # -- preallocated frames ---------------------------------------------------
        self.m_torque = (_msg(ids[framekinds.TORQUE_RIGHT]), _msg(ids[framekinds.TORQUE_LEFT]))
        self.m_state = (
            _msg(ids[framekinds.SET_AXIS_STATE_RIGHT]),
            _msg(ids[framekinds.SET_AXIS_STATE_LEFT]),
        )
        self.m_mode = (
            _msg(ids[framekinds.SET_CONTROLLER_MODE_RIGHT]),
            _msg(ids[framekinds.SET_CONTROLLER_MODE_LEFT]),
        )
        self.m_estop = (_msg(ids[framekinds.ESTOP_RIGHT], 0), _msg(ids[framekinds.ESTOP_LEFT], 0))
        self.m_limits = (_msg(self.cls.axis_id(0, frametable.CMD_SET_LIMITS)),
                         _msg(self.cls.axis_id(1, frametable.CMD_SET_LIMITS)))  # fmt: skip
        self.m_get = {
            cmd: tuple(
                can.Message(
                    arbitration_id=self.cls.axis_id(side, cmd),
                    is_extended_id=False,
                    is_remote_frame=True,
                    dlc=8,
                )
                for side in (0, 1)
            )
            for cmd in _PREFLIGHT_GETS
        }
        self.m_rtr = tuple(
            can.Message(arbitration_id=ids[k], is_extended_id=False, is_remote_frame=True, dlc=8)
            for k in (framekinds.ENCODER_RIGHT, framekinds.ENCODER_LEFT)
        )
        self.sample_timeout = (
            cfg.sample_timeout if cfg.sample_timeout is not None else min(self.T / 4, 5e-3)
        )
        self.late_samples = 0  # cycles whose requested estimates did not arrive in time
        self.sampling = SamplingPolicy(
            round(self.T * 1e9), cfg.regular_tolerance, cfg.record_capacity
        )
        self.sample_fresh = True  # realtime: this deadline's sample is fresh (sampling.py)
        self.cyclic = CyclicFeedback(round(self.sample_timeout * 1e9))
        self.sample_ns = 0  # monotonic: when they had (or the window closed)
        self.m_status = _msg(frametable.ID_CONTROLLER_STATUS)
        self.m_track = _msg(frametable.ID_TRACKING_ERROR)
        self.m_health = _msg(frametable.ID_ESTIMATOR_HEALTH)
        self.m_timing = _msg(frametable.ID_CONTROLLER_TIMING)
        self.m_instant = _msg(frametable.ID_CONTROLLER_INSTANT)
        # -- preallocated receive state -------------------------------------------
        self.enc_pos = [0.0, 0.0]
        self.enc_vel = [0.0, 0.0]
        self.enc_time = [0.0, 0.0]  # wall time (msg timestamp) of the newest estimate
        self.enc_count = [0, 0]
        self.enc_used = [0, 0]
        self.enc_digest = [0, 0]  # telemetry.sample_digest of the newest estimate's payload
        self.used_digest = [0, 0]  # ... of the estimates the core last ran on
        self.hb_state = [frametable.AXIS_STATE_UNDEFINED, frametable.AXIS_STATE_UNDEFINED]
        self.hb_error = [0, 0]
        self.hb_time = [0.0, 0.0]  # monotonic receipt time
        self.hb_count = [0, 0]
        self.enc_nonfinite = [0, 0]  # non-finite estimates received (dropped)
        # pre-flight replies: motor error, encoder error, (bus voltage, current), count
        self.motor_error: list[int | None] = [None, None]
        self.encoder_error: list[int | None] = [None, None]
        self.bus_vi: list[tuple[float, float] | None] = [None, None]
        self.preflight: list[dict[str, object]] = [{}, {}]  #: what pre-flight found
        self.counts = np.zeros(framekinds.N_KINDS, dtype=np.int64)
        self.dropped = np.zeros(len(DROP_REASONS), dtype=np.int64)
        self.foreign = 0
        self.rx_budget_hits = 0  # cycles whose drain stopped on the time budget (floods)
        self.consumed = 0  # stored encoder estimates and heartbeats of our axes
        self.rx_total = 0
        self.tx_errors = 0
        # -- per-cycle timing records (jitter) ------------------------------------
        n = cfg.record_capacity
        self.rec_core_ns = np.zeros(n, dtype=np.int64)
        self.rec_send_ns = np.zeros(n, dtype=np.int64)
        self.rec_age_ns = np.zeros(n, dtype=np.int64)
        self.rec_e2e_ns = np.full(n, -1, dtype=np.int64)
        self.rec_sample_ns = np.full(n, -1, dtype=np.int64)  # RTR → both replies
        self.rec_tx_wall_ns = np.zeros(n, dtype=np.int64)  # wall time just before the send
        self.rec_tx_count = np.zeros(n, dtype=np.int64)  # torque pairs sent so far
        # every valid encoder estimate received: side, payload, bus and read time (wall)
        m = cfg.rx_record_capacity
        if m is None:
            m = min(n * (2 + math.ceil(2 * self.T / 0.005)), MAX_RECORD_ROWS) if n else 0
        self.rx_side = np.zeros(m, dtype=np.int8)
        self.rx_data = np.zeros(m, dtype=np.uint64)
        self.rx_bus_ns = np.zeros(m, dtype=np.int64)
        self.rx_read_ns = np.zeros(m, dtype=np.int64)
        self.rx_rows = 0
        self.torques_sent = 0  # Set_Input_Torque pairs sent (start-up zero included)
        self._last_tx_wall = 0.0  # wall time of the last torque send
        self._e2e_open = -1  # record index waiting for its first reflected estimate
        # -- state -----------------------------------------------------------------
        self.state = frametable.STATE_INIT
        self.fault = Fault.NONE
        self.fault_bits = 0
        self.why = ""
        self.cycles = 0
        self.misses = 0
        self.max_abs_torque = 0.0
        self.loop: FixedRateLoop | None = None
        self._stop_reason: str | None = None
        self.t_start = 0.0
        self.t_running = 0.0
        self.t_last_feedback = 0.0  # monotonic receipt of the newest encoder estimate
        self.t_safe = 0.0  # monotonic: zero torques and IDLE sent
        self.t_safe_wall = 0.0  # the same instant, wall clock (as the frame timestamps)
        self.feedback_at_stop = 0.0  # wall: bus time of the older axis' newest estimate
        self.t_end_loop = 0.0  # monotonic: the loop ended (fault or done)
        self.acknowledged = False
        self.estop_sent = False
        self.steps: StepLog | None = None  #: per-step record of the core, if set
        self.estop_failed = False  #: Estop was needed but the bus refused it
        self.safe_frames_failed = 0  #: of the safe stop's zero-torque + IDLE frames
        self._gc_froze = False  # start-up froze the heap (realtime, gc_policy "freeze")

    # ================================================================== control
    def stop(self, reason: str = "interrupted") -> None:
        """Request a clean stop at the next cycle boundary (signal-safe)."""
        self._stop_reason = reason
        if self.loop is not None:
            self.loop.stop()

    # ================================================================ receiving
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
            self.enc_time[side] = ts if 0.0 < now_wall - ts < 10.0 else now_wall
            self.cyclic.received(side, _monotonic_ns_of(self.enc_time[side], now_wall))
            self.enc_count[side] += 1
            self.enc_digest[side] = telemetry.sample_digest(msg.data)
            self.consumed += 1
            self.t_last_feedback = time.monotonic()
            j = self.rx_rows
            if j < self.rx_side.shape[0]:
                self.rx_side[j] = side
                self.rx_data[j] = int.from_bytes(msg.data, "little")
                self.rx_bus_ns[j] = int(self.enc_time[side] * 1e9)
                self.rx_read_ns[j] = int(now_wall * 1e9)
                self.rx_rows = j + 1
            i = self._e2e_open
            if i >= 0 and self.enc_time[side] >= self._last_tx_wall:
                self.rec_e2e_ns[i] = int((self.enc_time[side] - self._last_tx_wall) * 1e9)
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
            raise _StopError(Fault.BUS_ERROR, f"receive failed: {exc}") from None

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
            raise _StopError(Fault.BUS_ERROR, f"send failed: {exc}") from None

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

    # ================================================================== start-up
    def _wait(self, until: Callable[[], bool], timeout: float, period: float = 0.1) -> bool:
        """Receive until ``until()`` holds or ``timeout`` passes; status every period."""
        t_end = time.monotonic() + timeout
        next_status = 0.0
        while not until():
            now = time.monotonic()
            if self._stop_reason is not None:
                raise _StopError(Fault.INTERRUPTED, self._stop_reason)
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
        streamed = self.cfg.clock == "realtime" and self.cfg.feedback == "cyclic"

        def has(cmd: int, s: int) -> bool:
            if cmd == frametable.CMD_GET_MOTOR_ERROR:
                return self.motor_error[s] is not None
            if cmd == frametable.CMD_GET_ENCODER_ERROR:
                return self.encoder_error[s] is not None
            if cmd == frametable.CMD_GET_BUS_VOLTAGE_CURRENT:
                return self.bus_vi[s] is not None
            return self.enc_count[s] > seen[s] or self.enc_nonfinite[s] > bad[s]

        def ask() -> None:  # what is still unanswered (a request or reply may be lost)
            for cmd in _PREFLIGHT_GETS:
                if streamed and cmd == frametable.CMD_GET_ENCODER_ESTIMATES:
                    continue
                for s in (0, 1):
                    if not has(cmd, s):
                        self._send(self.m_get[cmd][s])

        def answered() -> bool:
            return all(has(cmd, s) for cmd in _PREFLIGHT_GETS for s in (0, 1))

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
        raise _StopError(Fault.STARTUP, f"pre-flight: axis {SIDE[s]}: {why}")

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
            raise _StopError(
                Fault.STARTUP,
                f"no heartbeat from axis {' and '.join(missing)} within {cfg.startup_timeout:g} s",
            )
        self._preflight()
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
            raise _StopError(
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

    def _forget_estimates_before_closed_loop(self) -> None:
        """Lockstep: the drives' cyclic estimates while IDLE are not a step's sample;
        the step's pairs come after the heartbeats that confirmed closed loop (one
        sender's frames keep their order on the bus)."""
        self.enc_used[0], self.enc_used[1] = self.enc_count[0], self.enc_count[1]

    # ================================================================ the loop
    def _check_one_master(self) -> None:
        """A frame with one of our transmit ids that we did not send: a second master
        is on the bus (DESIGN.md, "One master per identifier"): stop, safely."""
        if self.one_master.seen:
            raise _StopError(Fault.SECOND_SENDER, self.one_master.describe())

    def _check_peers(self, waiting_since: float | None = None) -> None:
        self._check_one_master()
        now = time.monotonic()
        for s in (0, 1):
            if now - self.hb_time[s] > self.cfg.heartbeat_timeout:
                raise _StopError(
                    Fault.PEER_LOST,
                    f"no heartbeat from axis {SIDE[s]} for {now - self.hb_time[s]:.3f} s "
                    f"(limit {self.cfg.heartbeat_timeout:g} s)",
                )
            if self.hb_error[s] or self.hb_state[s] != frametable.CLOSED_LOOP_CONTROL:
                waited = ""
                if waiting_since is not None and now - waiting_since > 0.1:
                    missing = [SIDE[a] for a in (0, 1) if self.enc_count[a] <= self.enc_used[a]]
                    waited = (
                        f" while waiting {now - waiting_since:.3f} s for the encoder estimate "
                        f"of axis {' and '.join(missing) or '?'}"
                    )
                raise _StopError(
                    Fault.AXIS_ERROR,
                    f"axis {SIDE[s]} left closed loop: "
                    f"{describe_axis(self.hb_state[s], self.hb_error[s])}{waited}",
                )

    def _sample(self) -> None:
        """Request both estimates (RTR) and wait for them, at most ``sample_timeout``.

        Sets ``sample_fresh`` (an estimate of each axis stamped on the bus after the
        request arrived in the window: a frame queued before it does not count) and
        ``sample_ns``."""
        seen0, seen1 = self.enc_count
        t0 = time.perf_counter_ns()
        t_req = time.time()  # an estimate stamped on the bus before this predates the request
        self._send(self.m_rtr[0])
        self._send(self.m_rtr[1])
        t_end = time.monotonic() + self.sample_timeout
        self.sample_fresh = False
        et = self.enc_time
        while (
            self.enc_count[0] == seen0
            or self.enc_count[1] == seen1
            or et[0] < t_req
            or et[1] < t_req
        ):
            left = t_end - time.monotonic()
            if left <= 0:
                self.late_samples += 1
                self.sample_ns = time.monotonic_ns()
                return
            msg = self._recv(left)
            if msg is not None:
                self.handle(msg)
        self.sample_fresh = True
        self.sample_ns = time.monotonic_ns()
        i = self.cycles
        if i < self.cfg.record_capacity:
            self.rec_sample_ns[i] = time.perf_counter_ns() - t0

    def _sample_cyclic(self, deadline_ns: int) -> None:
        """The ``cyclic`` source: the newest cyclic estimates (drained already); if the
        sample they make is older than the window before the deadline, listen (no
        request) until one that is not arrives, at most until the window after it.

        Sets ``sample_fresh`` and ``sample_ns`` (the sample's instant, monotonic)."""
        cf = self.cyclic
        t0 = time.perf_counter_ns()
        end_ns = cf.window_end_ns(deadline_ns)
        while not cf.fresh(deadline_ns):
            left = (end_ns - time.monotonic_ns()) * 1e-9
            if left <= 0:
                break
            msg = self._recv(left)
            if msg is not None:
                self.handle(msg)
        self.sample_fresh = cf.fresh(deadline_ns)
        if not self.sample_fresh:
            self.late_samples += 1
        self.sample_ns = cf.sample_ns() if min(self.enc_count) > 0 else time.monotonic_ns()
        i = self.cycles
        if i < self.cfg.record_capacity:
            self.rec_sample_ns[i] = time.perf_counter_ns() - t0

    def _cycle(self, lateness_ns: int, reason: int = REGULAR) -> None:
        ctrl = self.ctrl
        if self.cfg.clock == "realtime":
            now_wall = time.time()
            for s in (0, 1):
                age = now_wall - self.enc_time[s]
                if self.enc_count[s] == 0 or age > self.stale_limit:
                    raise _StopError(
                        Fault.STALE_FEEDBACK,
                        f"encoder estimate of axis {SIDE[s]} is {age:.3f} s old "
                        f"(limit {self.stale_limit:.3f} s)",
                    )
            age_ns = int((now_wall - min(self.enc_time)) * 1e9)
        else:
            age_ns = 0
        self.enc_used[0], self.enc_used[1] = self.enc_count[0], self.enc_count[1]
        self.used_digest[0], self.used_digest[1] = self.enc_digest[0], self.enc_digest[1]
        t0 = time.perf_counter_ns()
        if self.cycles == self.cfg.inject_stall_at:
            time.sleep(self.cfg.inject_stall_s)
        pos, vel, w = self.enc_pos, self.enc_vel, self.units.wheel
        tau = control_instant(ctrl, reason, w(pos[0]), w(pos[1]), w(vel[0]), w(vel[1]))
        t1 = time.perf_counter_ns()
        if ctrl.fault is not None:
            raise _StopError(Fault.NON_FINITE, f"core fault: {ctrl.fault}")
        tx_wall_ns = time.time_ns()
        self._send_torques(tau[0], tau[1])
        self.sampling.sent(time.monotonic_ns())
        self._last_tx_wall = time.time()
        t2 = time.perf_counter_ns()
        a = abs(tau[0]) if abs(tau[0]) > abs(tau[1]) else abs(tau[1])
        if a > self.max_abs_torque:
            self.max_abs_torque = a
        i = self.cycles
        if i < self.cfg.record_capacity:
            self.rec_core_ns[i] = t1 - t0
            self.rec_send_ns[i] = t2 - t1
            self.rec_age_ns[i] = age_ns
            self.rec_tx_wall_ns[i] = tx_wall_ns
            self.rec_tx_count[i] = self.torques_sent
            self._e2e_open = i
        if self.steps is not None:
            self.steps.record(ctrl, lateness_ns, self.misses)
        self.cycles += 1
        if self.cycles % self.telemetry_every == 0:
            self._send_telemetry(lateness_ns, t1 - t0)
        if self.cycles % self._status_every == 0:
            self.status.update(state="running", cycles=self.cycles, misses=self.misses)

    def _run_lockstep(self) -> None:
        n = self.n_cycles
        while n is None or self.cycles < n:
            waited_from = time.monotonic()
            while not (
                self.enc_count[0] > self.enc_used[0] and self.enc_count[1] > self.enc_used[1]
            ):
                if self._stop_reason is not None:
                    raise _StopError(Fault.INTERRUPTED, self._stop_reason)
                now = time.monotonic()
                if now - waited_from > self.stale_limit:
                    s = 0 if self.enc_count[0] <= self.enc_used[0] else 1
                    raise _StopError(
                        Fault.STALE_FEEDBACK,
                        f"no encoder estimate from axis {SIDE[s]} for {now - waited_from:.3f} s "
                        f"(lockstep limit {self.stale_limit:g} s)",
                    )
                msg = self._recv(min(0.05, self.stale_limit - (now - waited_from)))
                if msg is not None:
                    self.handle(msg)
                self._check_peers(waited_from)
            self._check_peers()
            self._cycle(0)

    def _run_realtime(self) -> None:
        cfg = self.cfg
        n = self.n_cycles
        affinity = set(cfg.cpu_affinity) if cfg.cpu_affinity else None
        loop = FixedRateLoop(
            self.T,
            capacity=cfg.record_capacity,
            spin_margin_s=cfg.spin_margin,
            gc_policy=cfg.gc_policy,
            cpu_affinity=affinity,
            sched_fifo_priority=cfg.sched_fifo_priority,
            warm=self.ctrl.warm,
        )
        self.loop = loop
        last_k = -1
        self._send_torques(0.0, 0.0)  # feed the watchdogs; the loop's set-up may take long
        with loop:
            self._send_torques(0.0, 0.0)  # and again after it, before the first deadline
            while not loop.stopped:
                k, deadline, lateness = loop.wait_next()
                if loop.stopped or self._stop_reason is not None or (n is not None and k >= n):
                    loop.cancel_cycle()  # woken to stop, or a stall skipped past the end
                    break
                skip_to(self.ctrl, k, last_k)  # also deadlines skipped before the first cycle
                last_k = k
                try:
                    self._drain()
                    if cfg.feedback == "rtr":
                        self._sample()
                    else:
                        self._sample_cyclic(deadline)
                    self._check_peers()
                    reason = self.sampling.classify(k, deadline, self.sample_fresh, self.sample_ns)
                    self._cycle(lateness, reason)
                    self._send_instant(k, reason)
                finally:
                    loop.done_cycle()
                    self.misses = loop.misses
                if n is not None and k + 1 >= n:
                    break
        self.misses = loop.misses  # a stall at the very end is counted by cancel_cycle
        if self._stop_reason is not None:
            raise _StopError(Fault.INTERRUPTED, self._stop_reason)

    # ================================================================ safe stop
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

    def run(self) -> Fault:
        """Start up, run the loop, always end in the safe state. Returns the fault."""
        fault, why = Fault.NONE, "done"
        try:
            self.startup()
            if self.cfg.clock == "lockstep":
                self._run_lockstep()
            else:
                self._run_realtime()
            why = f"completed {self.cycles} cycles"
        except _StopError as stop:
            fault, why = stop.fault, stop.why
        except KeyboardInterrupt:
            fault, why = Fault.INTERRUPTED, "interrupted"
        except Exception as exc:  # any internal fault must end in the safe state
            fault, why = Fault.INTERNAL, f"{type(exc).__name__}: {exc}"
        self.t_end_loop = time.monotonic()
        self.safe_stop(fault, why)
        if self._gc_froze:
            gc.unfreeze()
            self._gc_froze = False
        if fault == Fault.NONE:
            self.log(f"dualcan controller: done: {why}; torques 0, axes IDLE; {self._cost_text()}")
        else:
            note = self.safe_state_note()
            self.log(f"dualcan controller: FAULT {fault.label}: {why}{note}; {self._cost_text()}")
        self.status.update(
            force=True, state="fault" if fault else "stopped", fault=fault.label if fault else None,
            reason=why, cycles=self.cycles,
        )  # fmt: skip
        return fault

    # ================================================================ results
    def _cost_text(self) -> str:
        c = self.ctrl.cost_estimate
        return f"cost {c:.1f} over {self.cycles} cycles (the controller's own estimate, odometry)"

    def summary(self) -> dict[str, object]:
        loop = self.loop
        st = loop.stats() if loop is not None else None
        return {
            "fault": self.fault.label if self.fault else None,
            "exit_code": int(self.fault),
            "reason": self.why,
            "clock": self.cfg.clock,
            "mode": self.ctrl.cfg.mode,
            "T": self.T,
            "cycles": self.cycles,
            "misses": self.misses,
            "late_samples": self.late_samples,
            "feedback": self.cfg.feedback if self.cfg.clock == "realtime" else "lockstep",
            "intervals": self.sampling.summary() if self.cfg.clock == "realtime" else None,
            "max_abs_torque": self.max_abs_torque,
            "cost_estimate": self.ctrl.cost_estimate,  # Σ‖e_k‖ on odometry, not the truth
            "torque_limit": self.ctrl.cfg.torque_limit,
            # the same limit as the torque frames carry it (N·m at the motor with a profile)
            "wire_torque_limit": None
            if self.ctrl.cfg.torque_limit is None
            else self.units.motor_torque(self.ctrl.cfg.torque_limit),
            "saturated_steps": list(self.ctrl.saturated),
            "max_abs_law_torque": self.ctrl.max_abs_law,
            "startup_s": (self.t_running - self.t_start) if self.t_running else None,
            "loop_s": (self.t_end_loop - self.t_running) if self.t_running else None,
            # from the bus time of the newest estimate of the axis that fell silent first
            # (what the stale check measures) to zero torques + IDLE sent
            "reaction_s": (self.t_safe_wall - self.feedback_at_stop)
            if self.feedback_at_stop and self.t_safe_wall
            else None,
            "t_safe_wall": self.t_safe_wall or None,  # Unix time: zero torques + IDLE sent
            "feedback_at_stop_wall": self.feedback_at_stop or None,
            "acknowledged": self.acknowledged,
            "estop_sent": self.estop_sent,
            "estop_failed": self.estop_failed,
            "safe_frames_failed": self.safe_frames_failed,
            "rx_total": self.rx_total,
            "rx_by_kind": {framekinds.kind_name(k): int(n) for k, n in enumerate(self.counts) if n},
            "dropped": {r: int(n) for r, n in zip(DROP_REASONS, self.dropped)},
            "consumed": self.consumed,
            "foreign": self.foreign,
            "rx_budget_hits": self.rx_budget_hits,
            "second_sender": self.one_master.summary(),
            "tx_errors": self.tx_errors,
            "core_fault": self.ctrl.fault,
            "preflight": self.preflight,
            "gear_ratio": self.units.ratio,
            "loop": dataclasses.asdict(st) if st is not None else None,
            "config": dataclasses.asdict(self.cfg),
        }

    def timing_arrays(self) -> dict[str, np.ndarray]:
        """Per-cycle records [ns] (realtime): loop records plus core/send/age/e2e.

        Also the torque sends (``tx_wall_ns``: wall time just before the pair was
        sent; ``tx_count``: pairs sent so far, start-up zero included) and every valid
        encoder estimate received (``rx_*``: side, payload as a little-endian u64,
        bus timestamp and read time, wall ns), from which :mod:`hil.timing.e2e` matches
        each torque to the first estimate the emulator computed with it applied.
        """
        n = min(self.cycles, self.cfg.record_capacity)
        out: dict[str, np.ndarray] = {
            "core_ns": self.rec_core_ns[:n].copy(),
            "send_ns": self.rec_send_ns[:n].copy(),
            "feedback_age_ns": self.rec_age_ns[:n].copy(),
            "e2e_ns": self.rec_e2e_ns[:n].copy(),
            "sample_ns": self.rec_sample_ns[:n].copy(),
            "tx_wall_ns": self.rec_tx_wall_ns[:n].copy(),
            "tx_count": self.rec_tx_count[:n].copy(),
            "rx_side": self.rx_side[: self.rx_rows].copy(),
            "rx_data": self.rx_data[: self.rx_rows].copy(),
            "rx_bus_ns": self.rx_bus_ns[: self.rx_rows].copy(),
            "rx_read_ns": self.rx_read_ns[: self.rx_rows].copy(),
            "interval_reason": self.sampling.reasons[: self.sampling.rows].copy(),
        }
        if self.loop is not None:
            r = self.loop.records()
            for name in ("k", "deadline_ns", "wake_ns", "lateness_ns", "compute_ns", "spin_ns",
                         "missed", "skipped", "stall_lateness_ns"):  # fmt: skip
                out[f"loop_{name}"] = getattr(r, name)
            out["wake_lateness_ns"] = r.wake_lateness_ns()
        return out
