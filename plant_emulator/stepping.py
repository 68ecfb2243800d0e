"""The physics stepping on the two clocks, and the cyclic frames that follow them.

Two clocks (DESIGN.md):

Cyclic messages, as an ODrive 0.5.x sends them (:mod:`plant_emulator.cyclic`):
Heartbeat every ``heartbeat_rate_ms`` and Get_Encoder_Estimates every
``encoder_rate_ms`` (defaults 100 and 10, 0 = off), in every axis state, from the
moment the node starts.

* **lockstep**: once both axes are in CLOSED_LOOP_CONTROL the node publishes the
  encoder estimates of step 0; from then on it advances the robot by exactly T of
  simulated time when it has received a torque command for *both* axes since its
  last publication, then publishes both estimates of the next step: that pair is
  the step's sample, and the cyclic encoder stream while the robot steps (the
  instants inside an interval are never observed). Heartbeats follow simulated
  time while stepping; whenever the robot does not step (before closed loop, after
  it; heartbeats also whenever none went out for a heartbeat period of wall time)
  the cyclic frames follow wall time, reporting the robot as it stands (docs/architecture.md,
  "Departures"). Same seed ⇒ the same frames while stepping, on any transport.
* **realtime**: from the moment both axes are in closed loop the robot is integrated
  in wall time, one internal step h per tick on an absolute monotonic grid (ticks
  missed in a stall are caught up: the robot keeps moving while we were not
  looking), and causally inside a step: before a command is taken and before any
  reading the robot is integrated up to that instant (part of the step h), so a
  torque is held by zero-order hold from its arrival and every estimate, cyclic or
  an answer to a remote (RTR) request for Get_Encoder_Estimates, reports the robot
  at its instant, as an ODrive's 8-kHz control loop does (the firmware's ``rtr``
  feedback source samples this way at each deadline; its ``cyclic`` source uses the
  newest cyclic estimate). The cyclic frames follow wall time in every state. The
  true pose is recorded at each step's tick.

Each interval T is internal steps h: the drives limit and check every step, the
gearbox turns their torques into the wheels' (:meth:`Stepping._substeps`), and a
divergence guard stops a numerically exploding robot. Its own room because it
changes with the clocks and the integration, not with the frames' contents
(:mod:`plant_emulator.endpoint`) or a drive's faults (:mod:`plant_emulator.drives`).

A mixin of :class:`plant_emulator.node.EmulatorNode`: the loops call the node's
own methods, without a layer in between.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import can

from plant_emulator.cyclic import Periodic

if TYPE_CHECKING:
    from plant_emulator.axis import EmulatedAxis
    from plant_emulator.config import EmulatorNodeConfig
    from plant_emulator.gearbox import Gearbox
    from plant_emulator.physics.plant import Plant
    from plant_emulator.records import Records
    from protocol.hardware import HardwareProfile

TWO_PI = 2.0 * math.pi
#: [s] realtime: a part of a step h shorter than this is left for the next reading
PIECE_MIN = 1e-6


class Stepping:
    """The robot and the cyclic frames on the lockstep or the realtime clock."""

    if TYPE_CHECKING:  # the node's, the drives' and the endpoint's
        plant: Plant
        cfg: EmulatorNodeConfig
        hardware: HardwareProfile | None
        axes: tuple[EmulatedAxis, EmulatedAxis]
        gearbox: Gearbox
        records: Records
        watchdog_timeout: float
        now: Callable[[], float]
        log: Callable[[str], None]
        _stop: bool

        @property
        def closed_loop(self) -> bool: ...
        def stop(self, reason: str = "stopped") -> None: ...
        def handle(self, msg: can.Message) -> None: ...
        def send_heartbeats(self) -> None: ...
        def _recv(self, timeout: float) -> can.Message | None: ...
        def _idle(self, now: float) -> bool: ...
        def _update_status(self) -> None: ...
        def _wake(self, now: float) -> bool: ...
        def _settle(self) -> None: ...
        def _drain_events(self) -> None: ...
        def _check_watchdogs(self, now: float) -> None: ...
        def _check_one_master(self) -> None: ...
        def _publish_estimates(self) -> None: ...
        def _publish_truth_frames(self) -> None: ...

    def _init_stepping(self, cfg: EmulatorNodeConfig, plant: Plant) -> None:
        """The step counters, the realtime grid and the cyclic schedules."""
        self.fresh = [False, False]  # lockstep: torque received since last publication
        self.armed = False
        self.sim_step = 0  # whole intervals T simulated since arming
        self.published = 0
        #: the cyclic messages: on the wall clock, and (heartbeats) on the simulated clock
        self.hb_wall = Periodic(cfg.heartbeat_rate_ms)
        self.enc_wall = Periodic(cfg.encoder_rate_ms)
        self.hb_sim = Periodic(cfg.heartbeat_rate_ms)
        self.cyclic_estimates = 0  # estimate pairs sent by the wall-clock schedule
        self.skipped_ticks = 0
        self._h = plant.cfg.h
        self._n_per_T = round(plant.cfg.T / plant.cfg.h)
        self._max_catchup = max(1, round(1.0 / plant.cfg.h))
        self._t0 = 0.0
        self._tick = 0
        enc_period = cfg.encoder_rate_ms / 1000.0 or plant.cfg.T
        self._truth_every = max(1, round(cfg.truth_period / enc_period))
        self._integrated = [0, 0]  # torque commands per axis integrated into the state

    @property
    def stepping(self) -> bool:
        """Lockstep: the robot steps (armed, both axes in closed loop)."""
        return self.armed and self.closed_loop

    def _sim_done(self) -> bool:
        m = self.cfg.max_sim_seconds
        return m is not None and self.sim_step * self.plant.cfg.T >= m - 1e-12

    def _lockstep_wall_frames(self, now: float) -> float:
        """Lockstep: the heartbeats that follow wall time (the simulated ones defer them
        while stepping); returns the seconds until the next one falls due. The encoder
        stream is on the simulated clock alone: one pair per step, and none while the
        robot does not step (simulated time stands still; docs/protocol.md says why)."""
        if self.hb_wall.due(now):
            self.send_heartbeats()
        return self.hb_wall.wait(now, 1.0)

    def _lockstep_heartbeats(self, now: float) -> None:
        """Lockstep, at each step instant: the heartbeats due on the simulated clock
        (ODrive's schedule serviced at the instants k·T). Each one sent puts the wall
        clock's off by a period: wall-time heartbeats fill in only while simulated ones
        are more than a period of wall time apart (a slow peer, or a lockstep slower
        than real time: at T = 1 ms, 100 steps between heartbeats), because the
        firmware watches heartbeats on its wall clock."""
        if self.hb_sim.due(self.sim_step * self.plant.cfg.T):
            self.send_heartbeats()
            self.hb_wall.defer(now)

    def publish(self) -> None:
        """Lockstep: estimates of both axes for the current step, truth, and the record."""
        self._publish_estimates()
        if self.cfg.publish_truth and (self.published - 1) % self._truth_every == 0:
            self._publish_truth_frames()
        self.records.truth_row(self.sim_step, self.plant, self.sim_step * self.plant.cfg.T)
        self.fresh[0] = self.fresh[1] = False

    def _run_lockstep(self) -> None:
        now = self.now()
        T = self.plant.cfg.T
        while not self._stop:
            wait = self._lockstep_wall_frames(now)
            msg = self._recv(min(wait, self.watchdog_timeout / 4))
            if msg is not None:
                self.handle(msg)
            now = self.now()
            self._check_watchdogs(now)
            self._check_one_master()
            if not self.armed and self.closed_loop:
                self.armed = True
                self.log("dualcan emulator: both axes in closed loop: lockstep starts")
                self._lockstep_heartbeats(now)
                self.publish()
            elif self.fresh[0] and self.fresh[1] and self.stepping:
                self._advance_T()
                self._integrated[0] = self.axes[0].torque_commands
                self._integrated[1] = self.axes[1].torque_commands
                self.sim_step += 1
                self._lockstep_heartbeats(now)
                if self._sim_done():
                    self.stop(f"simulated {self.sim_step * T:.3f} s")
                    break
                self.publish()
            if msg is None:
                self._idle(now)
            self._update_status()

    def _advance_T(self) -> None:
        """Lockstep: one interval T, internal step by internal step (the drives limit
        and check every step); without a profile in one call (the same arithmetic)."""
        if self.hardware is None:
            tr, tl = self.axes[0].applied_torque(), self.axes[1].applied_torque()
            self.records.torque(tr, tl)
            self.plant.advance(tr, tl)
            self._guard_overspeed()
            return
        self._substeps(self._n_per_T, True)

    def _substeps(
        self, n: int, record: bool, piece: float | None = None, completes: bool = True
    ) -> None:
        """``n`` internal steps h: at each the drives apply their torques at the motors'
        rates and the gearbox turns them into the wheels' (hil.trial does the same
        arithmetic); ``record``: the first step's torques go into the truth. A lockstep
        interval is ten in one call, what every step reads looked up once. ``piece``
        (realtime, ``n`` = 1): only that long [s] of the current step, up to an event
        inside it, or (``completes``) the step's rest; the velocity limiter's count is of
        internal steps, taken at their last piece."""
        plant, records = self.plant, self.records
        wheel, rate = self.gearbox.wheel_torque, self.gearbox.motor_rate
        a0, a1 = self.axes
        for i in range(n):
            s = plant.state
            tr = wheel(a0.applied_torque_counted(rate(s[5]), completes))
            tl = wheel(a1.applied_torque_counted(rate(s[6]), completes))
            if record and i == 0:
                records.torque(tr, tl)
            if piece is not None:
                plant.advance_piece(tr, tl, piece, completes)
            else:
                plant.advance(tr, tl, n_steps=1)
            s = plant.state
            if a0.check_overspeed(rate(s[5])) | a1.check_overspeed(rate(s[6])):
                self._drain_events()
                self.send_heartbeats()  # report the error promptly, as the drive would
            self._guard_overspeed()

    def _guard_overspeed(self) -> None:
        """Divergence guard: a numerically exploding robot trips both drives, stopped."""
        nr, nl = self.plant.nu
        lim = self.cfg.overspeed
        if not (abs(nr) <= lim and abs(nl) <= lim):  # also catches NaN
            for ax in self.axes:
                ax.overspeed(max(abs(nr), abs(nl)) / TWO_PI)
            self.plant.stop_wheels()
            self._drain_events()

    def _catch_up(self, now: float) -> None:
        """Realtime: the robot integrated up to ``now``, causally: every internal step h
        whose tick time has passed, then the part of the current one up to ``now``. So a
        torque command is held from its arrival (the node integrates up to it before it
        takes the command) and a reading is of the state at its instant, as on a drive
        whose control loop (8 kHz on an ODrive) is far shorter than h.

        Ticks missed in a stall are integrated in a burst (the robot kept moving),
        at most one second of them (a longer stall skips the rest, counted).
        """
        self._wake(now)  # a freeze trips the watchdogs before a step is integrated
        plant, h = self.plant, self._h
        due = int((now - self._t0) / h) - self._tick
        if due > self._max_catchup:
            self.skipped_ticks += due - self._max_catchup
            self._tick += due - self._max_catchup
            due = self._max_catchup
        for _ in range(max(due, 0)):
            self._piece(h - plant.part, True)
            self._tick += 1
            if self._tick % self._n_per_T == 0:
                self.sim_step += 1
        rest = now - (self._t0 + self._tick * h) - plant.part
        if rest >= PIECE_MIN:
            self._piece(rest, False)
        elif due <= 0:
            return  # nothing integrated: the state holds no command it did not hold
        self._integrated[0] = self.axes[0].torque_commands
        self._integrated[1] = self.axes[1].torque_commands

    def _piece(self, dt: float, completes: bool) -> None:
        """``dt`` [s] of the current step h (``completes``: its rest). The step's truth row
        (the pose at its tick, the instant it represents: a stall's burst is late, its
        states are not) is written when its first piece begins."""
        first = self.plant.part == 0.0
        if first:
            self.records.truth_row(self.sim_step, self.plant, self._t0 + self._tick * self._h)
        self._substeps(1, first, max(dt, 0.0), completes)

    def _realtime_cyclic(self, now: float) -> float:
        """Realtime: the cyclic frames due at ``now`` (every state, from the start);
        returns the seconds until the next one falls due (at most 50 ms)."""
        if self.hb_wall.due(now):
            self.send_heartbeats()
        if self.enc_wall.due(now):
            if self.armed:
                self._catch_up(now)
            self._publish_estimates()
            self.cyclic_estimates += 1
        return self.enc_wall.wait(now, self.hb_wall.wait(now, 0.05))

    def _listen_until(self, wake: float) -> None:
        """Realtime: handle frames until ``wake``. From ``broadcast_spin`` before an
        estimate broadcast the wait is busy (frames handled as they come, physics ticks
        met on time), so the broadcast leaves on its instant: a sleep on a shared
        machine overshoots by 0.1–1 ms, which a drive's timer does not."""
        nxt = self.enc_wall.next
        spin_from = wake
        if self.cfg.broadcast_spin > 0.0 and nxt is not None:
            spin_from = min(wake, nxt - self.cfg.broadcast_spin)
        msg = self._recv(spin_from - self.now())
        while msg is not None:
            self.handle(msg)
            msg = self._recv(0.0) if self.now() < spin_from else None
        if spin_from < wake and self.now() >= spin_from:  # the broadcast's own spin
            while self.now() < wake:
                msg = self._recv(0.0)
                if msg is not None:
                    self.handle(msg)

    def _run_realtime(self) -> None:
        cfg = self.cfg
        next_truth = self.now()
        while not self._stop:
            now = self.now()
            if self._wake(now):  # a freeze: watchdogs and queued commands first
                self._settle()
            if self.armed:
                self._catch_up(now)
            wake = now + self._realtime_cyclic(now)
            if self.armed:
                if cfg.publish_truth and now >= next_truth:
                    self._publish_truth_frames()
                    next_truth = max(next_truth + cfg.truth_period, now)
                if self._sim_done():
                    self.stop(f"simulated {self.sim_step * self.plant.cfg.T:.3f} s")
                    break
                wake = min(wake, self._t0 + (self._tick + 1) * self._h)
            self._listen_until(wake)
            now = self.now()
            self._check_watchdogs(now)
            self._check_one_master()
            if not self.armed and self.closed_loop:
                self.armed = True
                self._t0, self._tick = now, 0
                next_truth = now
                self.log("dualcan emulator: both axes in closed loop: realtime starts")
            self._idle(now)
            self._update_status()
