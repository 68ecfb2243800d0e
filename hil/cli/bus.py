"""``dualcan bus``: run the embedded default CAN bus.

By default the relay bus (:mod:`protocol.relay`) on a Unix socket only this user can
open; nodes join it with ``interface="dualcan"`` and the printed socket path (the
default path needs no option at all). ``--log FILE`` has the relay write the bus's CAN
log itself. ``--interface remote`` (implied by ``--host``/``--port``) runs
python-can-remote's server relaying a python-can ``virtual`` bus on 127.0.0.1 instead,
for its browser view and for other machines or containers. Prints the socket path or
URL as one line on stdout, then serves until SIGTERM/SIGINT (exit 0).
``--measure SECONDS`` instead measures the round-trip latency through it and exits.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

from protocol.bus import DEFAULT_CHANNEL, DEFAULT_HOST, DEFAULT_PORT, RELAY, BusOpenError
from protocol.configtools import ConfigError, from_mapping
from protocol.status import write_status

STATUS_PERIOD = 0.5  #: seconds between status-file writes (the contract: at least 1 Hz)


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0..65535 (0 = a free port), got {value}")
    return value


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not 0 < value < 1e6:
        raise argparse.ArgumentTypeError(f"seconds must be > 0, got {text}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="TOML with a [bus] table: host, port, channel (docs/config.md; default: none)",
    )
    parser.add_argument(
        "--interface",
        "-i",
        default=None,
        help=f"which bus server: {RELAY} (the relay on a Unix socket) or remote "
        f"(python-can-remote on TCP) (default: {RELAY}, remote if --host/--port are given)",
    )
    parser.add_argument(
        "--log",
        type=Path,
        metavar="FILE",
        help=f"with {RELAY}: write every frame to FILE (candump -L lines, flushed every 0.5 s; "
        "default: no log)",
    )
    parser.add_argument(
        "--host",
        default=None,
        help=f"address to listen on (default: {DEFAULT_HOST}). WARNING: anything but a loopback "
        "address exposes the bus, and so the robot's motors, to everyone who can reach "
        "the port: there is no authentication",
    )
    parser.add_argument(
        "--port",
        type=_port,
        default=None,
        help=f"TCP port (default: {DEFAULT_PORT}; 0 = any free port, see the printed URL)",
    )
    parser.add_argument(
        "--channel",
        default=None,
        help=f"{RELAY}: the socket path (default: $DUALCAN_BUS, else "
        "$XDG_RUNTIME_DIR/dualcan/bus.sock or /tmp/dualcan-UID/bus.sock); remote: the "
        f"server's python-can virtual channel (default: {DEFAULT_CHANNEL})",
    )
    parser.add_argument(
        "--status-file",
        type=Path,
        metavar="PATH",
        help="write JSON {node, state, url, clients, time} here at least once per second "
        "(for healthchecks); state 'stopped' on exit (default: none)",
    )
    parser.add_argument(
        "--measure",
        type=_seconds,
        metavar="SECONDS",
        help="measure round-trip latency through the bus for SECONDS (two client "
        "processes ping-pong frames), print median/p99/max in µs, then exit (default: serve "
        "until stopped)",
    )
    parser.add_argument(
        "--burst",
        type=int,
        choices=range(1, 9),
        default=1,
        metavar="N",
        help="with --measure: frames per ping and per pong (2 = one lockstep cycle: two "
        "torque frames out, two encoder frames back; default: %(default)s)",
    )


def _write_status(path: Path, status: dict[str, Any]) -> None:
    write_status(path, **status)  # atomic: a reader never sees a half-written file


@dataclass(frozen=True)
class BusFileConfig:
    """The ``[bus]`` table of ``--config``; command-line flags win over it."""

    host: str = DEFAULT_HOST  #: address to listen on (anything but loopback exposes the robot)
    port: int = DEFAULT_PORT  #: TCP port (0: any free port, printed)
    channel: str = DEFAULT_CHANNEL  #: name of the server's python-can virtual channel

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"port: expected 0..65535 (0 = a free port), got {self.port!r}")


def _apply_config(args: argparse.Namespace) -> None:
    """Fill options not given on the command line from the file's ``[bus]`` table."""
    table: dict[str, Any] = {}
    if args.config:  # (the run configuration imports the scenario: numpy and more)
        from hil.runconfig import load_run_config, load_table

        load_run_config(args.config)  # every table of the file is checked
        table = load_table(args.config, "bus")
    cfg = from_mapping(BusFileConfig, table, "bus")
    tcp = any(getattr(args, k) is not None for k in ("host", "port")) or bool(
        {"host", "port"} & set(table)
    )
    if args.interface is None:
        args.interface = "remote" if tcp else RELAY
    elif args.interface == RELAY and tcp:
        raise ConfigError(f"--host/--port are for --interface remote (the {RELAY} relay is a "
                          "Unix socket: give its path with --channel)")  # fmt: skip
    _check_served(args.interface, args.channel)
    if args.log is not None and args.interface != RELAY:
        raise ConfigError(f"--log is for --interface {RELAY} (with remote, log with a client: "
                          "python -m can.logger -i remote -c URL)")  # fmt: skip
    if args.interface == RELAY and args.channel is None and "channel" not in table:
        from protocol.bus import default_channel

        args.channel = default_channel()
    for name in ("host", "port", "channel"):
        if getattr(args, name) is None:
            setattr(args, name, getattr(cfg, name))


def _check_served(interface: str, channel: str | None) -> None:
    """Only the relay and python-can-remote have a server; say why anything else has none."""
    if interface in (RELAY, "remote"):
        return
    import can

    if interface not in can.VALID_INTERFACES:
        raise ConfigError(f"unknown CAN interface {interface!r} for a bus server "
                          f"(dualcan bus serves: {RELAY}, remote)")  # fmt: skip
    why = f"dualcan bus serves only {RELAY} or remote: a {interface} bus needs no server"
    if interface == "socketcan" and channel and not Path("/sys/class/net", channel).exists():
        why = f"CAN network device {channel!r} does not exist; and {why}"
    raise ConfigError(why)


class _RelayServer:
    """The relay served in a thread, with the few members ``run`` uses."""

    def __init__(self, path: str, log: Path | None) -> None:
        from protocol.relay import Relay

        # the log's channel field is the bus used, one token (as hil.framenames.log_channel,
        # which would import python-can into this process)
        self.relay = Relay(path, log_path=log, log_channel="".join(path.split()) or RELAY)

    @property
    def clients(self) -> int:
        return self.relay.clients

    def start(self) -> str:
        self.relay.start()
        print(f"dualcan bus: relay bus on {self.relay.path} (python-can: -i {RELAY} -c PATH)",
              file=sys.stderr, flush=True)  # fmt: skip
        return str(self.relay.path)

    def stop(self) -> None:
        self.relay.stop()
        r = self.relay
        print(f"dualcan bus: relayed {r.frames} frames; {r.connections_total} clients, "
              f"{r.rejected} disconnected for invalid records; {r.dropped_total} frames lost "
              f"to full receive buffers; clients left: {r.left}", file=sys.stderr)  # fmt: skip


def run(args: argparse.Namespace) -> int:
    _apply_config(args)
    prog = "dualcan bus"
    if args.interface == "remote" and args.host not in ("127.0.0.1", "localhost", "::1") \
            and not args.host.startswith("127."):  # fmt: skip
        print(
            f"{prog}: warning: listening on {args.host}: anyone who can reach port "
            f"{args.port} can send frames to the robot (no authentication)",
            file=sys.stderr,
        )
    server: Any
    try:
        if args.interface == RELAY:
            server = _RelayServer(args.channel, args.log)
        else:
            from protocol.remote import EmbeddedBusServer

            server = EmbeddedBusServer(args.host, args.port, args.channel)
        url = server.start()
    except BusOpenError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2

    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    status_file: Path | None = args.status_file
    status_warned = False

    def status(state: str) -> None:
        nonlocal status_warned
        if status_file is None:
            return
        doc = {
            "node": "bus",
            "state": state,
            "interface": args.interface,
            "url": url,
            "clients": server.clients,
            "time": time.time(),
            "pid": os.getpid(),
            "channel": args.channel,
        }
        try:
            _write_status(status_file, doc)
        except OSError as exc:
            if not status_warned:
                print(f"{prog}: warning: cannot write {status_file}: {exc}", file=sys.stderr)
                status_warned = True

    try:
        if status_file is not None:
            try:
                status_file.parent.mkdir(parents=True, exist_ok=True)
                _write_status(status_file, {"node": "bus", "state": "starting", "url": url})
            except OSError as exc:
                print(f"{prog}: error: cannot write status file {status_file}: {exc}",
                      file=sys.stderr)  # fmt: skip
                return 2
        status("running")
        print(url, flush=True)
        if args.measure is not None:
            return _measure(url, args, stop, lambda: status("running"))
        while not stop.wait(STATUS_PERIOD):
            status("running")
        return 0
    finally:
        server.stop()
        status("stopped")
        for s, h in old.items():
            signal.signal(s, h)


def _measure(
    url: str, args: argparse.Namespace, stop: threading.Event, tick: Callable[[], object]
) -> int:
    from hil.timing.buslatency import measure_detached

    try:
        st = measure_detached(url, args.measure, args.burst, stop=stop, tick=tick)
    except RuntimeError as exc:
        print(f"dualcan bus: error: {exc}", file=sys.stderr)
        return 1
    if st is None:
        print("dualcan bus: measurement interrupted", file=sys.stderr)
        return 0
    print(
        f"round trip through {url} (burst {args.burst}, {args.measure:g} s, n={st.n}, "
        f"lost={st.lost}): median {st.median_us:.0f} us, p99 {st.p99_us:.0f} us, "
        f"max {st.max_us:.0f} us",
        flush=True,
    )
    return 0 if st.lost == 0 else 1
