"""The capacity model of docs/timing.md: worst-case frames, counted per cycle and per second."""

from __future__ import annotations

import pytest

from hil.timing.wirecapacity import FrameSet, worst_bits
from protocol.canwire import frame_bits


def test_worst_case_frames_bound_every_real_one() -> None:
    assert worst_bits(8) == 135 and worst_bits(8, remote=True) == 55
    assert max(frame_bits(a, bytes(8)) for a in range(0x800)) <= worst_bits(8)
    assert max(frame_bits(a, b"", remote=True, dlc=8) for a in range(0x800)) <= 55


def test_the_load_counts_the_frame_set() -> None:
    """At T = 10 ms, rtr: 2 requests + 2 replies + torque pair + instant per cycle; per
    second 40 telemetry, 20 heartbeats, 200 cyclic estimates, 20 Sim_Pose frames."""
    f = FrameSet()
    per_cycle = 2 * 55 + 2 * 135 + 3 * 135
    per_second = (40 + 20 + 200 + 20) * 135
    assert f.load(0.01, 1_000_000) == pytest.approx((per_cycle * 100 + per_second) / 1e6)
    assert FrameSet(feedback="cyclic").bits_per_cycle() == 3 * 135
    # cyclic feedback: a stream of two windows in whole ms, ODrive's 1 ms at the fastest
    assert FrameSet(feedback="cyclic").stream_ms(0.01) == 5.0
    assert FrameSet(feedback="cyclic").stream_ms(0.001) == 1.0
    assert FrameSet().sample_wire_s(1_000_000) == pytest.approx(380e-6)  # > T/4 at 1 ms
