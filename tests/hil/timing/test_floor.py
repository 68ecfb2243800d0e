"""The floor model of the lockstep loop (hil/timing/floor.py) and its place in the bench."""

from __future__ import annotations

import math

import pytest

from hil.timing import bench
from hil.timing.floor import CyclePieces, codec_cycle_us


def test_the_floor_is_one_over_the_sum_of_the_sequential_pieces() -> None:
    p = CyclePieces(core_us=200.0, physics_us=30.0, relay_round_trip_us=120.0, codec_us=50.0)
    assert p.cycle_us == 400.0
    assert p.steps_per_second == pytest.approx(2500.0)
    assert p.share(1250.0) == pytest.approx(0.5)
    # each piece counts once: a cheaper core raises the floor by exactly its saving
    q = CyclePieces(core_us=100.0, physics_us=30.0, relay_round_trip_us=120.0, codec_us=50.0)
    assert 1e6 / q.steps_per_second == pytest.approx(300.0)
    assert "2500 steps/s" in p.line() and "400 µs" in p.line()


@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf])
def test_a_piece_that_is_not_a_duration_is_refused(bad: float) -> None:
    with pytest.raises(ValueError, match="core_us"):
        CyclePieces(core_us=bad, physics_us=1.0, relay_round_trip_us=1.0, codec_us=1.0)


def test_the_codec_piece_is_measured() -> None:
    us = codec_cycle_us(50)
    assert math.isfinite(us) and 0.0 < us < 10_000.0


def test_the_bench_prints_the_floor_beside_the_measured_rate(
    capsys: pytest.CaptureFixture[str],
) -> None:
    lock = {
        "relay": {"median_steps_per_second": 1000.0, "runs": [{"steps_per_second": 1000.0}]},
        "floor": {"core_us": 200.0, "physics_us": 30.0, "relay_round_trip_us": 120.0,
                  "codec_us": 50.0},
        "relay_share_of_floor": 0.4,
    }  # fmt: skip
    bench._print_lockstep(lock)
    out = capsys.readouterr().out
    assert "lockstep over relay   : median 1000 steps/s [1000]" in out
    assert "floor model 2500 steps/s" in out and "reaches 40% of it" in out


def test_the_bench_refuses_an_unknown_bus() -> None:
    with pytest.raises(SystemExit) as e:
        bench.main(["--lockstep", "1", "--buses", "relay,can0"])
    assert e.value.code == 2
