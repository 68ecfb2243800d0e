"""``dualcan sim``: one trial in one process (no CAN), the paper's cost and a summary."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from hil.cliargs import (
    SCENARIO_CONTROLLER_CONFIG_HELP,
    add_config_argument,
    add_force_argument,
    add_hardware_argument,
    add_mode_argument,
    add_out_argument,
    add_scenario_argument,
    add_seconds_argument,
    add_seed_argument,
)
from protocol import strictjson

if TYPE_CHECKING:
    from hil.trial import TrialResult


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_mode_argument(p)
    add_seconds_argument(p, "duration [s] (default: the scenario's, 180)")
    add_seed_argument(p, "trial seed: robot, noise and initial weights")
    add_scenario_argument(p)
    add_config_argument(p, SCENARIO_CONTROLLER_CONFIG_HELP)
    add_hardware_argument(p, drive_facing=False)
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    add_out_argument(p, "save summary.json, series.npz and path.png here (default: nothing saved)")
    add_force_argument(p)


def run(args: argparse.Namespace) -> int:
    from hil.nodeargs import drive_limits_line, hardware_profile
    from hil.runconfig import load_run_config
    from hil.trial import run_trial

    sc, overrides = load_run_config(args.config, args.scenario, args.seconds)
    if args.out:  # checked (free, writable) before the trial runs
        from hil.outdir import prepare_out

        prepare_out(args.out, None, force=args.force)
    hw = hardware_profile(args, drive_facing=False)
    res = run_trial(
        args.mode,
        args.seed,
        scenario=sc,
        record=bool(args.out),
        controller_overrides=overrides,
        hardware=hw,
    )
    summary = res.summary()
    if args.out:
        from hil.simoutputs import write_sim_outputs

        summary = write_sim_outputs(Path(args.out), res, sc)
    if args.json:
        print(strictjson.dumps(summary, indent=None))
    else:
        print(drive_limits_line(hw))
        print(_result_line(res, sc.name, summary["seconds"]))
        if args.out:
            rec = summary["recording"]
            print(f"wrote {args.out}/summary.json, series.npz, path.png"
                  + (", run.mcap" if rec["written"] else ""))  # fmt: skip
            if not rec["written"]:
                print(f"run.mcap not written: {rec['reason']}")
    sys.stdout.flush()
    return 1 if res.fault else 0


def _result_line(res: TrialResult, scenario: str, seconds: float) -> str:
    """``dual seed 0 on paper, 20 s: cost ...``, with saturation, divergence, fault."""
    sat = res.saturated_steps
    return (
        f"{res.mode} seed {res.seed} on {scenario}, {seconds:g} s: "
        f"cost {res.cost:.2f}  final error {res.final_error:.4f}  "
        f"max |tau| {res.max_torque:.2f} N·m  wall {res.wall_time:.2f} s"
        + (
            f"  saturated {sat[0]}/{sat[1]} steps at ±{res.torque_limit:g} N·m"
            f" (law peak {res.max_abs_law_torque:.2f})"
            if res.torque_limit is not None
            else ""
        )
        + (f"  DIVERGED at step {res.diverged_at}" if res.diverged else "")
        + (f"  FAULT: {res.fault}" if res.fault else "")
    )
