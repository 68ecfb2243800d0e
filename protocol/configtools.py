"""Strict conversion of TOML tables into frozen dataclasses.

Every configuration object in dualcan is a frozen dataclass. This module builds
them from untrusted mappings (a parsed TOML file, CLI overrides) and rejects
anything that is not exactly right with a :class:`ConfigError` whose message
names the key and what was expected, e.g.::

    controller.q3_ratio: expected a number in [0, 1], got 1.5

Validation of *values* (ranges, definiteness) lives in each dataclass's
``__post_init__``, which raises :class:`ConfigError` with the bare field name;
:func:`from_mapping` prefixes it with the section path.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A user-supplied configuration value is wrong. The message is one line."""


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0])}"
        return f"a list of {len(args)} ({', '.join(_type_name(a) for a in args)})"
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if tp is type(None):
        return "nothing (omit the key)"
    if dataclasses.is_dataclass(tp):
        return "a table"
    return {float: "a number", int: "an integer", str: "a string", bool: "true/false"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def type_name(tp: Any) -> str:
    """How an error message (and docs/config.md) names type ``tp``: "a number", ..."""
    return _type_name(tp)


def _convert(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for arg in typing.get_args(tp):
            try:
                return _convert(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
    if origin is typing.Literal:
        if value in typing.get_args(tp):
            return value
        raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {_type_name(tp)}, got {len(value)} items")
        return tuple(_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return from_mapping(tp, value, where)  # type: ignore[arg-type]
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if tp is type(None):
        if value is not None:
            raise ConfigError(f"{where}: expected nothing, got {value!r}")
        return None
    raise ConfigError(f"{where}: unsupported type {tp!r}")  # pragma: no cover


def from_mapping(cls: type[T], data: Mapping[str, Any], where: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; unknown keys and wrong types are errors.

    Keys absent from ``data`` take the dataclass defaults.
    """
    if not dataclasses.is_dataclass(cls):  # pragma: no cover - programming error
        raise TypeError(f"{cls!r} is not a dataclass")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    prefix = f"{where}." if where else ""
    unknown = sorted(set(data) - set(fields))
    if unknown:
        close = [f for f in fields if unknown[0].replace("-", "_") == f]
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(
            f"{prefix}{unknown[0]}: unknown key{hint}; known keys: {', '.join(sorted(fields))}"
        )
    kwargs = {k: _convert(v, hints[k], f"{prefix}{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{prefix}{exc}") from None


def load_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; any failure becomes a one-line :class:`ConfigError`."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such config file") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config file: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: config file is not UTF-8 text") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {exc}") from None


def replace_checked(obj: T, where: str = "", **changes: Any) -> T:
    """``dataclasses.replace`` with the same strict checks as :func:`from_mapping`."""
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}  # type: ignore[arg-type]
    prefix = f"{where}." if where else ""
    for k in changes:
        if k not in names:
            raise ConfigError(f"{prefix}{k}: unknown key; known keys: {', '.join(sorted(names))}")
    conv = {k: _convert(v, hints[k], f"{prefix}{k}") for k, v in changes.items()}
    try:
        return dataclasses.replace(obj, **conv)  # type: ignore[type-var]
    except ConfigError as exc:
        raise ConfigError(f"{prefix}{exc}") from None


# The bounds of a user's numbers. Every key, from a TOML file or the command line,
# is checked by these same functions (docs/hardware.md, "Bounds of every number").

#: the longest run any command accepts: 24 h of (simulated or wall) time [s]
MAX_SECONDS = 86400.0
#: the sampling interval T [s] every command accepts, 1 ms .. 1 s: faster, Python's
#: loop misses most deadlines (docs/timing.md); slower, the paper's discretisation
#: of the dynamics (5) no longer holds for a robot at 1.8 m/s
PERIOD_MIN, PERIOD_MAX = 1e-3, 1.0
#: rows of any record preallocated from a run's length (the step log, the timing
#: records): those of a 24 h run at the paper's 50 ms, 1 728 000 (the step log is then
#: ~290 MB); a longer record is refused before anything is allocated
MAX_RECORD_ROWS = round(MAX_SECONDS / 0.05)


def check_period(T: object, where: str = "T") -> float:
    """A sampling interval T [s] in [:data:`PERIOD_MIN`, :data:`PERIOD_MAX`]."""
    if isinstance(T, bool) or not isinstance(T, int | float) or not math.isfinite(T) or T <= 0:
        raise ConfigError(f"{where}: expected a positive number, got {T!r}")
    if not PERIOD_MIN - 1e-12 <= T <= PERIOD_MAX:
        raise ConfigError(f"{where}: expected a period between 1 ms and 1 s, got {T!r}")
    return float(T)


def check_record_rows(rows: object, where: str) -> int:
    """Rows of a preallocated record: an integer 0 .. :data:`MAX_RECORD_ROWS`, checked
    before the memory is asked for."""
    if isinstance(rows, bool) or not isinstance(rows, int) or rows < 0:
        raise ConfigError(f"{where}: expected an integer >= 0, got {rows!r}")
    if rows > MAX_RECORD_ROWS:
        raise ConfigError(
            f"{where}: expected at most {MAX_RECORD_ROWS} rows to preallocate (a 24 h run at "
            f"T = 50 ms; shorten the run or lengthen T), got {rows} rows"
        )
    return rows


def check_positive(name: str, value: object, ceiling: float, unit: str) -> float:
    """``value`` positive, finite and at most ``ceiling`` [``unit``]; else ConfigError
    (a limit or a detector a configuration may loosen, never switch off)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{name}: expected a number of {unit}, got {value!r}")
    if not (math.isfinite(value) and value > 0.0):
        raise ConfigError(f"{name}: expected a positive, finite number of {unit}, got {value!r}")
    if value > ceiling:
        raise ConfigError(
            f"{name}: expected at most {ceiling:.10g} {unit} (its ceiling, docs/hardware.md), "
            f"got {value:g}"
        )
    return float(value)


def check_seconds(seconds: float, T: float, where: str = "seconds") -> float:
    """A run length [s]: at least one period ``T`` [s], at most :data:`MAX_SECONDS`.

    Shorter runs have no control step to report (cost and final error undefined);
    longer ones overflow the step counts and the preallocated records.
    """
    if not math.isfinite(seconds):
        raise ConfigError(f"{where}: expected a finite number of seconds, got {seconds!r}")
    if seconds > MAX_SECONDS:
        raise ConfigError(f"{where}: expected at most {MAX_SECONDS:g} s (24 h), got {seconds!r}")
    if not seconds >= T * (1.0 - 1e-9):
        raise ConfigError(f"{where}: expected at least one period (T = {T:g} s), got {seconds!r}")
    return seconds
