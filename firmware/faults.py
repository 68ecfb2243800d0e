"""Fault classes of the firmware: status-frame bits and process exit codes.

Every fault path of the firmware ends in the same safe state (both torques zero,
axes requested IDLE, Estop if they do not acknowledge) and reports exactly one
:class:`Fault`. Its value is the process exit code; ``1 << (value - 1)`` is its bit
in the ``Fault_Bits`` signal of the controller-status frame.

Exit codes 0 (success), 1 (run failed, see the message) and 2 (user error: bad
arguments or configuration) are shared by every ``dualcan`` subcommand; only the
firmware node (``dualcan controller``) exits with its fault class 3-11. The commands
that orchestrate a run (``run``, ``jitter``) exit 1 and name the class.
"""

from __future__ import annotations

import enum


class Fault(enum.IntEnum):
    """Why the firmware stopped. The value is the exit code."""

    NONE = 0
    RUN_FAILED = 1
    USAGE = 2
    STALE_FEEDBACK = 3  #: encoder estimates older than the stale limit
    PEER_LOST = 4  #: an axis' heartbeat stopped (drive dead or bus gone)
    NON_FINITE = 5  #: the core produced a non-finite torque or estimate
    STARTUP = 6  #: start-up handshake did not complete in time
    AXIS_ERROR = 7  #: an axis reported an error or left CLOSED_LOOP_CONTROL
    INTERNAL = 8  #: an unexpected exception inside the loop
    BUS_ERROR = 9  #: the CAN interface failed (send or receive raised)
    INTERRUPTED = 10  #: SIGINT/SIGTERM: a clean, requested stop
    #: a frame with one of the firmware's transmit ids that it did not send: another
    #: master is on the bus (protocol/onemaster.py); the safe stop ends with Estop
    SECOND_SENDER = 11

    @property
    def bit(self) -> int:
        """Bit of this fault in the status frame's ``Fault_Bits`` (0 for NONE)."""
        return 0 if self.value == 0 else 1 << (self.value - 1)

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", "-")
