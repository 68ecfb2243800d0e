"""The sampling rule itself: an estimate is a step's sample only once both axes'
heartbeats report CLOSED_LOOP_CONTROL (always, where no heartbeat was seen)."""

from __future__ import annotations

from hil.samplegate import ClosedLoopGate
from protocol import frametable


def test_without_heartbeats_every_estimate_counts() -> None:
    assert ClosedLoopGate().counts()


def test_one_axis_in_closed_loop_is_not_enough() -> None:
    gate = ClosedLoopGate()
    assert not gate.heartbeat(0, frametable.CLOSED_LOOP_CONTROL)
    assert not gate.counts()
    assert gate.heartbeat(1, frametable.CLOSED_LOOP_CONTROL)
    assert gate.counts()


def test_an_axis_leaving_closed_loop_closes_the_gate() -> None:
    gate = ClosedLoopGate()
    gate.heartbeat(0, frametable.CLOSED_LOOP_CONTROL)
    gate.heartbeat(1, frametable.CLOSED_LOOP_CONTROL)
    assert not gate.heartbeat(1, frametable.IDLE)
    assert not gate.counts()
    assert gate.heartbeats


def test_an_idle_heartbeat_stops_the_always_of_a_filtered_log() -> None:
    gate = ClosedLoopGate()
    gate.heartbeat(0, frametable.IDLE)
    assert not gate.counts()
