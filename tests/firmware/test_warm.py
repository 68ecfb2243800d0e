"""Warming the caches in the spin before a deadline: read-only, and called as documented."""

from __future__ import annotations

import math

import numpy as np

from firmware.core.config import ControllerConfig
from firmware.core.controller import Controller
from firmware.scheduler import FixedRateLoop


def test_warming_the_core_changes_no_result_bit_for_bit() -> None:
    cold = Controller(ControllerConfig(mode="dual"))
    warm = Controller(ControllerConfig(mode="dual"))
    for k in range(200):
        sample = (0.01 * k, 0.0099 * k, 0.2 + 0.01 * math.sin(k), 0.198)
        warm.warm()
        assert cold.step(*sample) == warm.step(*sample)
        warm.warm()
    assert np.array_equal(cold.estimator.P, warm.estimator.P)
    assert np.array_equal(cold.estimator.w, warm.estimator.w)
    assert cold.innovation == warm.innovation and cold.k == warm.k


def test_warm_is_called_once_per_spin_and_never_without_one() -> None:
    calls = []
    with FixedRateLoop(2e-3, 8, spin_margin_s=1e-3, warm=lambda: calls.append(1)) as loop:
        for _ in range(8):
            loop.wait_next()
            loop.done_cycle()
    # one call per wake that spun (a wake already at its deadline, e.g. on a loaded
    # machine, has no spin and no call)
    assert len(calls) == int((loop.records().spin_ns > 0).sum()) >= 1
    calls.clear()
    with FixedRateLoop(2e-3, 0, spin_margin_s=0.0, warm=lambda: calls.append(1)) as loop:
        for _ in range(5):
            loop.wait_next()
            loop.done_cycle()
    assert calls == []


def test_a_shadows_dry_step_changes_no_result_of_the_real_controller() -> None:
    """The warm-up before each deadline steps a shadow controller on the newest sample;
    the real one's torques, estimate and covariance are those of a node without it."""
    from firmware.loops import Loops
    from firmware.nodestate import WireUnits

    class Node:  # what Loops._warm_up uses of the node
        def __init__(self, shadow: Controller | None) -> None:
            self.ctrl = Controller(ControllerConfig(mode="dual"))
            self.shadow = shadow
            self.units = WireUnits(None)
            self.enc_pos, self.enc_vel = [0.0, 0.0], [0.0, 0.0]

    plain, warmed = Node(None), Node(Controller(ControllerConfig(mode="dual")))
    for k in range(200):
        sample = (0.01 * k, 0.0099 * k, 0.2 + 0.01 * math.sin(k), 0.198)
        for node in (plain, warmed):
            node.enc_pos[:], node.enc_vel[:] = sample[:2], sample[2:]
            Loops._warm_up(node)  # type: ignore[arg-type]
        assert plain.ctrl.step(*sample) == warmed.ctrl.step(*sample)
    assert np.array_equal(plain.ctrl.estimator.P, warmed.ctrl.estimator.P)
    assert np.array_equal(plain.ctrl.estimator.w, warmed.ctrl.estimator.w)
    assert warmed.shadow is not None and warmed.shadow.k == 200  # it did step


def test_the_warm_lead_wakes_the_warm_up_early_and_the_cycle_on_time(monkeypatch) -> None:
    from support import FakeClock

    from firmware import scheduler

    fake = FakeClock(tick_ns=1_000)
    monkeypatch.setattr(scheduler.time, "monotonic_ns", fake.monotonic_ns)
    monkeypatch.setattr(scheduler.time, "sleep", fake.sleep)
    at: list[int] = []
    with FixedRateLoop(10e-3, 4, spin_margin_s=200e-6, gc_policy="off", warm_lead_s=400e-6,
                       warm=lambda: at.append(fake.now)) as loop:  # fmt: skip
        for _ in range(3):
            _, deadline, late = loop.wait_next()
            assert deadline - 600_000 <= at[-1] < deadline - 590_000  # lead + margin early
            assert 0 <= late < 10_000  # the cycle itself starts at its deadline
            loop.done_cycle()
    spins = loop.records().spin_ns
    assert np.all(spins[:3] >= 590_000)  # the lead is spun, and counted as spin


def test_the_warm_lead_is_bounded_and_resolved_per_period() -> None:
    import pytest

    from firmware.nodeconfig import NodeConfig, check_period_timeouts, warm_lead
    from protocol.configtools import ConfigError

    assert warm_lead(NodeConfig(), 0.01) == 400e-6 and warm_lead(NodeConfig(), 0.001) == 0.0
    assert warm_lead(NodeConfig(warm_lead=0.0), 0.05) == 0.0
    with pytest.raises(ConfigError, match="warm_lead"):
        check_period_timeouts(NodeConfig(warm_lead=0.003), 0.01)  # more than T/4
    with pytest.raises(ValueError, match="warm_lead_s"):
        FixedRateLoop(1e-3, 0, warm_lead_s=1e-3)
