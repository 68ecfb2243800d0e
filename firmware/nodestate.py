"""The firmware node's memory: everything it allocates, once, at construction.

Its own room because the rooms of the node (the wire edge, pre-flight, the life cycle,
the loops, the summary) all work on the same preallocated frames, arrays and state,
as ODrive's ``Axis`` members are the one state its motor, encoder and controller
parts share; nothing in it runs per cycle.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

import can
import numpy as np

from firmware.faults import Fault
from firmware.nodeconfig import (
    NodeConfig,
    check_period_timeouts,
    feedback_source,
    warm_lead,
)
from firmware.sampling import CyclicFeedback, SamplingPolicy, control_instant
from firmware.scheduler import FixedRateLoop
from firmware.steplog import StepLog
from firmware.streamphase import PhaseDecision, StreamWatch
from protocol import framekinds, frametable
from protocol.configtools import (
    MAX_RECORD_ROWS,
)
from protocol.hardware import (
    HardwareProfile,
    WireUnits,
)
from protocol.onemaster import SecondSenderWatch, firmware_own_ids
from protocol.status import StatusWriter

if TYPE_CHECKING:  # the node is given a built controller; NodeConfig alone needs no filterpy
    from firmware.core.controller import Controller


SIDE = ("0 (right)", "1 (left)")
#: Reasons a frame is dropped (index into ``FirmwareNode.dropped``).
DROP_REASONS = ("bad-length", "unknown-id", "non-finite", "out-of-range")
BAD_LENGTH, UNKNOWN_ID, NON_FINITE, OUT_OF_RANGE = range(4)
#: what pre-flight requests of each axis (RTR), in this order
PREFLIGHT_GETS = (frametable.CMD_GET_MOTOR_ERROR, frametable.CMD_GET_ENCODER_ERROR,
                  frametable.CMD_GET_BUS_VOLTAGE_CURRENT,
                  frametable.CMD_GET_ENCODER_ESTIMATES)  # fmt: skip
#: the core's instant: (controller, reason, wheel pos right, left, vel right, left)
CoreInstant = Callable[["Controller", int, float, float, float, float], tuple[float, float]]


class StopError(Exception):
    """Internal: leave the loop with a fault (or a clean end)."""

    def __init__(self, fault: Fault, why: str) -> None:
        super().__init__(why)
        self.fault, self.why = fault, why


def _msg(arb_id: int, dlc: int = 8) -> can.Message:
    return can.Message(arbitration_id=arb_id, is_extended_id=False, data=bytearray(dlc))


class NodeState:
    """The node's memory, allocated once at construction: configuration, frames,
    what it knows of its peers, records, state. Every room of the node works on it."""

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
        self.n_cycles = None if cfg.seconds is None else round(cfg.seconds / self.T)
        self.telemetry_every = cfg.telemetry_every or max(1, round(0.1 / self.T))
        self._status_every = max(1, round(0.5 / self.T))  # status file at ~2 Hz, any T
        rt_stale_limit = check_period_timeouts(cfg, self.T)
        #: realtime: the shadow controller whose dry step warms the caches before each
        #: deadline (the same code on arrays of its own; its results are never used)
        self.warm_lead = warm_lead(cfg, self.T) if cfg.clock == "realtime" else 0.0
        self.shadow = type(controller)(controller.cfg) if self.warm_lead > 0 else None
        if cfg.clock == "realtime":
            self.stale_limit = rt_stale_limit
        else:
            self.stale_limit = cfg.lockstep_timeout
        #: the core's instant (firmware.sampling.control_instant): the one seam a test
        #: harness may wrap from outside (``dualcan controller --inject-stall``)
        self.core_instant: CoreInstant = control_instant
        self._alloc_frames()
        self._alloc_receive_state()
        self._alloc_records()
        self._init_state()

    def _alloc_frames(self) -> None:
        """Every frame the node sends, allocated once; the sample window's state."""
        cfg, ids = self.cfg, self.cls.ids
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
            for cmd in PREFLIGHT_GETS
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
        self.stream = StreamWatch()  # the drives' broadcasts, for the deadlines' phase
        #: the feedback source asked for (``feedback``, or its default at this T)
        self.asked_feedback = feedback_source(cfg, self.T)
        #: the realtime loop's feedback source: the one asked for, ``auto`` resolved
        self.feedback: str = "rtr" if self.asked_feedback == "auto" else self.asked_feedback
        self.phase: PhaseDecision | None = None  # realtime: where the grid started, why
        self.sample_ns = 0  # monotonic: when they had (or the window closed)
        self.m_status = _msg(frametable.ID_CONTROLLER_STATUS)
        self.m_track = _msg(frametable.ID_TRACKING_ERROR)
        self.m_health = _msg(frametable.ID_ESTIMATOR_HEALTH)
        self.m_timing = _msg(frametable.ID_CONTROLLER_TIMING)
        self.m_instant = _msg(frametable.ID_CONTROLLER_INSTANT)

    def _alloc_receive_state(self) -> None:
        """What the node knows of its peers, and the receive counters."""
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

    def _alloc_records(self) -> None:
        """Per-cycle timing records (jitter) and per-estimate receive records."""
        cfg = self.cfg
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
        self.rx_capacity = m  #: rows of the receive records (the hot path's bound)
        self.torques_sent = 0  # Set_Input_Torque pairs sent (start-up zero included)
        self._last_tx_wall = 0.0  # wall time of the last torque send
        self._e2e_open = -1  # record index waiting for its first reflected estimate

    def _init_state(self) -> None:
        """The node's state machine and what the run and its safe stop found."""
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
