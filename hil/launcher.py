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
  requests as ``RTR_GET_ENCODER_ESTIMATES_RIGHT``/``_LEFT``), exit codes and reasons;
* ``path.png``: reference (thin, on top) vs robot path, start, end and the worst
  distance marked, ``FAILED (why)`` in the title of a failed run;
* the nodes' own ``controller.json``, ``emulator.json``, ``truth.npz`` (float64 true
  pose and its instant, from which the cost is computed on the firmware's grid:
  :mod:`hil.grid`) and, in realtime, ``timing.npz``.
* ``run.mcap``: the recording of all of it for Foxglove (:mod:`hil.recording.writer`,
  written after the run from ``can.log``, ``truth.npz`` and the firmware's per-step
  record ``steps.npz``), unless ``recording`` is off or the viz extra is missing.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from firmware.core.reference import Reference
from firmware.faults import Fault
from hil import lifeline
from hil.framenames import RTR_NAMES, frame_name, log_channel
from hil.grid import evaluate_truth
from hil.outdir import new_run_dir
from hil.runconfig import load_run_config
from hil.scenario import with_fields
from hil.stall import StallInjector, StallPlan, stop_quietly
from protocol import codec
from protocol.bus import RELAY, open_bus, resolve_bus
from protocol.status import StatusWriter

ROOT = Path(__file__).resolve().parents[1]
#: exit code of a run stopped by SIGINT/SIGTERM (128 + SIGINT, as a shell reports it)
INTERRUPTED_EXIT = 130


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


@dataclass
class ProcessResult:
    name: str
    pid: int | None = None
    returncode: int | None = None
    signal: str | None = None
    reason: str | None = None
    summary: dict[str, Any] | None = None
    stderr_tail: list[str] = field(default_factory=list)


def default_out(opts: RunOptions) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{stamp}-{opts.clock}-{opts.mode}-s{opts.seed}"


class _Progress(can.Listener):
    """Follows the controller's status frames (cycle count, state)."""

    def __init__(self) -> None:
        self.cycle = 0
        self.state = -1
        self.frames = 0
        self.axis_state = [codec.AXIS_STATE_UNDEFINED, codec.AXIS_STATE_UNDEFINED]
        self.axis_error = [0, 0]
        self.error: str | None = None

    def on_message_received(self, msg: can.Message) -> None:
        self.frames += 1
        arb = msg.arbitration_id
        if arb == codec.ID_CONTROLLER_STATUS:
            st = codec.decode_controller_status(msg.data)
            if st is not None:
                self.state, self.cycle = st[0], st[3]
        elif arb == codec.ID_HEARTBEAT_RIGHT or arb == codec.ID_HEARTBEAT_LEFT:
            hb = codec.decode_heartbeat(msg.data)
            if hb is not None:
                side = 0 if arb == codec.ID_HEARTBEAT_RIGHT else 1
                self.axis_error[side], self.axis_state[side] = hb

    def on_error(self, exc: Exception) -> None:
        """The log bus failed (its server went away): keep the first error for the
        summary; the log ends there. No traceback on the user's terminal."""
        if self.error is None:
            self.error = f"{type(exc).__name__}: {exc}"
        time.sleep(0.05)  # the notifier retries at once: do not spin

    def axes_out_of_closed_loop(self) -> bool:
        """Both axes' latest heartbeats say they left closed loop (torque 0)."""
        return all(s != codec.CLOSED_LOOP_CONTROL for s in self.axis_state)


def _node_cmd(name: str, opts: RunOptions, iface: str, chan: str, out: Path) -> list[str]:
    cmd = [sys.executable, "-m", "hil", name, "--interface", iface, "--channel", chan]
    cmd += ["--clock", opts.clock, "--seed", str(opts.seed), "--scenario", opts.scenario]
    if opts.period is not None:
        cmd += ["--period", f"{opts.period}"]
    if opts.config:
        cmd += ["--config", opts.config]
    cmd += ["--summary", str(out / f"{name}.json")]
    if name == "emulator":
        cmd += ["--truth-out", str(out / "truth.npz"), "--idle-exit", "10"]
        if opts.emulator_faults:
            cmd += ["--faults", opts.emulator_faults]
        cmd += list(opts.extra_emulator)
    else:
        cmd += ["--mode", opts.mode, "--seconds", f"{opts.seconds}"]
        if opts.recording:
            cmd += ["--steps-out", str(out / "steps.npz")]
        if opts.clock == "realtime":
            cmd += ["--timing-out", str(out / "timing.npz")]
        if opts.faults:
            cmd += ["--faults", opts.faults]
        cmd += list(opts.extra_controller)
    return cmd


def _child_env() -> dict[str, str]:
    """This checkout first on the path, unbuffered output, and tied to this process:
    SIGTERM (a node's safe stop) when the launcher dies, even by SIGKILL."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (
        os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else ""
    )
    env["PYTHONUNBUFFERED"] = "1"
    return lifeline.child_env(env, signal.SIGTERM)


def _spawn(cmd: list[str], log_path: Path) -> subprocess.Popen[bytes]:
    env = _child_env()
    fh = open(log_path, "wb")  # noqa: SIM115 - handed to the child, closed by the OS
    # Own process group: a Ctrl-C at the terminal reaches the launcher only, which then
    # stops the nodes in order (the controller first, while the drives can still
    # acknowledge IDLE) instead of every process at once.
    return subprocess.Popen(
        cmd, stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=os.getcwd(), process_group=0
    )


def _embedded_kind(opts: RunOptions) -> str | None:
    """The bus server the launcher starts itself (``"dualcan"`` or ``"remote"``), if any."""
    if opts.channel is None and opts.interface in (None, RELAY, "remote"):
        return opts.interface or RELAY
    return None


def _start_bus_process(
    out: Path, kind: str, timeout: float = 20.0
) -> tuple[subprocess.Popen[bytes], str, Path | None]:
    """``dualcan bus`` as a child; returns it, the channel it printed (socket path or URL)
    and the private socket directory to remove afterwards (relay only)."""
    sockdir: Path | None = None
    cmd = [sys.executable, "-m", "hil", "bus"]
    if kind == RELAY:  # a private 0700 directory: only this user joins this run's bus
        sockdir = Path(tempfile.mkdtemp(prefix="dualcan-run-"))
        cmd += ["--interface", RELAY, "--channel", str(sockdir / "bus.sock")]
        cmd += ["--log", str(out / "can.log")]
    else:
        cmd += ["--interface", "remote", "--port", "0"]
    p = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=open(out / "bus.out", "wb"),  # noqa: SIM115
        env=_child_env(), process_group=0,
    )  # fmt: skip
    assert p.stdout is not None
    want = b"ws://" if kind == "remote" else str(sockdir).encode()
    t_end = time.monotonic() + timeout
    line = b""
    while time.monotonic() < t_end:
        line = p.stdout.readline()
        if line.startswith(want) or not line:
            break
    if not line.startswith(want):
        _terminate(p, 2.0)
        if sockdir is not None:
            shutil.rmtree(sockdir, ignore_errors=True)
        raise RuntimeError(f"the bus server did not start (see {out / 'bus.out'})")
    stdout = p.stdout

    def drain() -> None:  # never let a full pipe block the server
        for _ in iter(stdout.readline, b""):
            pass

    threading.Thread(target=drain, name="bus-stdout", daemon=True).start()
    return p, line.decode().strip(), sockdir


#: the frames the launcher itself follows (progress, the axes' safe stop)
_PROGRESS_IDS = (codec.ID_CONTROLLER_STATUS, codec.ID_HEARTBEAT_RIGHT, codec.ID_HEARTBEAT_LEFT)


@dataclass
class _RunBus:
    """The run's bus as the launcher holds it: what the nodes are told to open, the
    launcher's own client, the log writer (None when the relay writes ``can.log``)."""

    interface: str
    channel: str
    log_bus: can.BusABC
    writer: can.CanutilsLogWriter | None = None
    process: subprocess.Popen[bytes] | None = None
    thread_server: Any = None
    sockdir: Path | None = None

    def close(self) -> None:
        if self.thread_server is not None:
            self.thread_server.stop()
        if self.process is not None:
            _terminate(self.process, 3.0)
        if self.sockdir is not None:
            shutil.rmtree(self.sockdir, ignore_errors=True)


def _open_run_bus(opts: RunOptions, out: Path) -> _RunBus:
    """Start the embedded bus if the options ask for it, and join it."""
    kind = _embedded_kind(opts)
    log_path = out / "can.log"
    progress_only = codec.acceptance_filters(list(_PROGRESS_IDS))

    def writer(iface: str, chan: str) -> can.CanutilsLogWriter:
        return can.CanutilsLogWriter(str(log_path), channel=log_channel(iface, chan))

    if kind is not None and opts.bus_process:
        proc, chan, sockdir = _start_bus_process(out, kind)
        if kind == RELAY:  # the relay writes can.log; we follow only the progress frames
            return _RunBus(kind, chan, open_bus(RELAY, chan, can_filters=progress_only),
                           process=proc, sockdir=sockdir)  # fmt: skip
        return _RunBus(kind, chan, open_bus("remote", chan), writer(kind, chan), process=proc)
    if kind == RELAY:  # in a thread of this process
        from protocol.relay import Relay

        sockdir = Path(tempfile.mkdtemp(prefix="dualcan-run-"))
        path = sockdir / "bus.sock"
        relay = Relay(path, log_path=log_path, log_channel=log_channel(RELAY, str(path)))
        chan = str(relay.start().path)
        return _RunBus(kind, chan, open_bus(RELAY, chan, can_filters=progress_only),
                       thread_server=relay, sockdir=sockdir)  # fmt: skip
    if kind == "remote":
        from protocol.remote import EmbeddedBusServer

        server = EmbeddedBusServer(port=0, channel=f"dualcan-{os.getpid()}")
        url = server.start()
        log_bus = can.Bus(interface="virtual", channel=server.channel)
        return _RunBus(kind, url, log_bus, writer(kind, url), thread_server=server)
    iface, chan, _src = resolve_bus(opts.interface, opts.channel)
    return _RunBus(iface, str(chan or ""), open_bus(iface, chan), writer(iface, str(chan or "")))


def _start_live(
    opts: RunOptions, iface: str, chan: str, out: Path
) -> subprocess.Popen[bytes] | None:
    """The live view (``--live``) on the run's bus, before the nodes start."""
    if opts.live is None:
        return None
    from hil.recording.live import start_live

    args = ["--clock", opts.clock, "--scenario", opts.scenario, "--seconds", f"{opts.seconds}"]
    if opts.period is not None:
        args += ["--period", f"{opts.period}"]
    if opts.config:
        args += ["--config", opts.config]
    try:
        p, url = start_live(iface, chan, opts.live, args, out / "live.out")
    except (RuntimeError, OSError) as exc:  # the run goes on without it
        print(f"dualcan run: no live view: {exc}", file=sys.stderr, flush=True)
        return None
    print(f"live view: {url} (Foxglove: open connection, Foxglove WebSocket)", flush=True)
    return p


def _import_plots() -> None:
    with contextlib.suppress(Exception):  # an import error shows where the plot is made
        import hil.plots  # noqa: F401


def _describe(p: subprocess.Popen[bytes] | None) -> tuple[int | None, str | None]:
    if p is None or p.returncode is None:
        return None, None
    rc = p.returncode
    if rc < 0:
        return rc, signal.Signals(-rc).name
    return rc, None


def _terminate(p: subprocess.Popen[bytes], grace: float) -> None:
    if p.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            p.send_signal(signal.SIGTERM)
        try:
            p.wait(grace)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
        return data if isinstance(data, dict) else None
    except (OSError, ValueError):
        return None


def _tail(path: Path, n: int = 6) -> list[str]:
    try:
        return path.read_text(errors="replace").splitlines()[-n:]
    except OSError:
        return []


def log_frames(path: Path) -> dict[str, Any]:
    """Frame counts by kind (:func:`hil.framenames.frame_name`) and the torque sequence
    per axis, from a candump log.

    The lines python-can's ``CanutilsLogWriter`` and the relay write are read directly
    (a 180-s run has ~26 000: ``can.LogReader`` takes most of a second for them); any
    other line makes the whole file be read again by ``can.LogReader``, the reference."""
    try:
        return _tally(_kind_of_line(line) for line in _lines(path))
    except (ValueError, IndexError):
        return _tally(
            (codec.classify_message(m), frame_name(m), bytes(m.data))
            for m in can.LogReader(str(path))
        )


def _lines(path: Path) -> Iterator[str]:
    with open(path, encoding="ascii") as f:
        for line in f:
            if line.strip():
                yield line


def _kind_of_line(line: str) -> tuple[int, str, bytes]:
    """``(kind, name, payload)`` of one candump line, as ``codec.classify_message`` and
    ``frame_name`` say of the message ``can.LogReader`` makes of it."""
    ident, _, data = line.split()[2].partition("#")
    if data[:1] == "#":  # CAN FD: flags digit, then the payload
        data = data[2:]
    classify = codec.DEFAULT_CLASSIFIER.classify
    if len(ident) > 3:  # extended or error frame
        return codec.UNKNOWN, codec.kind_name(codec.UNKNOWN), b""
    if data[:1] in ("R", "r"):
        rtr = RTR_NAMES.get(classify(int(ident, 16), codec.FRAME_LEN))
        return codec.UNKNOWN, rtr or codec.kind_name(codec.UNKNOWN), b""
    payload = bytes.fromhex(data)
    kind = classify(int(ident, 16), len(payload))
    return kind, codec.kind_name(kind), payload


def _tally(frames: Iterable[tuple[int, str, bytes]]) -> dict[str, Any]:
    counts: dict[str, int] = {}
    torques: tuple[list[float], list[float]] = ([], [])
    n = 0
    for kind, name, data in frames:
        n += 1
        counts[name] = counts.get(name, 0) + 1
        if kind in (codec.TORQUE_RIGHT, codec.TORQUE_LEFT):
            t = codec.decode_input_torque(data)
            if t is not None:
                torques[kind & 1].append(t)
    return {"total": n, "by_kind": counts, "torques": torques}


def reference_path(sc: Any, n_steps: int) -> np.ndarray:
    """(x_r, y_r) of the virtual vehicle at k·T, k = 0 … n−1, shape (n, 2) [m]."""
    ref = Reference(sc.reference)
    rk = np.zeros(5)
    xy = np.empty((n_steps, 2))
    for k in range(n_steps):
        ref.sample(k * sc.T, rk)
        xy[k] = rk[:2]
    return xy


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
    bus = _open_run_bus(opts, out)
    iface, chan, log_bus, writer = bus.interface, bus.channel, bus.log_bus, bus.writer
    progress = _Progress()
    listeners: list[can.Listener] = [progress] if writer is None else [writer, progress]
    notifier = can.Notifier(log_bus, listeners, timeout=0.1)
    stop_flush = threading.Event()

    def flusher() -> None:
        while writer is not None and not stop_flush.wait(0.5):
            with contextlib.suppress(Exception):
                writer.file.flush()

    threading.Thread(target=flusher, name="can-log-flush", daemon=True).start()
    live = _start_live(opts, iface, chan, out)
    emu = _spawn(_node_cmd("emulator", opts, iface, chan, out), out / "emulator.out")
    ctl = _spawn(_node_cmd("controller", opts, iface, chan, out), out / "controller.out")
    plots_imported = False
    limit = opts.timeout or (
        opts.seconds * 1.5 + 60 if opts.clock == "realtime" else opts.seconds * 2 + 60
    )
    interrupted: str | None = signalled()
    died_first: str | None = None
    safety: dict[str, Any] = {}
    kill_child = opts.kill_child
    stall = None
    if opts.stall is not None:
        victim = ctl if opts.stall.target == "controller" else emu
        stall = StallInjector(opts.stall, victim.pid, opts.seconds)
        safety["stalls"] = stall.report()
    bar = None
    if opts.progress:
        from tqdm import tqdm

        bar = tqdm(
            total=n_steps,
            unit="step",
            desc=f"{opts.clock} {opts.mode}",
            file=sys.stderr,
            leave=False,
            disable=None,
        )
    try:
        while True:
            interrupted = interrupted or signalled()
            if ctl.poll() is not None:
                break
            if emu.poll() is not None and died_first is None and not interrupted:
                died_first = "emulator"  # the controller must notice and stop safely
            if interrupted:
                stop_quietly(stall)
                _terminate(ctl, 5.0)
                break
            if time.monotonic() - t_wall0 > limit:
                interrupted = f"timeout after {limit:.0f} s"
                stop_quietly(stall)
                _terminate(ctl, 5.0)
                break
            if not plots_imported and progress.cycle > 0:
                # path.png needs matplotlib at the end: import it while this process only
                # waits, once the nodes have started (not competing with their imports)
                threading.Thread(target=_import_plots, name="import-plots", daemon=True).start()
                plots_imported = True
            if stall is not None and progress.cycle > 0:
                stall.start(time.monotonic())  # once: the loop is running
            if bar is not None:
                bar.n = min(progress.cycle, n_steps)
                bar.refresh()
            status.update(state="running", cycles=progress.cycle, steps=n_steps, out=str(out))
            if kill_child is not None and progress.cycle >= kill_child[1]:
                victim = ctl if kill_child[0] == "controller" else emu
                with contextlib.suppress(ProcessLookupError):
                    victim.send_signal(signal.SIGKILL)
                safety["killed"] = {"process": kill_child[0], "at_cycle": progress.cycle}
                kill_child = None
            time.sleep(0.1 if kill_child is None else 0.01)
        stop_quietly(stall)  # a frozen emulator must answer the safe stop and SIGTERM
        if ctl.returncode is not None and ctl.returncode < 0 and not interrupted:
            died_first = died_first or "controller"
            # nobody commands the drives now: their watchdogs must take them out of
            # closed loop; wait for the heartbeats that say so before stopping them
            t_dead = time.monotonic()
            t_end = t_dead + opts.safe_wait
            while emu.poll() is None and time.monotonic() < t_end:
                if progress.axes_out_of_closed_loop():
                    safety["axes_left_closed_loop_after_s"] = time.monotonic() - t_dead
                    break
                time.sleep(0.01)
            safety["axis_errors"] = list(progress.axis_error)
        _terminate(emu, 5.0)
    finally:
        stop_quietly(stall)  # no child stays frozen, whatever happened
        if stall is not None:
            safety["stalls"] = stall.report()
        if ctl.poll() is None:
            _terminate(ctl, 2.0)
        if emu.poll() is None:
            _terminate(emu, 2.0)
        interrupted = interrupted or signalled()
        if bar is not None:
            bar.close()
        time.sleep(0.1)  # let the last frames reach the logger
        notifier.stop()
        if progress.error is not None:
            safety["can_log_error"] = progress.error  # can.log ends at that moment
        stop_flush.set()
        if writer is not None:
            writer.stop()
        log_bus.shutdown()
        if live is not None:
            _terminate(live, 3.0)
        bus.close()
    wall = time.monotonic() - t_wall0
    code, summary = _finish(opts, out, sc, n_steps, ctl, emu, wall, interrupted, died_first, safety)
    status.update(
        force=True, state="stopped" if summary["ok"] else "fault",
        fault=None if summary["ok"] else f"exit-{code}", cycles=summary["cycles"],
    )  # fmt: skip
    return code, summary


def saturation_summary(ctl: dict[str, Any] | None, emu: dict[str, Any] | None) -> dict[str, Any]:
    """The firmware's saturation and the drives' clamping, from the nodes' summaries."""
    c, e = ctl or {}, emu or {}
    return {
        "torque_limit": c.get("torque_limit"),
        "saturated_steps": c.get("saturated_steps"),
        "max_abs_law_torque": c.get("max_abs_law_torque"),
        "drive_limits": e.get("drive_limits"),
        "clamped_commands": e.get("clamped_commands"),
        "vel_limited_steps": e.get("vel_limited_steps"),
    }


def _finish(
    opts: RunOptions,
    out: Path,
    sc: Any,
    n_steps: int,
    ctl: subprocess.Popen[bytes],
    emu: subprocess.Popen[bytes],
    wall: float,
    interrupted: str | None,
    died_first: str | None,
    safety: dict[str, Any] | None = None,
) -> tuple[int, dict[str, Any]]:
    procs = {}
    for name, p in (("controller", ctl), ("emulator", emu)):
        rc, sig = _describe(p)
        summ = _read_json(out / f"{name}.json")
        reason = (summ or {}).get("reason") or (summ or {}).get("exit_reason")
        if sig:
            reason = f"killed by {sig}" + (f" (after: {reason})" if reason else "")
        procs[name] = ProcessResult(name, p.pid, rc, sig, reason, summ, _tail(out / f"{name}.out"))
    frames = log_frames(out / "can.log")
    c = procs["controller"]
    truth = evaluate_truth(out / "truth.npz", sc, n_steps, c.summary)
    cycles = (c.summary or {}).get("cycles", 0)
    loop_s = (c.summary or {}).get("loop_s")
    ok = c.returncode == 0 and interrupted is None and died_first is None
    fault = None if ok else (c.summary or {}).get("fault") or c.reason or interrupted
    tr, tl = frames["torques"]
    summary: dict[str, Any] = {
        "ok": ok,
        "fault": fault,  #: the controller's fault class, else what ended the run
        "options": asdict(opts),
        "out": str(out),
        "scenario": sc.name,
        "steps": n_steps,
        "cycles": cycles,
        "wall_time_s": wall,
        "steps_per_second": (cycles / loop_s) if loop_s else None,
        "cost": truth["cost"] if truth else None,
        "cost_source": f"truth.npz (float64 true pose) on {truth['grid']}" if truth else None,
        "evaluation": {k: v for k, v in truth.items() if k != "pose"} if truth else None,
        "final_error": truth["final_error"] if truth else None,
        "max_torque": max((abs(t) for t in tr + tl), default=0.0),
        "saturation": saturation_summary(c.summary, procs["emulator"].summary),
        "interrupted": interrupted,
        "died_first": died_first,
        "safety": safety or {},
        "frames": {"total": frames["total"], "by_kind": frames["by_kind"]},
        "processes": {
            k: {
                "pid": v.pid,
                "returncode": v.returncode,
                "signal": v.signal,
                "reason": v.reason,
                "output_tail": v.stderr_tail,
            }
            for k, v in procs.items()
        },
        "controller": c.summary,
        "emulator": procs["emulator"].summary,
    }
    from hil.recording.writer import write_run_recording

    summary["recording"] = (
        write_run_recording(out, sc, opts.clock, n_steps)
        if opts.recording
        else {"written": False, "reason": "--no-mcap"}
    )
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    if truth is not None and len(truth["pose"]):
        from hil.plots import path_title, plot_path

        fault = (c.summary or {}).get("fault") or f"controller exit {c.returncode}"
        why = None if ok else (interrupted or (died_first and f"{died_first} died") or fault)
        plot_path(
            reference_path(sc, n_steps),
            {f"robot ({opts.mode}, over CAN)": truth["pose"][:, :2]},
            out / "path.png",
            title=path_title(f"run {opts.clock}", sc.name, opts.mode, opts.seed,
                             summary["cost"], why, (truth["steps_evaluated"], n_steps)),
            failed=not ok,
            T=sc.T,
        )  # fmt: skip
    return run_exit_code(ok, interrupted), summary


def run_exit_code(ok: bool, interrupted: str | None) -> int:
    """The one contract of the orchestrating commands: 0 ok, 130 stopped by SIGINT or
    SIGTERM, 1 any other failed run (its fault class is in the message and in
    ``summary.json``'s ``fault``; the controller's own exit code is under ``processes``)."""
    if ok:
        return 0
    return INTERRUPTED_EXIT if interrupted in ("SIGINT", "SIGTERM") else int(Fault.RUN_FAILED)
