"""The two drives as the node holds them: their watchdogs on wall time, a freeze of
this process, one master per identifier, and the axes' events.

Each axis is :class:`plant_emulator.axis.EmulatedAxis` (pure: its state, errors and
limits, as ODrive's ``Axis``, ``Motor`` and ``Controller`` hold them). What is here
is what needs the node around the pair: the wall clock, the receive queue (commands
that arrived in time are taken before a watchdog trips), the heartbeats that say an
error at once, and the log. Its own room because it changes with how a drive fails,
not with the protocol's frames or the physics.

The torque watchdog runs on wall time in both clocks, as a drive's runs on the drive:
after a freeze of this process longer than the watchdog the axes come back with it
expired, before any queued command is taken or any step integrated (:meth:`DrivePair._wake`).

A mixin of :class:`plant_emulator.node.EmulatorNode` (no layer in the per-step path).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import can

from plant_emulator.axis import EmulatedAxis
from protocol import framekinds, frametable
from protocol.hardware import HardwareProfile, load_profile
from protocol.onemaster import SecondSenderWatch, emulator_own_ids, emulator_request_ids

if TYPE_CHECKING:
    from plant_emulator.config import EmulatorNodeConfig

#: ODrive 0.5's ``ODrive.Can.Error`` DUPLICATE_CAN_IDS: another node uses our ids
CAN_ERROR_DUPLICATE_CAN_IDS = 0x1


class DrivePair:
    """Both emulated axes, as the node watches them (see the module docstring)."""

    if TYPE_CHECKING:  # the node's and the endpoint's
        classifier: framekinds.FrameClassifier
        now: Callable[[], float]
        log: Callable[[str], None]

        def handle(self, msg: can.Message) -> None: ...
        def send_heartbeats(self) -> None: ...
        def _recv(self, timeout: float) -> can.Message | None: ...

    def _init_drives(self, cfg: EmulatorNodeConfig, hardware: HardwareProfile | None) -> None:
        """The axes with their watchdog (the profile's unless configured) and the
        one-master watch on the drives' ids."""
        wd = cfg.watchdog_timeout
        if wd is None:
            wd = (hardware or load_profile()).watchdog_timeout
        self.watchdog_timeout = wd
        self.axes = (EmulatedAxis("0 (right)", wd, hardware),
                     EmulatedAxis("1 (left)", wd, hardware))  # fmt: skip
        own = emulator_own_ids(self.classifier)
        #: one master per identifier: frames with our drives' (or truth) ids, not ours
        self.one_master = SecondSenderWatch(
            own, names=own, request_ids=emulator_request_ids(self.classifier)
        )
        self.can_error = 0  # ODrive's ODrive.Can.Error bits (DUPLICATE_CAN_IDS)
        self._alive = self.now()  # the last instant this process ran (freeze detection)

    @property
    def closed_loop(self) -> bool:
        a0, a1 = self.axes
        return a0.state == a1.state == frametable.CLOSED_LOOP_CONTROL

    def _wake(self, now: float) -> bool:
        """A drive's watchdog runs on the drive. If this process did not run for longer
        than the watchdog (a freeze: SIGSTOP, a stalled VM), the twin froze with it
        and comes back as a drive whose watchdog expired: trip every axis whose last
        feed is older than the watchdog NOW, before any queued command is taken or
        any torque applied. True if a freeze was detected."""
        frozen = now - self._alive > self.watchdog_timeout
        self._alive = now
        if frozen:
            for ax in self.axes:
                if ax.check_watchdog(now):
                    self._drain_events()
                    self.send_heartbeats()
        return frozen

    def _settle(self) -> None:
        """After a freeze: the commands queued behind it, in order (at most 1000: a flood
        cannot hold the loop). Realtime, the first of them has the robot integrated up to
        now under what the axes held (IDLE if their watchdog expired in the freeze), and
        each then takes effect from now: when in the freeze it arrived is not known."""
        for _ in range(1000):
            msg = self._recv(0.0)
            if msg is None:
                return
            self.handle(msg)

    def _check_watchdogs(self, now: float) -> None:
        if self._wake(now):
            self._settle()
            now = self.now()
        wd = self.watchdog_timeout
        a0, a1 = self.axes
        cl = frametable.CLOSED_LOOP_CONTROL
        if not (
            (a0.state == cl and now - a0.last_torque_time > wd)
            or (a1.state == cl and now - a1.last_torque_time > wd)
        ):
            return  # neither axis' watchdog is due (both axes have this node's wd)
        # About to trip: torque commands that arrived in time may still be queued behind
        # a stall of this process (a drive reads its CAN FIFO at once).
        self._settle()
        now = self.now()
        for ax in self.axes:
            if ax.check_watchdog(now):
                self._drain_events()
                self.send_heartbeats()  # report the error promptly

    def _check_one_master(self) -> None:
        """Another node sent with our drives' ids (or our truth ids): both drives stop
        as on an Estop, once, and say so at once in a heartbeat (DESIGN.md, "One
        master per identifier"; a real ODrive 0.5 ignores them: docs/protocol.md)."""
        if not self.one_master.seen or self.can_error & CAN_ERROR_DUPLICATE_CAN_IDS:
            return
        self.can_error |= CAN_ERROR_DUPLICATE_CAN_IDS
        what = self.one_master.describe()
        first = self.one_master.first or {"id": 0}
        for ax in self.axes:
            ax.second_sender(f"id {first['id']:#05x}")
        self._drain_events()
        self.log(f"dualcan emulator: FAULT second-sender: {what}; axes IDLE, torque 0")
        self.send_heartbeats()

    def _drain_events(self) -> None:
        for ax in self.axes:
            if ax.events:
                for e in ax.events:
                    self.log(f"dualcan emulator: {e}")
                ax.events.clear()
