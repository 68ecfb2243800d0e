"""Core figures: ``python -m hil.bench [--steps N] [--json]``.

Median and p99 wall time of one controller ``step()`` per mode (steady state, a
realistic input), the share of it spent inside filterpy's ``KalmanFilter.update``,
one sampling interval of physics, and the wall time of one 180-s trial. The
machine is shared: read medians and percentiles, and ratios within one run.
"""

from __future__ import annotations

import argparse
import gc
import json
import time

import numpy as np

from firmware.core.config import MODES, ControllerConfig
from firmware.core.controller import Controller
from hil.trial import run_trial
from plant_emulator.physics.plant import Plant, PlantConfig


def _pct(a: list[int]) -> dict[str, float]:
    x = np.asarray(a, dtype=float) / 1e3
    return {"median_us": float(np.median(x)), "p99_us": float(np.percentile(x, 99))}


def bench_step(mode: str, steps: int) -> dict[str, float]:
    """Per-step wall time [µs] of ``Controller.step`` and of filterpy's update inside it."""
    ctrl = Controller(ControllerConfig(mode=mode))  # type: ignore[arg-type]
    plant = Plant(PlantConfig(robot_seed=1, noise_seed=2))
    kf_ns: list[int] = []
    if ctrl.adaptive:
        kf = ctrl.estimator.kf
        inner = kf.update

        def timed_update(*a, **k):  # type: ignore[no-untyped-def]
            t = time.perf_counter_ns()
            inner(*a, **k)
            kf_ns.append(time.perf_counter_ns() - t)

        kf.update = timed_update
    step_ns: list[int] = []
    gc.collect()
    for k in range(steps + 200):
        enc = plant.encoders()
        t = time.perf_counter_ns()
        tau = ctrl.step(*enc)
        dt = time.perf_counter_ns() - t
        if k >= 200:
            step_ns.append(dt)
        plant.advance(*tau)
    out = _pct(step_ns)
    if kf_ns:
        kf = kf_ns[-steps:]
        out["filterpy_update_median_us"] = float(np.median(kf)) / 1e3
        out["filterpy_share_of_median"] = float(np.median(kf) / np.median(step_ns))
    return out


def bench_physics(n: int) -> dict[str, float]:
    plant = Plant(PlantConfig())
    ns = []
    for _ in range(n):
        t = time.perf_counter_ns()
        plant.advance(0.5, 0.4)
        plant.encoders()
        ns.append(time.perf_counter_ns() - t)
    return _pct(ns)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.bench", description=__doc__)
    ap.add_argument("--steps", type=int, default=3000, help="timed steps per mode")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    report: dict[str, object] = {"step": {m: bench_step(m, args.steps) for m in MODES}}
    report["physics_interval"] = bench_physics(args.steps)
    trial = {}
    for m in ("dual", "tna"):
        walls = [run_trial(m, 0, seconds=180).wall_time for _ in range(3)]  # type: ignore[arg-type]
        trial[m] = {"median_s": float(np.median(walls)), "runs": walls}
    report["trial_180s"] = trial
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"{'controller step':<20}{'median µs':>12}{'p99 µs':>10}{'filterpy µs':>13}{'share':>8}")
    for m, r in report["step"].items():  # type: ignore[attr-defined]
        fp = r.get("filterpy_update_median_us")
        share = r.get("filterpy_share_of_median")
        print(
            f"{m:<20}{r['median_us']:>12.1f}{r['p99_us']:>10.1f}"
            + (f"{fp:>13.1f}{share:>8.0%}" if fp is not None else f"{'-':>13}{'-':>8}")
        )
    ph = report["physics_interval"]
    print(f"{'physics (T=50 ms)':<20}{ph['median_us']:>12.1f}{ph['p99_us']:>10.1f}")  # type: ignore[index]
    for m, r in trial.items():
        print(f"180-s trial {m}: median {r['median_s']:.2f} s over {len(r['runs'])} runs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
