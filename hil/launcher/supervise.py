"""A run while it runs: progress from the controller's status frames, the wall-time
limit, SIGINT/SIGTERM, a dead node, the test hooks (kill a child, stall one), and the
drives' safe stop after the controller died."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from hil.launcher.options import RunOptions
from hil.launcher.processes import terminate, wait_exit
from hil.stall import StallInjector, stop_quietly
from protocol import codec, frametable, telemetry
from protocol.status import StatusWriter


class Progress(can.Listener):
    """Follows the controller's status frames (cycle count, state)."""

    def __init__(self) -> None:
        self.cycle = 0
        self.state = -1
        self.frames = 0
        self.axis_state = [frametable.AXIS_STATE_UNDEFINED, frametable.AXIS_STATE_UNDEFINED]
        self.axis_error = [0, 0]
        self.error: str | None = None

    def on_message_received(self, msg: can.Message) -> None:
        self.frames += 1
        arb = msg.arbitration_id
        if arb == frametable.ID_CONTROLLER_STATUS:
            st = telemetry.decode_controller_status(msg.data)
            if st is not None:
                self.state, self.cycle = st[0], st[3]
        elif arb == frametable.ID_HEARTBEAT_RIGHT or arb == frametable.ID_HEARTBEAT_LEFT:
            hb = codec.decode_heartbeat(msg.data)
            if hb is not None:
                side = 0 if arb == frametable.ID_HEARTBEAT_RIGHT else 1
                self.axis_error[side], self.axis_state[side] = hb

    def on_error(self, exc: Exception) -> None:
        """The log bus failed (its server went away): keep the first error for the
        summary; the log ends there. No traceback on the user's terminal."""
        if self.error is None:
            self.error = f"{type(exc).__name__}: {exc}"
        time.sleep(0.05)  # the notifier retries at once: do not spin

    def axes_out_of_closed_loop(self) -> bool:
        """Both axes' latest heartbeats say they left closed loop (torque 0)."""
        return all(s != frametable.CLOSED_LOOP_CONTROL for s in self.axis_state)


def _import_plots() -> None:
    with contextlib.suppress(Exception):  # an import error shows where the plot is made
        import hil.plots  # noqa: F401


@dataclass
class Outcome:
    """What supervising a run found: what stopped it (a signal's name, a timeout), which
    node died first, and the safety record (kills, stalls, the axes' safe stop)."""

    interrupted: str | None = None
    died_first: str | None = None
    safety: dict[str, Any] = field(default_factory=dict)


class Supervisor:
    """Watches the two node processes of a run until the controller ends, and stops
    them in order (the controller first, while the drives can still acknowledge)."""

    def __init__(
        self,
        opts: RunOptions,
        nodes: tuple[subprocess.Popen[bytes], subprocess.Popen[bytes]],
        progress: Progress,
        status: StatusWriter,
        out: Path,
        n_steps: int,
        t_wall0: float,
        signalled: Callable[[], str | None],
    ) -> None:
        self.opts, self.progress, self.status, self.out = opts, progress, status, out
        self.ctl, self.emu = nodes
        self.n_steps, self.t_wall0, self.signalled = n_steps, t_wall0, signalled
        self.limit = opts.timeout or (
            opts.seconds * 1.5 + 60 if opts.clock == "realtime" else opts.seconds * 2 + 60
        )
        self.found = Outcome(interrupted=signalled())
        self.kill_child = opts.kill_child
        self.plots_imported = False
        self.stall = None
        if opts.stall is not None:
            victim = self.ctl if opts.stall.target == "controller" else self.emu
            self.stall = StallInjector(opts.stall, victim.pid, opts.seconds)
            self.found.safety["stalls"] = self.stall.report()
        self.bar = None
        if opts.progress:
            from tqdm import tqdm

            self.bar = tqdm(
                total=n_steps,
                unit="step",
                desc=f"{opts.clock} {opts.mode}",
                file=sys.stderr,
                leave=False,
                disable=None,
            )

    def watch(self) -> None:
        """Until the controller ends (or is stopped); then the drives' safe stop if it
        died by a signal, and the emulator stopped."""
        while self._still_running():
            self._follow()
            with contextlib.suppress(subprocess.TimeoutExpired):  # back at once when it ends
                wait_exit(self.ctl, 0.1 if self.kill_child is None else 0.01)
        stop_quietly(self.stall)  # a frozen emulator must answer the safe stop and SIGTERM
        ctl, found = self.ctl, self.found
        if ctl.returncode is not None and ctl.returncode < 0 and not found.interrupted:
            found.died_first = found.died_first or "controller"
            self._wait_for_safe_stop()
        terminate(self.emu, 5.0)

    def _still_running(self) -> bool:
        """One look at the nodes; stops the controller on a signal or the time limit."""
        found = self.found
        found.interrupted = found.interrupted or self.signalled()
        if self.ctl.poll() is not None:
            return False
        if self.emu.poll() is not None and found.died_first is None and not found.interrupted:
            found.died_first = "emulator"  # the controller must notice and stop safely
        if not found.interrupted and time.monotonic() - self.t_wall0 > self.limit:
            found.interrupted = f"timeout after {self.limit:.0f} s"
        if not found.interrupted:
            return True
        stop_quietly(self.stall)
        terminate(self.ctl, 5.0)
        return False

    def _follow(self) -> None:
        """Progress bar and status file, and what starts once the loop runs."""
        cycle = self.progress.cycle
        if not self.plots_imported and cycle > 0:
            # path.png needs matplotlib at the end: import it while this process only
            # waits, once the nodes have started (not competing with their imports)
            threading.Thread(target=_import_plots, name="import-plots", daemon=True).start()
            self.plots_imported = True
        if self.stall is not None and cycle > 0:
            self.stall.start(time.monotonic())  # once: the loop is running
        if self.bar is not None:
            self.bar.n = min(cycle, self.n_steps)
            self.bar.refresh()
        self.status.update(state="running", cycles=cycle, steps=self.n_steps, out=str(self.out))
        kill = self.kill_child
        if kill is not None and cycle >= kill[1]:
            victim = self.ctl if kill[0] == "controller" else self.emu
            with contextlib.suppress(ProcessLookupError):
                victim.send_signal(signal.SIGKILL)
            self.found.safety["killed"] = {"process": kill[0], "at_cycle": cycle}
            self.kill_child = None

    def _wait_for_safe_stop(self) -> None:
        """Nobody commands the drives now: their watchdogs must take them out of closed
        loop; wait for the heartbeats that say so before stopping them."""
        t_dead = time.monotonic()
        t_end = t_dead + self.opts.safe_wait
        while self.emu.poll() is None and time.monotonic() < t_end:
            if self.progress.axes_out_of_closed_loop():
                self.found.safety["axes_left_closed_loop_after_s"] = time.monotonic() - t_dead
                break
            time.sleep(0.01)
        self.found.safety["axis_errors"] = list(self.progress.axis_error)

    def release(self) -> None:
        """Whatever happened: no child stays frozen or running, the bar closed."""
        stop_quietly(self.stall)
        if self.stall is not None:
            self.found.safety["stalls"] = self.stall.report()
        if self.ctl.poll() is None:
            terminate(self.ctl, 2.0)
        if self.emu.poll() is None:
            terminate(self.emu, 2.0)
        self.found.interrupted = self.found.interrupted or self.signalled()
        if self.bar is not None:
            self.bar.close()
