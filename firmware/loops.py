"""The firmware node's loops: the cycle, lockstep and realtime, and what each checks.

Its own room because it changes with the timing of the design (docs/timing.md,
DESIGN.md "Replayable realtime"): the peer checks of every cycle, the sample (RTR or
the cyclic stream, firmware.sampling), the cycle itself (the hot path: the core's
instant, both torques, records, telemetry), and the two clocks that run it.
"""

from __future__ import annotations

import time

from firmware.faults import Fault
from firmware.nodestate import SIDE, StopError
from firmware.preflight import describe_axis
from firmware.sampling import REGULAR, skip_to
from firmware.scheduler import FixedRateLoop
from firmware.wire import WireEdge
from protocol import frametable


class Loops(WireEdge):
    """The cycle (peers checked, sample taken, core run, torques sent) and the two
    loops that run it: lockstep on the emulator's estimates, realtime on deadlines."""

    def _check_peers(self, waiting_since: float | None = None) -> None:
        self._check_one_master()
        now = time.monotonic()
        hb_time, limit = self.hb_time, self.cfg.heartbeat_timeout
        if (  # the healthy case, run after every frame of a lockstep wait, in one test
            now - hb_time[0] <= limit
            and now - hb_time[1] <= limit
            and self.hb_state[0] == frametable.CLOSED_LOOP_CONTROL == self.hb_state[1]
            and not (self.hb_error[0] or self.hb_error[1])
        ):
            return
        for s in (0, 1):
            if now - self.hb_time[s] > self.cfg.heartbeat_timeout:
                raise StopError(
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
                raise StopError(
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
                    raise StopError(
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
        pos, vel, w = self.enc_pos, self.enc_vel, self.units.wheel
        tau = self.core_instant(ctrl, reason, w(pos[0]), w(pos[1]), w(vel[0]), w(vel[1]))
        t1 = time.perf_counter_ns()
        if ctrl.fault is not None:
            raise StopError(Fault.NON_FINITE, f"core fault: {ctrl.fault}")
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
                    raise StopError(Fault.INTERRUPTED, self._stop_reason)
                now = time.monotonic()
                if now - waited_from > self.stale_limit:
                    s = 0 if self.enc_count[0] <= self.enc_used[0] else 1
                    raise StopError(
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

    def _warm_up(self) -> None:
        """Before a deadline: the shadow's dry step on the newest sample (the step's code,
        numpy's and filterpy's, back in cache), then the real estimator's P read."""
        shadow = self.shadow
        if shadow is not None:
            w, pos, vel = self.units.wheel, self.enc_pos, self.enc_vel
            shadow.step(w(pos[0]), w(pos[1]), w(vel[0]), w(vel[1]), learn=True)
        self.ctrl.warm()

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
            warm=self._warm_up,
            warm_lead_s=self.warm_lead,
            poll=self._poll_one,
            phase_ns=self.phase.phase_ns if self.phase is not None else None,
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
                    if self.feedback == "rtr":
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
            raise StopError(Fault.INTERRUPTED, self._stop_reason)
