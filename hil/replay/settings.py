"""What a replay runs with, and where each setting came from.

The caller's options, else the run's ``summary.json`` beside the log, else defaults;
then the firmware's configuration and node limits built from them as ``dualcan
controller`` builds its own.
"""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware.core.config import ControllerConfig
from protocol.configtools import ConfigError


@dataclass(frozen=True)
class Settings:
    """What the firmware ran with: the inputs of :func:`build_controller_config`."""

    mode: str = "dual"
    seed: int = 0
    scenario: str = "paper"
    period: float | None = None
    clock: str | None = None  #: None: detect from the log
    config: str | None = None
    torque_limit: float | None = None
    #: the run's --hardware ('none': no limits); None: the packaged profile, as the
    #: controller defaults to
    hardware: str | None = None
    sources: dict[str, str] = field(default_factory=dict)  #: field -> where it came from


def read_summary(log_path: str | Path) -> tuple[Path | None, dict[str, Any] | None]:
    """``summary.json`` beside the log and its ``options`` (``None`` if absent/unusable)."""
    p = Path(log_path).resolve().parent / "summary.json"
    if not p.is_file():
        return None, None
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return p, None
    opts = data.get("options") if isinstance(data, dict) else None
    return p, opts if isinstance(opts, dict) else None


def _extra_float(argv: Any, flag: str) -> float | None:
    if not isinstance(argv, list | tuple):
        return None
    for i, a in enumerate(argv):
        try:
            if a == flag and i + 1 < len(argv):
                return float(argv[i + 1])
            if isinstance(a, str) and a.startswith(flag + "="):
                return float(a.split("=", 1)[1])
        except ValueError:
            return None
    return None


def _extra_str(argv: Any, flag: str) -> str | None:
    if not isinstance(argv, list | tuple):
        return None
    for i, a in enumerate(argv):
        if a == flag and i + 1 < len(argv):
            return str(argv[i + 1])
    return None


def _picker(
    opts: dict[str, Any], src_name: str | None, sources: dict[str, str]
) -> Callable[[str, Any, Any], Any]:
    """``pick(name, given, default)``: the caller's value, else the summary's, else the
    default; records in ``sources`` where it came from."""

    def pick(name: str, given: Any, default: Any) -> Any:
        if given is not None:
            sources[name] = "command line"
            return given
        if src_name and name in opts:
            sources[name] = src_name
            return opts[name] if opts[name] is not None else default
        sources[name] = "default"
        return default

    return pick


def _config_file(
    config: str | None,
    log_path: str | Path,
    spath: Path | None,
    opts: dict[str, Any],
    src_name: str | None,
    sources: dict[str, str],
) -> str | None:
    """The caller's ``--config``, else the run's, found as recorded or beside the log."""
    if config is not None:
        sources["config"] = "command line"
        return config
    if not opts.get("config"):
        return None
    recorded = str(opts["config"])
    base = Path(log_path).resolve().parent
    for cand in (Path(recorded), base / recorded, base / Path(recorded).name):
        if cand.is_file():
            sources["config"] = src_name or "summary.json"
            return str(cand)
    raise ConfigError(
        f"{spath}: the run used --config {recorded}, which is not there any more; "
        "pass --config FILE"
    )


def resolve_settings(
    log_path: str | Path,
    *,
    mode: str | None = None,
    seed: int | None = None,
    scenario: str | None = None,
    period: float | None = None,
    clock: str | None = None,
    config: str | None = None,
    status_modes: Counter[str] | None = None,
) -> tuple[Settings, list[str]]:
    """Settings for replaying ``log_path``: the caller's, else ``summary.json``'s, else
    defaults (the mode from the log's Controller_Status frames). Returns notes too."""
    notes: list[str] = []
    spath, opts = read_summary(log_path)
    if spath is not None and opts is None:
        notes.append(f"{spath}: unreadable or has no 'options': ignored")
    opts = opts or {}
    src_name = "summary.json" if opts else None
    sources: dict[str, str] = {}
    pick = _picker(opts, src_name, sources)

    log_mode = status_modes.most_common(1)[0][0] if status_modes else None
    m = pick("mode", mode, None)
    if m is None:
        m = log_mode or "dual"
        sources["mode"] = "Controller_Status frames" if log_mode else "default"
    s = pick("seed", seed, 0)
    sc = pick("scenario", scenario, "paper")
    per = pick("period", period, None)
    clk = pick("clock", clock, None)
    cfg = _config_file(config, log_path, spath, opts, src_name, sources)
    tl = _extra_float(opts.get("extra_controller"), "--torque-limit")
    if tl is not None:
        sources["torque_limit"] = "summary.json (extra_controller)"
    hw = _extra_str(opts.get("extra_controller"), "--hardware")
    if log_mode is not None and m != log_mode and sources["mode"] != "command line":
        notes.append(f"mode {m} ({sources['mode']}), but the log's status frames say {log_mode}")
    return (
        Settings(
            mode=str(m),
            seed=int(s),
            scenario=str(sc),
            period=None if per is None else float(per),
            clock=clk,
            config=cfg,
            torque_limit=tl,
            hardware=hw,
            sources=sources,
        ),
        notes,
    )


def build_controller_config(st: Settings) -> ControllerConfig:
    """The firmware's :class:`ControllerConfig` for ``st``, as ``dualcan controller``
    builds it (``[scenario]`` and ``[controller]`` of the TOML file, then the period)."""
    from hil.runconfig import load_run_config
    from hil.scenario import controller_config

    sc, ctrl_over = load_run_config(st.config, st.scenario)
    if st.period is not None:
        sc = dataclasses.replace(sc, T=st.period)
    if st.torque_limit is not None:
        ctrl_over["torque_limit"] = st.torque_limit
    elif "torque_limit" not in ctrl_over:  # the controller's default: the drives' limit
        from protocol.hardware import resolve_profile

        hw = resolve_profile(st.hardware, default_on=True)
        ctrl_over["torque_limit"] = hw.torque_limit if hw is not None else None
    return controller_config(sc, st.mode, st.seed, **ctrl_over)  # type: ignore[arg-type]


def node_limits(config: str | None) -> dict[str, Any]:
    """Node ids and plausibility limits of the firmware node (``[node]`` table)."""
    from firmware.nodeconfig import NodeConfig
    from hil.nodeargs import check_table
    from hil.runconfig import load_table

    n = check_table(NodeConfig, load_table(config, "node"), "node")
    return {
        "right_node": n.right_node,
        "left_node": n.left_node,
        "max_speed": n.max_speed,
        "max_position": n.max_position,
    }
