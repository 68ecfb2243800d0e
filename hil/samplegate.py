"""When a drive's encoder estimate is a step's sample: the one rule the firmware keeps,
read here from the frames of a log or a live bus.

Its own room because two readers of recorded frames hold it and neither may import the
other: the recording's frame placer (:class:`hil.recording.stream.FramePlacer`) and
replay's start of the exchange (:func:`hil.replay.log.confirmed_at`). ODrive's drives
stream Get_Encoder_Estimates at ``encoder_rate_ms`` in every axis state, IDLE too; the
firmware takes an estimate as the step's sample only once both axes' heartbeats have
reported CLOSED_LOOP_CONTROL. A log filtered to the exchange holds no heartbeats: then
every estimate counts, as it did when it was recorded.
"""

from __future__ import annotations


class ClosedLoopGate:
    """Both axes' last reported state (0 right, 1 left), from their heartbeats."""

    __slots__ = ("_closed_loop", "closed", "heartbeats")

    def __init__(self) -> None:
        from protocol import frametable

        self._closed_loop = frametable.CLOSED_LOOP_CONTROL
        self.closed = [False, False]
        #: a heartbeat has been seen (else the log was filtered to the exchange)
        self.heartbeats = False

    def heartbeat(self, side: int, axis_state: int) -> bool:
        """One axis' heartbeat reported ``axis_state``: are both now in closed loop?"""
        self.heartbeats = True
        self.closed[side] = axis_state == self._closed_loop
        return self.closed[0] and self.closed[1]

    def counts(self) -> bool:
        """Does an estimate now count as a step's sample?"""
        return not self.heartbeats or (self.closed[0] and self.closed[1])
