"""The firmware node's results: the run's summary and its timing records.

Its own room because it changes with what the studies read (``--summary`` JSON,
``--timing-out`` arrays; hil/timing, hil/launcher), not with how the node runs; it
only reads the node's memory after the loop.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from firmware.nodestate import DROP_REASONS, NodeState
from protocol import framekinds


class NodeSummary(NodeState):
    """What a run leaves behind: the summary and the per-cycle timing arrays."""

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
            "feedback": self.feedback if self.cfg.clock == "realtime" else "lockstep",
            "intervals": self.sampling.summary() if self.cfg.clock == "realtime" else None,
            # where the realtime grid started, and why (firmware/streamphase.py)
            "phase": dataclasses.asdict(self.phase) if self.phase is not None else None,
            "warm_lead_s": self.warm_lead,  # the shadow's dry step before each deadline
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
