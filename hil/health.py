"""Node status files and the health check that reads them.

A long-running node (``dualcan bus``, ``emulator``, ``controller``) given
``--status-file PATH`` keeps a small JSON object there, rewritten at least once a
second::

    {"node": "controller", "state": "running", "fault": null, "time": 1718000000.25, ...}

``time`` is Unix time (seconds, float) of the write; ``fault`` is ``null`` or the
fault's label (``"stale-feedback"``, ...). Extra keys are allowed and ignored here.

``python -m hil.health PATH [--max-age 5] [--node NAME]`` is the Docker
``HEALTHCHECK``: it exits 0 and prints one line when the file exists, parses, is at
most ``max-age`` seconds old by its ``time`` field, names the expected node (when
``--node`` is given), reports no fault and a state other than ``"fault"`` (or
``"failed"``, ``"error"``, ``"stopped"``: a node that has stopped is not healthy).
Otherwise it exits 1 with one line naming why. It never exits 2, even on bad
arguments, because Docker reserves exit code 2 of a health check.

:func:`write_status` is :func:`protocol.status.write_status`, re-exported: the one
atomic writer every node uses (a temporary file in the same directory, then
:func:`os.replace`, so a reader never sees half a file).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

from protocol.status import write_status as write_status  # re-exported: the one writer

DEFAULT_MAX_AGE = 5.0

#: Exit codes of the health check (Docker: 0 healthy, 1 unhealthy, 2 reserved).
HEALTHY, UNHEALTHY = 0, 1

#: States that are unhealthy even without a fault: a node that stopped or failed.
UNHEALTHY_STATES = frozenset({"fault", "failed", "error", "stopped"})


def read_status(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The status record at ``path``. Raises ``OSError`` or ``ValueError``."""
    with open(path, encoding="utf-8") as fh:
        data = json.load(fh)
    if not isinstance(data, dict):
        raise ValueError(f"expected a JSON object, got {type(data).__name__}")
    return data


def check_status(
    path: str | os.PathLike[str],
    *,
    max_age: float = DEFAULT_MAX_AGE,
    node: str | None = None,
    now: float | None = None,
) -> str | None:
    """``None`` if the status file at ``path`` is healthy, else the reason (one line)."""
    return _diagnose(path, max_age=max_age, node=node, now=now)[0]


def _diagnose(
    path: str | os.PathLike[str], *, max_age: float, node: str | None, now: float | None
) -> tuple[str | None, dict[str, Any]]:
    try:
        status = read_status(path)
    except FileNotFoundError:
        return f"{path}: no status file (node not started yet, or not writing one)", {}
    except (OSError, UnicodeDecodeError) as exc:
        return f"{path}: cannot read: {exc.__class__.__name__}: {exc}", {}
    except ValueError as exc:
        return f"{path}: not a JSON status object: {exc}", {}
    stamp = status.get("time")
    if isinstance(stamp, bool) or not isinstance(stamp, int | float) or not math.isfinite(stamp):
        return f"{path}: 'time' is missing or not a number (got {stamp!r})", status
    now = time.time() if now is None else now
    age = now - float(stamp)
    if age > max_age:
        return f"{path}: stale: last written {age:.1f} s ago (limit {max_age:g} s)", status
    if age < -max_age:
        return f"{path}: 'time' is {-age:.1f} s in the future (clock skew?)", status
    who = status.get("node")
    if node is not None and who != node:
        return f"{path}: written by node {who!r}, expected {node!r}", status
    fault = status.get("fault")
    state = status.get("state")
    if fault is not None:
        return f"{path}: {who or 'node'} reports fault {fault!r} (state {state!r})", status
    if state in UNHEALTHY_STATES:
        return f"{path}: {who or 'node'} is in state {state!r}", status
    return None, status


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(UNHEALTHY, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="python -m hil.health",
        description="Exit 0 if a dualcan node's status file is fresh and reports no fault, "
        "else exit 1 with the reason (a Docker HEALTHCHECK).",
    )
    p.add_argument("path", help="the node's --status-file")
    p.add_argument(
        "--max-age",
        type=float,
        default=DEFAULT_MAX_AGE,
        metavar="SECONDS",
        help=f"oldest acceptable 'time' field (default {DEFAULT_MAX_AGE:g})",
    )
    p.add_argument("--node", metavar="NAME", help="require this 'node' field (bus, emulator, ...)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not (math.isfinite(args.max_age) and args.max_age > 0):
        print(f"health: --max-age must be a positive number, got {args.max_age}", file=sys.stderr)
        return UNHEALTHY
    reason, status = _diagnose(args.path, max_age=args.max_age, node=args.node, now=None)
    if reason is not None:
        print(f"unhealthy: {reason}", file=sys.stderr)
        return UNHEALTHY
    print(f"healthy: {status.get('node', '?')} {status.get('state', '?')}")
    return HEALTHY


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
