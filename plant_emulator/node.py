"""The plant-emulator node: two ODrive-like axes and the robot behind them, on CAN.

The node is its rooms put together: its configuration (:mod:`plant_emulator.config`),
the CANSimple endpoint (:mod:`plant_emulator.endpoint`), the two drives with their
watchdogs and the one-master check (:mod:`plant_emulator.drives`), the physics stepping
and the cyclic frames on the lockstep or realtime clock (:mod:`plant_emulator.stepping`,
whose docstring says what each clock does) and the records of the truth and the
estimates (:mod:`plant_emulator.records`). What is left here is the node's life: it
is built, runs one loop until stopped (exit code, status file) and sums itself up.

The axes speak what an ODrive with the hardware profile's configuration speaks:
motor-shaft units (turns, turns/s, N·m at the motor) through the profile's gearbox
(:mod:`plant_emulator.gearbox`; the physics stays at the wheel), every ``Get_`` request
of ODrive's DBC answered (RTR or DLC 0), ``Set_Limits`` applied.

The torque watchdog runs on wall time in both clocks, as a drive's runs on the drive:
after a freeze of this process longer than the watchdog the axes come back with it
expired, before any queued command is taken or any step integrated
(:meth:`plant_emulator.drives.DrivePair._wake`).
Frames for other nodes are ignored; malformed frames are counted and dropped. The true
pose is published (Sim_Pose frames) for logs and kept, at float64, for the run's cost
(:mod:`plant_emulator.records`).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable

import can
import numpy as np

from plant_emulator.config import EmulatorNodeConfig
from plant_emulator.drives import DrivePair
from plant_emulator.endpoint import CanSimpleEndpoint
from plant_emulator.gearbox import Gearbox
from plant_emulator.physics.plant import Plant
from plant_emulator.records import Records
from plant_emulator.schedule import SchedulerReport, fifo
from plant_emulator.stepping import Stepping
from protocol import framekinds, frametable
from protocol.hardware import HardwareProfile, load_profile
from protocol.status import StatusWriter


class EmulatorNode(Stepping, DrivePair, CanSimpleEndpoint):
    """Run the emulator on ``bus`` until stopped; see the module docstring."""

    def __init__(
        self,
        bus: can.BusABC,
        plant: Plant,
        cfg: EmulatorNodeConfig,
        status: StatusWriter | None = None,
        log: Callable[[str], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        hardware: HardwareProfile | None = None,
    ) -> None:
        self.bus, self.plant, self.cfg = bus, plant, cfg
        self.hardware = hardware  # None: no drive limits (the paper's simulation)
        self.status = status or StatusWriter(None, "emulator")
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.now = clock
        self._init_endpoint(cfg)
        self._init_drives(cfg, hardware)
        #: the gearbox between each axis and its wheel (identity without a profile)
        self.gearbox = Gearbox(hardware)
        #: the battery behind both axes (the packaged profile's without a profile)
        self.supply = hardware or load_profile()
        self._init_stepping(cfg, plant)
        self.records = Records(cfg.truth_capacity, cfg.estimate_capacity, cfg.clock)
        self._stop = False
        self.exit_reason = "running"
        #: the twin's scheduling while it ran (realtime: plant_emulator.schedule)
        self.scheduler: SchedulerReport | None = None
        self.clean_idle = False  # idle exit after a controller left the axes IDLE, no error

    # ------------------------------------------------------------------ control
    def stop(self, reason: str = "stopped") -> None:
        """Ask the node to stop (safe from a signal handler)."""
        self.exit_reason = reason
        self._stop = True

    def run(self) -> int:
        """Run until stopped; returns the exit code (0 on a requested stop)."""
        try:
            if self.cfg.clock == "lockstep":
                self._run_lockstep()
            else:
                with fifo(self.cfg.sched_fifo_priority) as sch:
                    self.scheduler = sch
                    if sch.error is not None:
                        self.log(f"dualcan emulator: SCHED_FIFO not applied: {sch.error}")
                    self._run_realtime()
        finally:
            self._drain_events()
            self.status.update(force=True, state="stopped", reason=self.exit_reason)
        if self.exit_reason.startswith("bus error"):
            self._bus_lost()
            return 1
        if self.can_error:
            return 1  # another master drove our ids: never a clean end
        if self.exit_reason.startswith("no frame"):
            return 0 if self.clean_idle else 1
        return 0

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=max(0.0, timeout))
        except (can.CanError, OSError, ValueError) as exc:
            self.stop(f"bus error: {exc}")
            return None

    def _idle(self, now: float) -> bool:
        ie = self.cfg.idle_exit
        if ie is not None and now - self._last_rx > ie:
            # A clean end: the controller ran the axes and left them IDLE without error.
            self.clean_idle = self.armed and all(
                ax.state == frametable.IDLE and not ax.error for ax in self.axes
            )
            self.stop(f"no frame received for {ie:.1f} s")
            return True
        return False

    def _update_status(self) -> None:
        if not self.status.due():
            return  # no file, or written less than its period ago: nothing to build
        fault = next((f"axis-error-{ax.error:#x}" for ax in self.axes if ax.error), None)
        if self.can_error:
            fault = "second-sender"
        self.status.update(
            state="armed" if self.armed else "waiting",
            clock=self.cfg.clock,
            sim_time=self.sim_step * self.plant.cfg.T,
            axis_states=[ax.state for ax in self.axes],
            axis_errors=[ax.error for ax in self.axes],
            fault=fault,
        )

    # ------------------------------------------------------------------ results
    def summary(self) -> dict[str, object]:
        return {
            "exit_reason": self.exit_reason,
            "fault": "second-sender" if self.can_error else None,
            "can_error": self.can_error,
            "second_sender": self.one_master.summary(),
            "clock": self.cfg.clock,
            "scheduler": None if self.scheduler is None else self.scheduler.as_dict(),
            "sim_steps": self.sim_step,
            "published": self.published,
            "rx_total": self.rx_total,
            "rx_by_kind": {
                **{framekinds.kind_name(k): int(n) for k, n in enumerate(self.counts) if n},
                **{f"{name} (not emulated)": n for name, n in self.not_emulated.items()},
            },
            "dropped": {"bad-length": int(self.dropped[0]), "unknown-id": int(self.dropped[1])},
            "consumed": self.consumed,
            "foreign": self.foreign,
            "not_emulated": dict(self.not_emulated),
            "answered": dict(self.answered),
            "limits": [
                {"vel_limit": ax.vel_limit, "current_lim": ax.current_lim} for ax in self.axes
            ],
            "refused_limits": [ax.refused_limits for ax in self.axes],
            "motor_errors": [ax.motor_error for ax in self.axes],
            "gear_ratio": self.gearbox.ratio,
            "tx_errors": self.tx_errors,
            "axis_errors": [ax.error for ax in self.axes],
            "axis_states": [ax.state for ax in self.axes],
            "torque_commands": [ax.torque_commands for ax in self.axes],
            "controller_errors": [ax.controller_error for ax in self.axes],
            "drive_limits": dataclasses.asdict(self.hardware) if self.hardware else None,
            "watchdog_timeout": self.watchdog_timeout,
            "clamped_commands": [ax.clamped_commands for ax in self.axes],
            "vel_limited_steps": [ax.vel_limited_steps for ax in self.axes],
            "rtr_replies": self.rtr_replies,
            "rtr_ignored": self.rtr_ignored,
            "skipped_ticks": self.skipped_ticks,
            "cyclic": {
                "heartbeat_rate_ms": self.cfg.heartbeat_rate_ms,
                "encoder_rate_ms": self.cfg.encoder_rate_ms,
                "heartbeats_on_schedule": self.hb_wall.sent + self.hb_sim.sent,
                "estimate_pairs_on_schedule": self.cyclic_estimates,
            },
            "watchdog_trips": [ax.watchdog_trip_time for ax in self.axes],
            "config": dataclasses.asdict(self.cfg),
        }

    def estimate_arrays(self) -> dict[str, np.ndarray]:
        """Per-estimate send records (:meth:`Records.estimate_arrays`)."""
        return self.records.estimate_arrays()

    def truth_arrays(self) -> dict[str, np.ndarray]:
        """Recorded truth (:meth:`Records.truth_arrays`)."""
        return self.records.truth_arrays()
