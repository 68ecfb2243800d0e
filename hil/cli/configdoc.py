"""docs/config.md, generated from the configuration dataclasses so it cannot drift.

``python -m hil.cli.configdoc > docs/config.md``; ``tests/hil/cli/test_configdoc.py`` checks that
the committed file is what this prints. Every table of a ``--config`` file is one
entry of the list in :func:`_tables` (to document a new table, add one line there:
``ConfigTable("name", TheDataclass, "commands that read it")``); its sub-tables
(fields whose type is a dataclass) follow it. Per key:

* **type**, from the annotation (:func:`protocol.configtools.type_name`);
* **default**, from the instance the commands start from;
* **accepted**, what the dataclass's own validation says when probed with values
  outside any sensible range (-1, 0, 1e300, ...): its error messages, verbatim, so
  the ranges are the ones enforced;
* **meaning and unit**, from the ``#:`` comment on the field and the class docstring.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import sys
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from protocol.configtools import ConfigError, type_name


@dataclass(frozen=True)
class ConfigTable:
    """One ``[table]`` of a config file: its dataclass, who reads it, a note."""

    name: str
    cls: type
    read_by: str
    note: str = ""
    defaults: Callable[[], Any] | None = None  #: the instance shown (default: ``cls()``)


def _controller_defaults() -> Any:
    from hil.scenario import controller_config, get_scenario

    return controller_config(get_scenario("paper"), "dual", 0)


RUNS = "run, sim, montecarlo, jitter"


def _tables() -> list[ConfigTable]:
    """Every table of a config file, in the order documented (imports wait till here)."""
    from firmware.core.config import ControllerConfig
    from firmware.nodeconfig import NodeConfig
    from hil.busnode import BusFileConfig
    from hil.faults.fuzzconfig import FuzzConfig
    from hil.faults.nodebus import FaultsTable
    from hil.scenario import Scenario
    from plant_emulator.config import EmulatorNodeConfig

    return [
        ConfigTable("scenario", Scenario, f"{RUNS}, emulator, controller, replay",
                    "`name` picks a named scenario (paper, circle) whose values the other keys "
                    "change; `--scenario` and `--seconds` on the command line win."),
        ConfigTable("controller", ControllerConfig, f"{RUNS}, controller, replay",
                    "Overrides of what the scenario builds for the controller: the defaults "
                    "shown are the paper scenario's (`w0_seed` comes from `--seed`). `mode` "
                    "is set with `--mode`, never in the file.",
                    _controller_defaults),
        ConfigTable("node", NodeConfig, "run, jitter, controller, replay",
                    "The firmware node. `clock` and `seconds` are set by the command line."),
        ConfigTable("emulator", EmulatorNodeConfig, "run, jitter, emulator",
                    "The plant-emulator node. `clock` and `max_sim_seconds` are set by the "
                    "command line."),
        ConfigTable("faults", FaultsTable, "run, jitter, emulator, controller, fuzz"),
        ConfigTable("bus", BusFileConfig, "bus; `bitrate` also run, jitter",
                    "Command-line flags win over the file."),
        ConfigTable("fuzz", FuzzConfig, "fuzz", "Command-line options win over the file."),
    ]  # fmt: skip


#: the registered tables (the list in :func:`_tables`)
CONFIG_TABLES: Callable[[], list[ConfigTable]] = _tables


def field_comments(cls: type) -> dict[str, str]:
    """``#:`` comments of a dataclass's fields (the lines above and the one trailing)."""
    names = {f.name for f in dataclasses.fields(cls)}
    out: dict[str, str] = {}
    pending: list[str] = []
    for line in inspect.getsource(cls).splitlines():
        text = line.strip()
        if text.startswith("#:"):
            pending.append(text[2:].strip())
            continue
        m = re.match(r"(\w+)\s*:", text)
        if m and m.group(1) in names and m.group(1) not in out:
            trailing = text.split("#:", 1)[1].strip() if "#:" in text else ""
            out[m.group(1)] = " ".join([*pending, trailing]).strip()
        pending = []
    return out


def _toml(value: Any) -> str:
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, (tuple, list, frozenset)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _probes(tp: Any) -> list[Any]:
    """Values outside any sensible range for a field of type ``tp``."""
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    base = args[0] if typing.get_origin(tp) in (typing.Union, type(int | None)) else tp
    if base is float:
        return [-1e300, -1.0, 0.0, 1e300]
    if base is int:
        return [-1, 0, 10**12]
    if typing.get_origin(base) is tuple:
        inner = typing.get_args(base)
        n = len(inner) if inner[-1] is not Ellipsis else 1
        if inner[0] in (float, int):
            return [(-1.0,) * n, (0.0,) * n, (1e300,) * n]
    return []


def accepted(instance: Any, name: str, tp: Any) -> str:
    """What the dataclass's validation says about bad values of field ``name``."""
    found: list[str] = []
    for probe in _probes(tp):
        try:
            dataclasses.replace(instance, **{name: probe})
        except ConfigError as exc:
            msg = str(exc)
            if msg.startswith(f"{name}: "):
                msg = re.sub(r",? got .*$", "", msg[len(name) + 2 :])
                msg = re.sub(r",? ?element \d+ is [^,]*,?", "", msg).strip()
                msg = re.sub(r"^expected ", "", msg)
                if msg not in found:
                    found.append(msg)
        except Exception:  # a probe the dataclass cannot even hold
            continue
    return "; ".join(found)


def _cell(text: str) -> str:
    return re.sub(r"``([^`]+)``", r"`\1`", text).replace("|", "\\|").replace("\n", " ")


def _doc(cls: type) -> str:
    doc = inspect.getdoc(cls) or ""
    return re.sub(r"``([^`]+)``", r"`\1`", doc)


def render_table(path: str, instance: Any, lines: list[str], intro: str = "") -> None:
    """Markdown for ``[path]`` (one row per key), then its sub-tables."""
    cls = type(instance)
    hints = typing.get_type_hints(cls)
    comments = field_comments(cls)
    rows, subs = [], []
    for f in dataclasses.fields(cls):
        value = getattr(instance, f.name)
        if dataclasses.is_dataclass(value):
            subs.append((f"{path}.{f.name}", value))
            rows.append(f"| `{f.name}` | table | see `[{path}.{f.name}]` | | |")
            continue
        tp = hints[f.name]
        rows.append(
            f"| `{f.name}` | {_cell(type_name(tp))} | `{_cell(_toml(value))}` | "
            f"{_cell(accepted(instance, f.name, tp))} | {_cell(comments.get(f.name, ''))} |"
        )
    level = "##" if "." not in path else "###"
    lines += [f"{level} `[{path}]`", "", *([intro, ""] if intro else [])]
    lines += [f"`{cls.__module__}.{cls.__qualname__}`: {_doc(cls)}", ""]
    lines += ["| key | type | default | accepted | meaning |", "|---|---|---|---|---|", *rows, ""]
    for sub_path, sub in subs:
        render_table(sub_path, sub, lines)


HEADER = """# Configuration files (`--config FILE`)

<!-- generated by `python -m hil.cli.configdoc > docs/config.md`: edit the dataclasses'
docstrings and `#:` field comments, not this file -->

A TOML file whose tables configure the commands; every command checks every table it
is given (unknown tables and keys are errors, exit 2, one line naming the key). A key
left out takes the default below; "unset" means the key is omitted (the meaning column
says what that does). "accepted" is what the dataclass's own validation enforces, in
its words. Units: the meaning column and the table's description (SI: s, m, rad, N·m;
ODrive's turns and turns/s for wheel encoders).

```toml
[scenario]
seconds = 60
[scenario.spread]
friction = 0.3

[controller]
torque_limit = 20.0

[node]
stale_periods = 5

[faults]
spec = "drop=0.05,delay=2ms"
```
"""


def render() -> str:
    lines = [HEADER]
    for t in CONFIG_TABLES():
        intro = f"Read by: {t.read_by}." + (f" {t.note}" if t.note else "")
        render_table(t.name, t.defaults() if t.defaults else t.cls(), lines, intro)
    return "\n".join(lines).rstrip() + "\n"


def main() -> int:
    sys.stdout.write(render())
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
