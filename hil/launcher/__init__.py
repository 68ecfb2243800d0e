"""The HIL dry run: bus, emulator process and controller process, with outputs.

:func:`run_hil` starts the embedded default bus (unless a bus is given), a CAN logger,
the emulator and the controller as two real processes (``python -m hil emulator`` /
``controller``), shows progress from the controller's status frames, stops
everything on success, failure, a dead process or Ctrl-C, and leaves in the output
folder:

* ``can.log``: every frame, candump format, flushed every half second, so it is
  parseable up to the moment anything died; the channel field is the bus the run used
  (the relay's socket path, the embedded python-can-remote's ``ws://`` URL, ``vcan0``).
  On the embedded relay bus (the default) the relay process writes it itself; on any
  other bus a logger client here does (python-can's ``CanutilsLogWriter``);
* ``summary.json``: cost, errors, timing, frame counts by kind (the firmware's RTR
  requests as ``RTR_GET_ENCODER_ESTIMATES_RIGHT``/``_LEFT``), the bus load
  (``bus_load``: the relay wire's with ``bitrate``, else the would-be load at 1 Mbit/s
  from ``can.log``: :mod:`hil.bitrate`), exit codes and reasons;
* ``path.png``: reference (thin, on top) vs robot path, start, end and the worst
  distance marked, ``FAILED (why)`` in the title of a failed run;
* the nodes' own ``controller.json``, ``emulator.json``, ``truth.npz`` (float64 true
  pose and its instant, from which the cost is computed on the firmware's grid:
  :mod:`hil.grid`) and, in realtime, ``timing.npz``.
* ``run.mcap``: the recording of all of it for Foxglove, unless ``recording`` is off or
  the viz extra is missing. While the run goes a recorder process writes the frames of
  ``can.log`` to it, a chunk at least every second (:mod:`hil.recording.stream`: a
  ``kill -9`` leaves a readable file). In lockstep its frames are on the grid and
  decoded as they come, and when the run ends the recorder appends the paths, the
  truth and the firmware's per-step record ``steps.npz`` (``recorder.json`` says what
  it wrote) while the launcher makes the summary and path.png; in realtime (or if the
  recorder could not) the file is rewritten on the firmware's grid from ``can.log``,
  ``truth.npz`` and ``steps.npz`` (:mod:`hil.recording.writer`).

If the launcher itself dies (``kill -9``), the kernel tells every child (SIGTERM,
:mod:`hil.lifeline`): the nodes make their safe stop and write their summaries over a
bus that serves on until they have left (at most ``lifeline.BUS_LINGER`` s), the
recorder finishes ``run.mcap``, the bus removes its private socket directory, and
nothing outlives the command by more than ``lifeline.ORPHAN_BOUND`` s.

The pieces, one module each in this package: the options (:mod:`.options`), the bus
(:mod:`.bus`), the node processes (:mod:`.processes`), watching them (:mod:`.supervise`)
and the outputs (:mod:`.summary`, :mod:`.canlog`).
"""

from __future__ import annotations

import dataclasses
import shutil
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hil.launcher.bus import open_run_bus
from hil.launcher.options import RunOptions, default_out
from hil.launcher.processes import (
    ask_recorder_to_finish,
    node_cmd,
    recorder_to_the_fore,
    spawn,
    start_live,
    start_recorder,
    terminate,
)
from hil.launcher.summary import write_outputs
from hil.launcher.supervise import Progress, Supervisor
from hil.outdir import new_run_dir
from hil.runconfig import load_run_config
from hil.scenario import with_fields
from protocol.status import StatusWriter

#: what the studies and tests use: run_hil(RunOptions(...))
__all__ = ["RunOptions", "run_hil"]


def run_hil(opts: RunOptions) -> tuple[int, dict[str, Any]]:
    """Run one HIL dry run; returns (exit code, summary)."""
    out = Path(opts.out) if opts.out else new_run_dir(default_out(opts))
    out.mkdir(parents=True, exist_ok=True)
    sc, _ = load_run_config(opts.config, opts.scenario, opts.seconds, opts.period)
    if opts.config:  # a copy beside the log, by absolute path: replay finds it later
        copy = (out / "config.toml").resolve()
        if Path(opts.config).resolve() != copy:
            shutil.copyfile(opts.config, copy)
        opts = dataclasses.replace(opts, config=str(copy))
    if opts.period:
        sc = with_fields(sc, T=opts.period)
    t_wall0 = time.monotonic()
    interrupted: str | None = None
    old_int = signal.getsignal(signal.SIGINT)
    old_term = signal.getsignal(signal.SIGTERM)

    def on_signal(signum: int, _f: object) -> None:
        nonlocal interrupted
        interrupted = signal.Signals(signum).name

    # From here on SIGINT/SIGTERM ask for an orderly stop, also during start-up (the
    # children have their own process group: they hear of it from us, in order).
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        return _run(opts, out, sc, t_wall0, lambda: interrupted)
    finally:
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)


def _run(
    opts: RunOptions, out: Path, sc: Any, t_wall0: float, signalled: Callable[[], str | None]
) -> tuple[int, dict[str, Any]]:
    n_steps = sc.steps
    status = StatusWriter(opts.status_file, "run")
    bus = open_run_bus(opts, out)
    progress = Progress()
    bus.follow(progress)
    recorder = start_recorder(opts, out, sc.T)
    live = start_live(opts, bus.interface, bus.channel, out)
    emu = spawn(node_cmd("emulator", opts, bus.interface, bus.channel, out), out / "emulator.out")
    ctl = spawn(
        node_cmd("controller", opts, bus.interface, bus.channel, out), out / "controller.out"
    )
    sup = Supervisor(opts, (ctl, emu), progress, status, out, n_steps, t_wall0, signalled)
    try:
        sup.watch()
    finally:
        recorder_to_the_fore(recorder)  # the loop is over
        sup.release()  # no child stays frozen or running, whatever happened
        if bus.writer is not None:
            time.sleep(0.1)  # let the last frames reach the logger (the relay logs its own)
        bus.stop_following()
        if progress.error is not None:
            sup.found.safety["can_log_error"] = progress.error  # can.log ends at that moment
        if live is not None:
            terminate(live, 3.0)
        bus.close(out)
        ask_recorder_to_finish(recorder)  # can.log is complete
    wall = time.monotonic() - t_wall0
    code, summary = write_outputs(opts, out, sc, n_steps, (ctl, emu), wall, sup.found, recorder)
    status.update(
        force=True, state="stopped" if summary["ok"] else "fault",
        fault=None if summary["ok"] else f"exit-{code}", cycles=summary["cycles"],
    )  # fmt: skip
    return code, summary
