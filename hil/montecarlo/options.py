"""What ``dualcan montecarlo``'s options ask for: the campaign, or the design run with
``--design``, and its folder (merged with the saved one on ``--resume``)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from hil.montecarlo.campaign import CAMPAIGN, DEFAULT_MODES, Campaign, parse_sweep
from hil.montecarlo.design import DESIGN, DesignRun, base_scenario, load_design
from protocol.configtools import ConfigError

#: Trials per cell unless --trials says otherwise (the design pools cells for its
#: main effects; docs/reproduction.md states the power this gives).
DEFAULT_DESIGN_TRIALS = 20


def _default_out() -> Path:
    """The default folder's name; :func:`hil.outdir.new_run_dir` makes it unique."""
    return Path("runs") / time.strftime("montecarlo-%Y%m%d-%H%M%S")


def _parse_modes(text: str) -> tuple[str, ...]:
    return tuple(m.strip().lower() for m in text.split(",") if m.strip())


def _resumed_campaign(args: argparse.Namespace) -> tuple[Campaign, Path]:
    """The campaign saved in ``--out``, with what the command line gives instead."""
    from hil.nodeargs import hardware_profile
    from hil.runconfig import load_run_config

    if not args.out:
        raise ConfigError("--resume: give the campaign's folder with --out DIR")
    out = Path(args.out)
    cpath = out / CAMPAIGN
    if not cpath.exists():
        raise ConfigError(f"--resume: {out} has no {CAMPAIGN}; nothing to resume")
    saved = Campaign.from_json(json.loads(cpath.read_text(encoding="utf-8")))
    given = any(x is not None for x in (args.config, args.scenario, args.seconds))
    if given:
        sc, overrides = load_run_config(args.config, args.scenario or "paper", args.seconds)
    else:
        sc, overrides = saved.scenario, saved.controller_overrides
    camp = Campaign(
        scenario=sc,
        trials=args.trials if args.trials is not None else saved.trials,
        modes=_parse_modes(args.modes) if args.modes else saved.modes,
        seed=args.seed if args.seed is not None else saved.seed,
        controller_overrides=overrides,
        sweep=parse_sweep(args.sweep) if args.sweep else saved.sweep,
        hardware=hardware_profile(args, drive_facing=False) if args.hardware else saved.hardware,
    )
    return camp, out


def build_campaign(args: argparse.Namespace) -> tuple[Campaign, Path]:
    """The campaign of the command line (merged with the saved one on ``--resume``)."""
    from hil.nodeargs import hardware_profile
    from hil.runconfig import load_run_config

    if args.resume:
        return _resumed_campaign(args)
    sc, overrides = load_run_config(args.config, args.scenario or "paper", args.seconds)
    camp = Campaign(
        scenario=sc,
        trials=args.trials if args.trials is not None else 100,
        modes=_parse_modes(args.modes) if args.modes else DEFAULT_MODES,
        seed=args.seed if args.seed is not None else 0,
        controller_overrides=overrides,
        sweep=parse_sweep(args.sweep) if args.sweep else None,
        hardware=hardware_profile(args, drive_facing=False),
    )
    return camp, Path(args.out) if args.out else _default_out()


def build_design_run(args: argparse.Namespace) -> tuple[DesignRun, Path]:
    """The design run of ``--design`` (the saved one on ``--resume``) and its folder."""
    from hil.nodeargs import hardware_profile

    if args.sweep or args.config:
        raise ConfigError("--design: --sweep and --config do not combine with a design")
    modes = tuple(m.strip().lower() for m in args.modes.split(",")) if args.modes else None
    if args.resume:
        if not args.out:
            raise ConfigError("--resume: give the design's folder with --out DIR")
        path = Path(args.out) / DESIGN
        if not path.exists():
            raise ConfigError(f"--resume: {args.out} has no {DESIGN}; nothing to resume")
        saved = DesignRun.from_json(json.loads(path.read_text(encoding="utf-8")))
        run = DesignRun(
            design=saved.design,
            base=saved.base,
            trials=args.trials if args.trials is not None else saved.trials,
            modes=modes or saved.modes,
            seed=args.seed if args.seed is not None else saved.seed,
            hardware=hardware_profile(args, drive_facing=False)
            if args.hardware
            else saved.hardware,
        )
        return run, Path(args.out)
    design = load_design(args.design)
    run = DesignRun(
        design=design,
        base=base_scenario(design, args.scenario, args.seconds),
        trials=args.trials if args.trials is not None else DEFAULT_DESIGN_TRIALS,
        modes=modes or DEFAULT_MODES,
        seed=args.seed if args.seed is not None else 0,
        hardware=hardware_profile(args, drive_facing=False),
    )
    if "dual" not in run.modes:
        raise ConfigError("--modes: a design compares every mode with dual; include dual")
    out = Path(args.out) if args.out else Path("runs") / time.strftime("design-%Y%m%d-%H%M%S")
    return run, out
