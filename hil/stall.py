"""Stall injection: the launcher freezes a node process (SIGSTOP, then SIGCONT).

A frozen process is what a descheduled virtual CPU, a page-fault storm or a debugger
does to firmware: nothing runs, no frame is sent or read, and then everything
resumes at once. ``dualcan run --stall SPEC``:

* ``controller:100ms@5s,10s``: freeze the controller 100 ms at 5 s and at 10 s;
* ``emulator:200ms/5s``: freeze the emulator 200 ms every 5 s (first at 5 s);
* ``emulator:200ms/5s+2s``: the same, the first at 2 s.

Times count from the moment the launcher first sees the controller's loop running
(its status frames report a cycle), on CLOCK_MONOTONIC; stalls due after the run
has ended are not made. Requested and actual freeze/continue instants go into
summary.json (``stalls``). A frozen child is always continued: when its stall ends,
when the injector is stopped (every exit path of the launcher stops it before it
stops the children), and if the injector thread itself fails.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import math
import os
import re
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hil.nodeargs import duration

TARGETS = ("controller", "emulator")
MAX_STALL_S = 10.0  #: one freeze at most this long (beyond every safety timeout)
MAX_STALLS = 10_000
_SPEC = re.compile(r"^(controller|emulator):([^@/]+)(?:@(.+)|/([^+]+)(?:\+(.+))?)$")


@dataclass(frozen=True)
class StallPlan:
    """Which process, how long each freeze [s], and when [s from the loop's start]."""

    target: str
    duration_s: float
    at_s: tuple[float, ...] = ()
    every_s: float | None = None
    first_s: float | None = None

    def times(self, until_s: float) -> list[float]:
        """The freeze instants up to ``until_s`` [s]."""
        if self.every_s is None:
            return [t for t in self.at_s if t < until_s]
        first = self.every_s if self.first_s is None else self.first_s
        n = max(0, math.ceil((until_s - first) / self.every_s))
        return [first + i * self.every_s for i in range(min(n, MAX_STALLS))]


def parse_stall(text: str) -> StallPlan:
    """``TARGET:DURATION@T1,T2,...`` or ``TARGET:DURATION/EVERY[+FIRST]`` (argparse type)."""
    m = _SPEC.match(text.strip())
    if not m:
        raise argparse.ArgumentTypeError(
            f"expected controller|emulator:DURATION@T1,T2,... or ...:DURATION/EVERY[+FIRST] "
            f"(e.g. controller:100ms@5s,10s), got {text!r}"
        )
    target, dur, at, every, first = m.groups()
    d = duration(dur)
    if d > MAX_STALL_S:
        raise argparse.ArgumentTypeError(
            f"stall duration must be <= {MAX_STALL_S:g} s, got {dur!r}"
        )
    if at is not None:
        times = tuple(_instant(t) for t in at.split(","))
        if list(times) != sorted(times):
            raise argparse.ArgumentTypeError(f"stall times must increase, got {at!r}")
        if any(b - a < d for a, b in itertools.pairwise(times)):
            raise argparse.ArgumentTypeError(f"stalls overlap: {text!r}")
        return StallPlan(target, d, at_s=times)
    ev = duration(every)
    if ev <= d:
        raise argparse.ArgumentTypeError(f"stall period must exceed its duration, got {text!r}")
    return StallPlan(target, d, every_s=ev, first_s=_instant(first) if first else None)


def _instant(text: str) -> float:
    t = text.strip()
    if t in ("0", "0s"):
        return 0.0
    return duration(t)


class StallInjector:
    """Freezes ``pid`` by the plan, in a thread; :meth:`stop` always continues it."""

    def __init__(self, plan: StallPlan, pid: int, run_s: float) -> None:
        self.plan, self.pid, self.run_s = plan, pid, run_s
        self.origin: float | None = None  #: monotonic: the controller's loop seen running
        self.done: list[dict[str, Any]] = []
        self.error: str | None = None
        self._frozen = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self, origin: float) -> None:
        """Begin the schedule; times count from ``origin`` (monotonic s)."""
        if self._thread is None:
            self.origin = origin
            self._thread = threading.Thread(target=self._run, name="stall", daemon=True)
            self._thread.start()

    def _signal(self, sig: signal.Signals) -> bool:
        try:
            os.kill(self.pid, sig)
            return True
        except ProcessLookupError:
            return False

    def _continue(self) -> None:
        with self._lock:
            if self._frozen:
                self._signal(signal.SIGCONT)
                self._frozen = False

    def _run(self) -> None:
        assert self.origin is not None
        try:
            for at in self.plan.times(self.run_s):
                if self._stop.wait(max(0.0, self.origin + at - time.monotonic())):
                    return
                with self._lock:
                    if self._stop.is_set():
                        return
                    t_stop = time.monotonic()
                    if not self._signal(signal.SIGSTOP):
                        return  # the process is gone: nothing left to freeze
                    self._frozen = True
                self._stop.wait(self.plan.duration_s)
                with self._lock:
                    t_cont = time.monotonic()
                    self._signal(signal.SIGCONT)
                    self._frozen = False
                self.done.append({
                    "requested_at_s": at, "requested_s": self.plan.duration_s,
                    "stop_monotonic": t_stop, "cont_monotonic": t_cont,
                    "at_s": t_stop - self.origin, "frozen_s": t_cont - t_stop,
                })  # fmt: skip
        except Exception as exc:  # pragma: no cover - never leave a child frozen
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self._continue()

    def stop(self) -> None:
        """End the schedule now; a frozen child is continued before this returns."""
        self._stop.set()
        self._continue()
        if self._thread is not None:
            self._thread.join(5.0)
        self._continue()

    def report(self) -> dict[str, Any]:
        p = self.plan
        return {
            "target": p.target,
            "duration_s": p.duration_s,
            "at_s": list(p.at_s) or None,
            "every_s": p.every_s,
            "first_s": p.first_s,
            "origin_monotonic": self.origin,
            "requested": len(p.times(self.run_s)),
            "done": self.done,
            "error": self.error,
        }


def cycle_stall(text: str) -> tuple[int, float]:
    """``CYCLE:DURATION`` of the controller's ``--inject-stall`` test hook (argparse type):
    at that cycle the firmware's core sleeps that long (not a frozen process)."""
    cycle, _, secs = text.partition(":")
    try:
        return int(cycle), duration(secs)
    except (ValueError, argparse.ArgumentTypeError):
        raise argparse.ArgumentTypeError(
            f"expected CYCLE:DURATION, e.g. 20:5ms, got {text!r}"
        ) from None


def stalled_instant(instant: Callable[..., Any], at: int, seconds: float) -> Callable[..., Any]:
    """The firmware's core instant with the ``--inject-stall`` test hook around it: the
    ``at``-th call (0-based: the cycle of that index) first sleeps ``seconds``, inside
    the core's timed step. Wraps :attr:`firmware.nodestate.NodeState.core_instant` from
    outside, so the production cycle carries no test hook."""
    calls = 0

    def stalled(*args: Any) -> Any:
        nonlocal calls
        if calls == at:
            time.sleep(seconds)
        calls += 1
        return instant(*args)

    return stalled


def stall_arguments(p: argparse.ArgumentParser) -> None:
    """``--stall SPEC`` for commands that launch the dry run."""
    p.add_argument(
        "--stall",
        type=parse_stall,
        metavar="SPEC",
        help="freeze a node process (SIGSTOP/SIGCONT), e.g. controller:100ms@5s,10s or "
        "emulator:200ms/5s (every 5 s); times from the loop's start (default: none)",
    )


def stop_quietly(inj: StallInjector | None) -> None:
    """Stop an injector if there is one (launcher exit paths)."""
    if inj is not None:
        with contextlib.suppress(Exception):
            inj.stop()
