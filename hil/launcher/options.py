"""What ``dualcan run`` runs (:class:`RunOptions`) and where its outputs go by default."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from hil.stall import StallPlan


@dataclass(frozen=True)
class RunOptions:
    """What ``dualcan run`` runs. ``interface=None``: the embedded default bus."""

    mode: str = "dual"
    seconds: float = 180.0
    seed: int = 0
    scenario: str = "paper"
    clock: str = "lockstep"
    period: float | None = None
    interface: str | None = None
    channel: str | None = None
    out: str | None = None
    faults: str | None = None  #: fault spec for the controller's bus
    emulator_faults: str | None = None
    config: str | None = None
    progress: bool = True
    extra_controller: tuple[str, ...] = ()
    extra_emulator: tuple[str, ...] = ()
    timeout: float | None = None  #: overall wall-time limit (default: generous)
    #: test hook: SIGKILL this child ("controller" or "emulator") once the controller's
    #: status frames report this cycle
    kill_child: tuple[str, int] | None = None
    #: after the controller dies by a signal, wait at most this long for both axes to
    #: report that they left closed loop (their watchdog) before stopping the emulator
    safe_wait: float = 3.0
    bus_process: bool = True  #: run the embedded bus as its own process (else a thread here)
    #: with ``interface`` None or ``"dualcan"`` and no channel the launcher starts the
    #: relay bus; with ``"remote"`` and no channel, a python-can-remote server
    status_file: str | None = None  #: JSON status of the run (healthchecks), >= 1 Hz
    live: int | None = None  #: serve the live view on this port (0: any), hil.recording.live
    recording: bool = True  #: the per-step record and run.mcap (hil.recording.writer)
    stall: StallPlan | None = None  #: freeze a node process (hil/stall.py)
    #: the embedded relay's modelled CAN wire [bit/s] (hil/bitrate.py; None: no wire)
    bitrate: int | None = None
    #: the embedded relay grants direct delivery (protocol/relay.py; off: every frame relayed)
    direct: bool = True


def default_out(opts: RunOptions) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{stamp}-{opts.clock}-{opts.mode}-s{opts.seed}"
