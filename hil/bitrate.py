"""The relay bus's bit rate as the commands take it (``--bitrate``, ``[bus] bitrate``) and
the ``bus_load`` section of a run's summary.

With a bit rate the relay serialises frames on a modelled wire
(:mod:`protocol.arbitration`) and writes what it carried to ``bus_load.json`` in the
run's folder; without one, the same account is made from ``can.log`` at a nominal
1 Mbit/s: the load the run's traffic would have put on such a bus, its frames timed by
the relay's clock, not queued (``source`` says which).
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
from typing import Any, Final

from protocol.busload import LoadAccount, parse_bitrate
from protocol.configtools import ConfigError

#: the rate a run without a bit rate is accounted at, from its CAN log
NOMINAL_BITRATE: Final = 1_000_000
LOAD_FILE: Final = "bus_load.json"
_FLAGS_RTR, _FLAGS_EXT, _FLAGS_ERR, _FLAGS_FD = 2, 1, 4, 8


def bitrate(text: str) -> int:
    """argparse type of ``--bitrate``: 125k, 250k, 500k or 1M (or the same in bit/s)."""
    try:
        return parse_bitrate(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def config_bitrate(args: argparse.Namespace) -> int | None:
    """``--bitrate``, else the config file's ``[bus] bitrate``, else None."""
    if getattr(args, "bitrate", None) is not None:
        return int(args.bitrate)
    path = getattr(args, "config", None)
    if not path:
        return None
    from hil.busnode import BusFileConfig
    from hil.runconfig import load_table
    from protocol.configtools import from_mapping

    cfg = from_mapping(BusFileConfig, load_table(path, "bus"), "bus")
    return None if cfg.bitrate is None else parse_bitrate(cfg.bitrate)


def check_bitrate_bus(rate: int | None, interface: str | None, channel: str | None) -> None:
    """A bit rate is the embedded relay's: not for a bus given by name (exit 2)."""
    if rate is not None and (channel is not None or interface not in (None, "dualcan")):
        raise ConfigError(
            "--bitrate (or [bus] bitrate) is for the embedded relay bus (no --interface/"
            "--channel): a real or another bus has its own bit timing"
        )


def bus_load_section(
    out: Path, rate: int | None, sim_seconds: float | None = None
) -> dict[str, Any] | None:
    """The run's ``bus_load``: the relay wire's report (``bus_load.json``) with a bit
    rate; without one, the would-be load at :data:`NOMINAL_BITRATE` from ``can.log``
    (:func:`on_simulated_clock` when ``sim_seconds`` is given: a lockstep run); None
    with no log."""
    if rate is not None:
        try:
            doc: dict[str, Any] = json.loads((out / LOAD_FILE).read_text())
            return doc
        except (OSError, ValueError) as exc:
            return {"bitrate": rate, "load": None, "reason": f"no report of the wire: {exc}"}
    try:
        doc = log_load(out / "can.log", NOMINAL_BITRATE)
    except OSError:
        return None
    return doc if sim_seconds is None else on_simulated_clock(doc, sim_seconds)


def on_simulated_clock(doc: dict[str, Any], sim_seconds: float) -> dict[str, Any]:
    """A lockstep run's load over its simulated time (steps · T), not its wall time: a
    lockstep loop runs many times faster than real time, so the same frames over the
    wall-clock window would measure the loop's speed, not what a bus carrying this
    traffic in real time would be loaded with."""
    busy = float(doc["busy_s"])
    return {
        **doc,
        "clock": "simulated",
        "window_s": sim_seconds,
        "load": busy / sim_seconds if sim_seconds > 0 else None,
        "source": f"{doc['source']}; over the simulated time, steps x T",
    }


def log_load(path: Path, rate: int) -> dict[str, Any]:
    """The account of the frames of a candump log at ``rate``: each frame ended at its
    timestamp and began its length earlier (a bus without a wire did not queue them).
    The frames' bits are computed together (:mod:`hil.wirebits`), then added up per
    identifier: the same account as adding the frames one by one."""
    import numpy as np

    from hil.wirebits import many_frame_bits

    acc = LoadAccount(rate)
    with open(path, encoding="ascii", errors="replace") as f:
        frames = [p for p in map(_frame_of_line, f) if p is not None]
    if frames:
        ts, arbs, flags, dlcs, datas = zip(*frames, strict=True)
        bits = many_frame_bits(arbs, flags, dlcs, datas)
        keys, row_of = np.unique(np.array(arbs, dtype=np.int64) * 16 + flags,
                                 return_inverse=True)  # fmt: skip
        counts = np.bincount(row_of, minlength=len(keys))
        sums = np.zeros(len(keys), dtype=np.int64)
        np.add.at(sums, row_of, bits)
        for key, n, b in zip(keys.tolist(), counts.tolist(), sums.tolist(), strict=True):
            acc.add_frames(key >> 4, key & 15, n, b)
        acc.first = ts[0] - acc.seconds(int(bits[0]))
        acc.last = ts[-1]
    return acc.report(
        f"can.log at a nominal {rate // 1000} kbit/s (no --bitrate: what this traffic "
        "would load such a bus with, not queued)"
    )


def _frame_of_line(line: str) -> tuple[float, int, int, int, bytes] | None:
    """(timestamp, id, relay flags, DLC, data) of one ``candump -L`` line, or None."""
    parts = line.split()
    if len(parts) < 3 or not parts[0].startswith("("):
        return None
    try:
        ts = float(parts[0].strip("()"))
        ident, _, data = parts[2].partition("#")
        arb = int(ident, 16)
    except ValueError:
        return None
    flags = _FLAGS_EXT if len(ident) > 3 else 0
    if flags and arb & 0x20000000:  # CAN_ERR_FLAG: an error frame
        return (ts, 0, _FLAGS_ERR, 0, b"") if math.isfinite(ts) else None
    if data[:1] == "#":  # CAN FD: flags digit, then the payload
        flags |= _FLAGS_FD
        data = data[2:]
    if data[:1] in ("R", "r"):
        dlc = int(data[1:], 16) if data[1:2].isalnum() else 0
        return ts, arb, flags | _FLAGS_RTR, dlc, b""
    try:
        payload = bytes.fromhex(data)
    except ValueError:
        return None
    return ts, arb, flags, len(payload), payload


def write_load(doc: dict[str, Any], path: Path) -> str | None:
    """The wire's report written to ``path`` atomically; why not, if it could not be."""
    from protocol import strictjson

    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(strictjson.dumps(doc) + "\n")
        os.replace(tmp, path)
    except OSError as exc:
        return f"cannot write {path}: {exc}"
    return None


def load_line(section: dict[str, Any] | None) -> str:
    """``bus load 23.4 % of 1 Mbit/s (the relay's wire; 41 ids, waits p99 130 µs)``."""
    if not section or section.get("load") is None:
        why = (section or {}).get("reason", "no frames")
        return f"bus load: not known ({why})"
    name = section.get("bitrate_name", section.get("bitrate"))
    text = f"bus load {100 * section['load']:.1f} % at {name}bit/s"
    if "wait_p99_s" in section:
        us = {k: v * 1e6 for k, v in section.items() if k.endswith("_s")}
        return (
            f"{text} (the relay's wire: {section['frames']} frames; waits for the bus p50 "
            f"{us['wait_p50_s']:.0f} / p99 {us['wait_p99_s']:.0f} / max {us['wait_max_s']:.0f} "
            f"µs; handed on after their last bit p50 {us['handed_late_p50_s']:.0f} / p99 "
            f"{us['handed_late_p99_s']:.0f} µs; {section['tx_overflow']} refused)"
        )
    if section.get("clock") == "simulated":
        return f"{text} (would-be, from can.log over the simulated time: no --bitrate)"
    return f"{text} (would-be, from can.log: no --bitrate, frames not queued)"
