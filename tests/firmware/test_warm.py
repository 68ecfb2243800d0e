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
