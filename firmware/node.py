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

import gc
import time

from firmware.faults import Fault
from firmware.lifecycle import LifeCycle
from firmware.loops import Loops
from firmware.nodestate import StopError
from firmware.nodesummary import NodeSummary


class FirmwareNode(LifeCycle, Loops, NodeSummary):
    """The controller firmware on one bus. ``run()`` returns the exit :class:`Fault`.

    Its parts are the rooms it is built of, all on one preallocated memory
    (:class:`~firmware.nodestate.NodeState`), so the per-cycle path has no extra
    layer: :class:`~firmware.wire.WireEdge`, :class:`~firmware.preflight.PreFlight`,
    :class:`~firmware.lifecycle.LifeCycle`, :class:`~firmware.loops.Loops`,
    :class:`~firmware.nodesummary.NodeSummary`.
    """

    # ================================================================== control
    def stop(self, reason: str = "interrupted") -> None:
        """Request a clean stop at the next cycle boundary (signal-safe)."""
        self._stop_reason = reason
        if self.loop is not None:
            self.loop.stop()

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
        except StopError as stop:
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
