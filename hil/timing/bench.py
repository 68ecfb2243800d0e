"""Core figures: ``python -m hil.timing.bench [--steps N] [--json]``.

Median and p99 wall time of one controller ``step()`` per mode (steady state, a
realistic input), the share of it spent inside filterpy's Kalman update
(``KalmanFilter.update_correlated`` with M = 0: (12) as printed), one sampling
interval of physics, one cycle's CANSimple codec work, and the wall time
of one 180-s trial. With ``--lockstep SECONDS``: lockstep steps/s of whole ``dualcan
run`` s over the relay bus and over python-can-remote, on python-can's in-process
``virtual`` bus (``--buses``, ``--runs``), beside the floor model of
:mod:`hil.timing.floor`: 1 / (core step + physics + relay round trip + codec).
The machine is shared: read medians and percentiles, and ratios within one run.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import time
from typing import Any

import numpy as np

from firmware.core.config import MODES, ControllerConfig
from firmware.core.controller import Controller
from hil.timing.floor import CyclePieces, codec_cycle_us
from hil.trial import run_trial
from plant_emulator.physics.plant import Plant, PlantConfig
from protocol import strictjson

BUSES = ("relay", "remote", "virtual")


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
        inner = kf.update_correlated

        def timed_update(*a, **k):  # type: ignore[no-untyped-def]
            t = time.perf_counter_ns()
            inner(*a, **k)
            kf_ns.append(time.perf_counter_ns() - t)

        kf.update_correlated = timed_update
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


def bench_lockstep_virtual(seconds: float = 60.0, seed: int = 0) -> dict[str, float]:
    """Lockstep control steps per second on python-can's in-process ``virtual`` bus:
    the emulator node in a thread, the firmware node in this one (one GIL)."""
    import threading
    import uuid

    import can

    from firmware.node import FirmwareNode
    from firmware.nodeconfig import NodeConfig
    from hil.scenario import controller_config, get_scenario, plant_config
    from plant_emulator.config import EmulatorNodeConfig
    from plant_emulator.node import EmulatorNode

    ch = f"bench-{uuid.uuid4()}"
    sc = get_scenario("paper", seconds=seconds)
    bus_e = can.Bus(interface="virtual", channel=ch)
    bus_f = can.Bus(interface="virtual", channel=ch)
    emu = EmulatorNode(bus_e, Plant(plant_config(sc, seed)),
                       EmulatorNodeConfig(), log=lambda s: None)  # fmt: skip
    t = threading.Thread(target=emu.run, daemon=True)
    t.start()
    node = FirmwareNode(bus_f, Controller(controller_config(sc, "dual", seed)),
                        NodeConfig(seconds=seconds), log=lambda s: None)  # fmt: skip
    node.run()
    emu.stop()
    t.join(5)
    bus_e.shutdown()
    bus_f.shutdown()
    loop_s = node.t_end_loop - node.t_running
    return {"steps": node.cycles, "loop_s": loop_s, "steps_per_second": node.cycles / loop_s}


def bench_lockstep_run(
    seconds: float = 60.0, seed: int = 0, interface: str | None = None
) -> dict[str, float]:
    """Lockstep steps per second of a whole ``dualcan run`` (three processes) on the
    embedded bus: ``interface=None`` the relay (the default), ``"remote"``
    python-can-remote."""
    import tempfile

    from hil.launcher import RunOptions, run_hil

    with tempfile.TemporaryDirectory() as d:
        code, s = run_hil(RunOptions(seconds=seconds, seed=seed, out=d, progress=False,
                                     interface=interface))  # fmt: skip
    return {"exit": code, "steps": s["cycles"], "wall_s": s["wall_time_s"],
            "steps_per_second": s["steps_per_second"]}  # fmt: skip


def bench_relay_round_trip(seconds: float = 5.0) -> dict[str, float]:
    """One lockstep exchange through the relay between two processes (two frames out,
    two back: ``hil.timing.buslatency`` ping-pong, burst 2), relay in a third process."""
    import dataclasses

    from hil.timing.buslatency import _reap, _spawn, run_pingpong

    server, path = _spawn(["serve", "--relay"])
    try:
        st = run_pingpong(path, seconds, burst=2, label="relay burst=2")
    finally:
        _reap(server)
    return dataclasses.asdict(st)


def lockstep_report(
    seconds: float, pieces: CyclePieces, buses: tuple[str, ...] = BUSES, runs: int = 3
) -> dict[str, Any]:
    """Steps/s over each bus of ``buses`` (``runs`` runs each, alternated, with a relay
    round trip measured between them) beside the floor model of :mod:`hil.timing.floor`:
    ``pieces`` with the median of those round trips as its relay piece."""
    bench = {
        "relay": lambda: bench_lockstep_run(seconds),
        "remote": lambda: bench_lockstep_run(seconds, interface="remote"),
        "virtual": lambda: bench_lockstep_virtual(seconds),
    }
    out_runs: dict[str, list[dict[str, float]]] = {b: [] for b in buses}
    rtt: list[float] = []
    for _ in range(runs):  # alternate, so load drifts hit all alike
        for b in buses:
            out_runs[b].append(bench[b]())
        rtt.append(bench_relay_round_trip()["median_us"])
    out: dict[str, Any] = {
        k: {"median_steps_per_second": float(np.median([r["steps_per_second"] for r in v])),
            "runs": v}
        for k, v in out_runs.items()
    }  # fmt: skip
    floor = dataclasses.replace(pieces, relay_round_trip_us=float(np.median(rtt)))
    out["floor"] = {**dataclasses.asdict(floor), "round_trip_runs_us": rtt,
                    "cycle_us": floor.cycle_us,
                    "steps_per_second": floor.steps_per_second}  # fmt: skip
    if "relay" in out:
        out["relay_share_of_floor"] = floor.share(out["relay"]["median_steps_per_second"])
    return out


def _print_lockstep(lock: dict[str, Any]) -> None:
    for k in BUSES:
        if k in lock:
            r = lock[k]
            sps = [round(x["steps_per_second"]) for x in r["runs"]]
            print(f"lockstep over {k:<8}: median {r['median_steps_per_second']:.0f} steps/s {sps}")
    f = lock["floor"]
    floor = CyclePieces(f["core_us"], f["physics_us"], f["relay_round_trip_us"], f["codec_us"])
    share = lock.get("relay_share_of_floor")
    print(floor.line() + ("" if share is None else f"; the relay loop reaches {share:.0%} of it"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.timing.bench", description=__doc__)
    ap.add_argument("--steps", type=int, default=3000, help="timed steps per mode")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--lockstep", type=float, metavar="SECONDS", default=0.0,
                    help="also measure lockstep steps/s over CAN for a run this long "
                    "and print the floor model beside it")  # fmt: skip
    ap.add_argument("--buses", default=",".join(BUSES),
                    help="with --lockstep: the buses to measure, comma-separated "
                    "(relay, remote, virtual; default all)")  # fmt: skip
    ap.add_argument(
        "--runs", type=int, default=3, help="with --lockstep: alternated runs per bus (default 3)"
    )
    ap.add_argument("--no-trial", action="store_true", help="skip the 180-s in-process trials")
    args = ap.parse_args(argv)
    buses = tuple(b.strip() for b in args.buses.split(",") if b.strip())
    bad = [b for b in buses if b not in BUSES]
    if bad or not buses or args.runs < 1 or args.steps < 1:
        ap.error(f"--buses: choose from {', '.join(BUSES)}; --runs and --steps >= 1")
    report: dict[str, Any] = {"step": {m: bench_step(m, args.steps) for m in MODES}}
    report["physics_interval"] = bench_physics(args.steps)
    report["codec_cycle_us"] = codec_cycle_us(args.steps)
    trial: dict[str, dict[str, Any]] = {}
    for m in () if args.no_trial else ("dual", "tna"):
        walls = [run_trial(m, 0, seconds=180).wall_time for _ in range(3)]
        trial[m] = {"median_s": float(np.median(walls)), "runs": walls}
    report["trial_180s"] = trial
    if args.lockstep:
        pieces = CyclePieces(
            core_us=report["step"]["dual"]["median_us"],
            physics_us=report["physics_interval"]["median_us"],
            relay_round_trip_us=0.0,  # measured between the runs
            codec_us=report["codec_cycle_us"],
        )
        report["lockstep"] = lockstep_report(args.lockstep, pieces, buses, args.runs)
    if args.json:
        print(strictjson.dumps(report))
        return 0
    _print_report(report)
    return 0


def _print_report(report: dict[str, Any]) -> None:
    print(f"{'controller step':<20}{'median µs':>12}{'p99 µs':>10}{'filterpy µs':>13}{'share':>8}")
    for m, r in report["step"].items():
        fp = r.get("filterpy_update_median_us")
        share = r.get("filterpy_share_of_median")
        print(
            f"{m:<20}{r['median_us']:>12.1f}{r['p99_us']:>10.1f}"
            + (f"{fp:>13.1f}{share:>8.0%}" if fp is not None else f"{'-':>13}{'-':>8}")
        )
    ph = report["physics_interval"]
    print(f"{'physics (T=50 ms)':<20}{ph['median_us']:>12.1f}{ph['p99_us']:>10.1f}")
    print(f"{'codec (one cycle)':<20}{report['codec_cycle_us']:>12.1f}")
    for m, r in report["trial_180s"].items():
        print(f"180-s trial {m}: median {r['median_s']:.2f} s over {len(r['runs'])} runs")
    if "lockstep" in report:
        _print_lockstep(report["lockstep"])


if __name__ == "__main__":
    raise SystemExit(main())
