"""The fuzzer's settings: the ``[fuzz]`` table of a config file, the command line's
values over it, and the ``[faults]`` spec of the fuzzer's own bus."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from hil.faults.fuzzframes import parse_kinds
from protocol import frametable
from protocol.configtools import ConfigError

__all__ = ["FuzzConfig", "fuzz_config", "load_fuzz_config", "parse_rate"]


def parse_rate(value: str | float | int) -> float | None:
    """``"max"`` → None (as fast as the bus takes frames); else frames per second > 0."""
    if isinstance(value, str):
        text = value.strip().lower()
        if text in ("max", "maximum", "inf"):
            return None
        try:
            rate = float(text)
        except ValueError:
            raise ConfigError(f"rate: expected 'max' or frames per second, got {value!r}") from None
    elif isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"rate: expected 'max' or frames per second, got {value!r}")
    else:
        rate = float(value)
    if not (rate > 0 and math.isfinite(rate)):
        raise ConfigError(f"rate: expected 'max' or a positive number of frames/s, got {value!r}")
    return rate


@dataclass(frozen=True)
class FuzzConfig:
    """The ``[fuzz]`` table of a config file (every key optional; CLI options win)."""

    kinds: str = "all"  #: comma-separated kinds or groups (docs/faults.md, section 2)
    rate: float | str = "max"  #: frames per second, or "max"
    seconds: float | None = None  #: stop after this long [s]; unset: on a signal
    count: int | None = None  #: stop after this many frames; unset: no count
    seed: int = 0  #: seed of the frame sequence
    right_node: int = frametable.AXIS_RIGHT  #: node ID of the right axis to attack
    left_node: int = frametable.AXIS_LEFT  #: node ID of the left axis to attack

    def __post_init__(self) -> None:
        parse_kinds(self.kinds)
        parse_rate(self.rate)
        if self.seconds is not None and not (self.seconds > 0 and math.isfinite(self.seconds)):
            raise ConfigError(f"seconds: expected a positive number, got {self.seconds!r}")
        if self.count is not None and self.count < 1:
            raise ConfigError(f"count: expected an integer >= 1, got {self.count!r}")
        for name in ("right_node", "left_node"):
            v = getattr(self, name)
            if not 0 <= v <= frametable.MAX_NODE:
                raise ConfigError(f"{name}: expected a node id 0..{frametable.MAX_NODE}, got {v!r}")
        if self.right_node == self.left_node:
            raise ConfigError(f"left_node: must differ from right_node ({self.right_node})")


def load_fuzz_config(path: str | None) -> tuple[dict[str, Any], str | None]:
    """(the raw ``[fuzz]`` table, ``[faults] spec``) of ``path``; tables are checked."""
    from hil.faults.nodebus import check_faults_table
    from hil.runconfig import KNOWN_TABLES
    from hil.scenario import get_scenario
    from protocol.configtools import load_toml

    if not path:
        return {}, None
    data = load_toml(path)
    known = KNOWN_TABLES
    for key, value in data.items():
        if key not in known:
            raise ConfigError(f"{path}: {key}: unknown table; known: {', '.join(known)}")
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: {key}: expected a table, got {value!r}")
    # the run tables are not ours, but a typo in a shared file is found by every command
    sc_over = dict(data.get("scenario", {}))
    get_scenario(sc_over.pop("name", "paper"), **sc_over)
    return dict(data.get("fuzz", {})), check_faults_table(path)


def fuzz_config(path: str | None, changes: dict[str, Any]) -> tuple[FuzzConfig, str | None]:
    """The :class:`FuzzConfig` of ``path``'s ``[fuzz]`` table with ``changes`` (the
    command line's values) over it, and the file's ``[faults] spec``, checked."""
    from hil.faults.spec import parse_faults
    from protocol.configtools import from_mapping, replace_checked

    table, faults = load_fuzz_config(path)
    cfg = from_mapping(FuzzConfig, table, "fuzz")
    cfg = replace_checked(cfg, "fuzz", **changes)
    if faults is not None:
        parse_faults(faults)
    return cfg, faults
