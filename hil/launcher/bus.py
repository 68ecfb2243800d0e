"""The run's bus as the launcher holds it: the embedded relay or python-can-remote
server (its own process, or a thread here) or the bus given, the launcher's own client
on it, and ``can.log`` (written by the relay, else by a logger client here)."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from hil import lifeline
from hil.bitrate import LOAD_FILE, write_load
from hil.framenames import log_channel
from hil.launcher.options import RunOptions
from hil.launcher.processes import child_env, terminate
from protocol import framekinds, frametable
from protocol.bus import RELAY, open_bus, resolve_bus


def embedded_kind(opts: RunOptions) -> str | None:
    """The bus server the launcher starts itself (``"dualcan"`` or ``"remote"``), if any."""
    if opts.channel is None and opts.interface in (None, RELAY, "remote"):
        return opts.interface or RELAY
    return None


def start_bus_process(
    out: Path,
    kind: str,
    timeout: float = 20.0,
    bitrate: int | None = None,
    direct: bool = True,
) -> tuple[subprocess.Popen[bytes], str, Path | None]:
    """``dualcan bus`` as a child; returns it, the channel it printed (socket path or URL)
    and the private socket directory to remove afterwards (relay only). ``bitrate``:
    the relay's wire, its report in ``bus_load.json``; ``direct``: whether the relay grants
    direct delivery."""
    sockdir: Path | None = None
    cmd = [sys.executable, "-m", "hil", "bus"]
    if kind == RELAY:  # a private 0700 directory: only this user joins this run's bus
        sockdir = Path(tempfile.mkdtemp(prefix="dualcan-run-"))
        cmd += ["--interface", RELAY, "--channel", str(sockdir / "bus.sock"), "--remove-dir"]
        cmd += ["--log", str(out / "can.log")]
        if bitrate is not None:
            cmd += ["--bitrate", str(bitrate), "--load-file", str(out / LOAD_FILE)]
        if not direct:
            cmd += ["--no-direct"]
    else:
        cmd += ["--interface", "remote", "--port", "0"]
    cmd += ["--linger", f"{lifeline.BUS_LINGER:g}"]  # it outlives a killed launcher's nodes
    p = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=open(out / "bus.out", "wb"),  # noqa: SIM115
        env=child_env(), process_group=0,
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
        terminate(p, 2.0)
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
PROGRESS_IDS = (
    frametable.ID_CONTROLLER_STATUS,
    frametable.ID_HEARTBEAT_RIGHT,
    frametable.ID_HEARTBEAT_LEFT,
)
#: the launcher's follower receives with this timeout, and sees a stop within it [s]
FOLLOW_TIMEOUT = 0.02
#: when the relay writes can.log, the launcher reads its progress frames this often [s]
POLL_PERIOD = 0.02


@dataclass
class RunBus:
    """The run's bus as the launcher holds it: what the nodes are told to open, the
    launcher's own client, the log writer (None when the relay writes ``can.log``)."""

    interface: str
    channel: str
    log_bus: can.BusABC
    writer: can.CanutilsLogWriter | None = None
    process: subprocess.Popen[bytes] | None = None
    thread_server: Any = None
    sockdir: Path | None = None
    notifier: can.Notifier | None = None
    #: stops the follower's helper thread (the log flusher, or the timer reads)
    stop_thread: threading.Event | None = None
    poller: threading.Thread | None = None

    def follow(self, progress: can.Listener) -> None:
        """Hand every frame of the launcher's client to ``progress`` (and to the log
        writer, if it writes ``can.log``: flushed every half second)."""
        writer = self.writer
        if writer is None:
            self._poll(progress)
            return
        listeners: list[can.Listener] = [writer, progress]
        # its thread sees the stop flag between receives: after the nodes' last frame
        # stop_following waits out one receive (FOLLOW_TIMEOUT)
        self.notifier = can.Notifier(self.log_bus, listeners, timeout=FOLLOW_TIMEOUT)
        stop_flush = self.stop_thread = threading.Event()

        def flusher() -> None:
            while not stop_flush.wait(0.5):
                with contextlib.suppress(Exception):
                    writer.file.flush()

        threading.Thread(target=flusher, name="can-log-flush", daemon=True).start()

    def _poll(self, progress: can.Listener) -> None:
        """The relay writes can.log; the launcher follows only the progress frames, so it
        reads them every ``POLL_PERIOD`` instead of waiting on its socket: a frame sent
        to a client that sleeps on a timer wakes no one, where one to a client blocked
        in ``recv`` wakes it (a thread switch on the run's cores, ~1.5 frames a step)."""
        bus, stop = self.log_bus, threading.Event()
        self.stop_thread = stop

        def poll() -> None:
            last = False
            while not last:
                last = stop.wait(POLL_PERIOD)  # after the stop: one more read to the end
                try:
                    while (msg := bus.recv(0.0)) is not None:
                        progress.on_message_received(msg)
                except Exception as exc:  # the bus failed: the listener keeps it (once)
                    progress.on_error(exc)

        self.poller = threading.Thread(target=poll, name="follow-progress", daemon=True)
        self.poller.start()

    def stop_following(self) -> None:
        """The listeners and the writer stopped, the launcher's client shut down."""
        if self.notifier is not None:
            self.notifier.stop()
        if self.stop_thread is not None:
            self.stop_thread.set()
        if self.poller is not None:
            self.poller.join()
        if self.writer is not None:
            self.writer.stop()
        self.log_bus.shutdown()

    def close(self, out: Path | None = None) -> None:
        """Stop the bus; a wire served here leaves its report in ``out``/bus_load.json."""
        if self.thread_server is not None:
            self.thread_server.stop()
            wire = getattr(self.thread_server, "wire", None)
            if wire is not None and out is not None:
                write_load(wire.report(), out / LOAD_FILE)
        if self.process is not None:
            terminate(self.process, 3.0)
        if self.sockdir is not None:
            shutil.rmtree(self.sockdir, ignore_errors=True)


def open_run_bus(opts: RunOptions, out: Path) -> RunBus:
    """Start the embedded bus if the options ask for it, and join it."""
    kind = embedded_kind(opts)
    if opts.bitrate is not None and kind != RELAY:  # the CLI said so (check_bitrate_bus)
        raise ValueError("a bit rate is the embedded relay bus's")
    log_path = out / "can.log"
    progress_only = framekinds.acceptance_filters(list(PROGRESS_IDS))

    def writer(iface: str, chan: str) -> can.CanutilsLogWriter:
        return can.CanutilsLogWriter(str(log_path), channel=log_channel(iface, chan))

    if kind is not None and opts.bus_process:
        proc, chan, sockdir = start_bus_process(out, kind, bitrate=opts.bitrate, direct=opts.direct)
        if kind == RELAY:  # the relay writes can.log; we follow only the progress frames
            return RunBus(kind, chan, open_bus(RELAY, chan, can_filters=progress_only),
                          process=proc, sockdir=sockdir)  # fmt: skip
        return RunBus(kind, chan, open_bus("remote", chan), writer(kind, chan), process=proc)
    if kind == RELAY:  # in a thread of this process
        sockdir = Path(tempfile.mkdtemp(prefix="dualcan-run-"))
        path = sockdir / "bus.sock"
        relay = _thread_relay(path, log_path, opts.bitrate, opts.direct)
        chan = str(relay.start().path)
        return RunBus(kind, chan, open_bus(RELAY, chan, can_filters=progress_only),
                      thread_server=relay, sockdir=sockdir)  # fmt: skip
    if kind == "remote":
        from protocol.remoteserver import EmbeddedBusServer

        server = EmbeddedBusServer(port=0, channel=f"dualcan-{os.getpid()}")
        url = server.start()
        log_bus = can.Bus(interface="virtual", channel=server.channel)
        return RunBus(kind, url, log_bus, writer(kind, url), thread_server=server)
    iface, chan, _src = resolve_bus(opts.interface, opts.channel)
    return RunBus(iface, str(chan or ""), open_bus(iface, chan), writer(iface, str(chan or "")))


def _thread_relay(path: Path, log_path: Path, bitrate: int | None, direct: bool = True) -> Any:
    """The relay to serve in a thread here, with the wire of ``bitrate`` if given."""
    from protocol.relay import Relay

    kw: dict[str, Any] = {"log_path": log_path, "log_channel": log_channel(RELAY, str(path))}
    if bitrate is None:
        return Relay(path, direct=direct, **kw)
    from protocol.arbitration import ArbitratedRelay

    return ArbitratedRelay(path, bitrate, **kw)
