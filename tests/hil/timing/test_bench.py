"""pytest-benchmark figures (disabled in the default run; enable with
``python -m pytest tests/hil/timing/test_bench.py --benchmark-enable``). In the default run
each benchmark body still executes once, so it cannot rot."""

from __future__ import annotations

import pytest

from firmware.core.config import ControllerConfig
from firmware.core.controller import Controller
from hil.trial import run_trial
from plant_emulator.physics.plant import Plant, PlantConfig


def _warm(mode: str) -> tuple[Controller, list[float]]:
    ctrl = Controller(ControllerConfig(mode=mode))  # type: ignore[arg-type]
    state = [0.0]
    for _ in range(200):
        state[0] += 0.01
        ctrl.step(state[0], state[0], 0.2, 0.2)
    return ctrl, state


@pytest.mark.benchmark(group="core step")
@pytest.mark.parametrize("mode", ["hce", "cautious", "dual", "tna"])
def test_bench_controller_step(benchmark, mode: str) -> None:  # type: ignore[no-untyped-def]
    ctrl, state = _warm(mode)

    def step() -> None:
        state[0] += 0.01
        ctrl.step(state[0], state[0] * 0.99, 0.2, 0.198)

    benchmark(step)
    assert ctrl.fault is None


@pytest.mark.benchmark(group="physics")
def test_bench_plant_interval(benchmark) -> None:  # type: ignore[no-untyped-def]
    """One sampling interval T = 50 ms of physics (10 RK4 steps of 5 ms) + encoders."""
    plant = Plant(PlantConfig())

    def interval() -> None:
        plant.advance(0.5, 0.4)
        plant.encoders()

    benchmark(interval)
    assert plant.is_finite()


@pytest.mark.benchmark(group="trial")
def test_bench_trial_180s_dual(benchmark) -> None:  # type: ignore[no-untyped-def]
    res = benchmark.pedantic(lambda: run_trial("dual", 0, seconds=180), rounds=1, iterations=1)
    assert not res.diverged
