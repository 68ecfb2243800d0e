"""The bus server behind ``dualcan bus``: the ``[bus]`` table of ``--config``, which
server the options choose (the relay on a Unix socket or python-can-remote on TCP),
the relay served in a thread, and the status file while it serves."""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol.bus import DEFAULT_CHANNEL, DEFAULT_HOST, DEFAULT_PORT, RELAY
from protocol.configtools import ConfigError, from_mapping
from protocol.status import write_status

STATUS_PERIOD = 0.5  #: seconds between status-file writes (the contract: at least 1 Hz)
PROG = "dualcan bus"


@dataclass(frozen=True)
class BusFileConfig:
    """The ``[bus]`` table of ``--config``; command-line flags win over it."""

    host: str = DEFAULT_HOST  #: address to listen on (anything but loopback exposes the robot)
    port: int = DEFAULT_PORT  #: TCP port (0: any free port, printed)
    channel: str = DEFAULT_CHANNEL  #: name of the server's python-can virtual channel
    #: the embedded relay's CAN wire, "125k", "250k", "500k" or "1M" (or in bit/s): frames
    #: serialised by identifier, each for its stuffed length (docs/timing.md); unset: none,
    #: every frame forwarded at once. Read by dualcan run and jitter too (--bitrate wins)
    bitrate: str | int | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"port: expected 0..65535 (0 = a free port), got {self.port!r}")
        if self.bitrate is not None:
            from protocol.busload import parse_bitrate

            try:
                parse_bitrate(self.bitrate)
            except ValueError as exc:
                raise ConfigError(f"bitrate: {exc}") from None


def apply_bus_config(args: argparse.Namespace) -> None:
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
    if getattr(args, "token_file", None) is not None and args.interface != "remote":
        raise ConfigError("--token-file is for --interface remote (the relay's socket is "
                          "user-only: it needs no token)")  # fmt: skip
    if args.log is not None and args.interface != RELAY:
        raise ConfigError(f"--log is for --interface {RELAY} (with remote, log with a client: "
                          "python -m can.logger -i remote -c URL)")  # fmt: skip
    if args.interface == RELAY and args.channel is None and "channel" not in table:
        from protocol.bus import default_channel

        args.channel = default_channel()
    for name in ("host", "port", "channel"):
        if getattr(args, name) is None:
            setattr(args, name, getattr(cfg, name))
    _apply_bitrate(args, cfg)


def _apply_bitrate(args: argparse.Namespace, cfg: BusFileConfig) -> None:
    """``--bitrate`` (else ``[bus] bitrate``) and ``--load-file``: the relay's wire only."""
    from protocol.busload import parse_bitrate

    if args.bitrate is None and cfg.bitrate is not None:
        args.bitrate = parse_bitrate(cfg.bitrate)
    if args.interface != RELAY and (args.bitrate is not None or args.load_file is not None):
        raise ConfigError(f"--bitrate and --load-file are for --interface {RELAY} (the relay "
                          "models the wire; python-can-remote forwards at once)")  # fmt: skip
    if args.load_file is not None and args.bitrate is None:
        raise ConfigError("--load-file needs --bitrate (it is the report of the modelled wire)")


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


def exposure_warning(args: argparse.Namespace) -> str | None:
    """The warning for a python-can-remote server listening beyond loopback, if it does."""
    if args.interface == "remote" and args.host not in ("127.0.0.1", "localhost", "::1") \
            and not args.host.startswith("127."):  # fmt: skip
        return (
            f"{PROG}: warning: listening on {args.host}: anyone who can reach port "
            f"{args.port} and has the token can send frames to the robot, and the token "
            "crosses the network in the clear (ws://, no TLS)"
        )
    return None


class RelayServer:
    """The relay served in a thread, with the few members ``dualcan bus`` uses."""

    def __init__(
        self,
        path: str,
        log: Path | None,
        bitrate: int | None = None,
        load_file: Path | None = None,
        direct: bool = True,
    ) -> None:
        from protocol.relay import Relay

        # the log's channel field is the bus used, one token (as hil.framenames.log_channel,
        # which would import python-can into this process)
        kw: dict[str, Any] = {"log_path": log, "log_channel": "".join(path.split()) or RELAY}
        if bitrate is None:
            self.relay = Relay(path, direct=direct, **kw)
        else:
            from protocol.arbitration import ArbitratedRelay

            self.relay = ArbitratedRelay(path, bitrate, **kw)
        self.load_file = load_file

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
        print(f"dualcan bus: {r.frames} frames, {r.forwarded} of them relayed (the rest sent "
              f"client to client); {r.connections_total} clients, {r.rejected} disconnected "
              f"for invalid records; {r.dropped_total} frames lost to full receive buffers "
              f"of the relay's; clients left: {r.left}", file=sys.stderr)  # fmt: skip
        if r.log_lost or r.log_corrupt:
            print(f"dualcan bus: warning: {r.log_lost} frames missing from the log (its pipe "
                  f"was full), {r.log_corrupt} malformed log records", file=sys.stderr)  # fmt: skip
        wire = getattr(r, "wire", None)
        if wire is not None:
            self._report_load(wire.report())

    def _report_load(self, doc: dict[str, Any]) -> None:
        """The wire's load said on stderr and written to ``--load-file``."""
        from hil.bitrate import load_line, write_load

        print(f"dualcan bus: {load_line(doc)}", file=sys.stderr)
        if self.load_file is not None:
            why = write_load(doc, self.load_file)
            if why is not None:
                print(f"{PROG}: warning: {why}", file=sys.stderr)


def bus_server(args: argparse.Namespace) -> Any:
    """The server the options name (not started): the relay, or python-can-remote's."""
    if args.interface == RELAY:
        return RelayServer(
            args.channel,
            args.log,
            args.bitrate,
            args.load_file,
            not getattr(args, "no_direct", False),
        )
    from protocol.remoteserver import EmbeddedBusServer

    return EmbeddedBusServer(
        args.host, args.port, args.channel, token_file=getattr(args, "token_file", None)
    )


def _write_status(path: Path, status: dict[str, Any]) -> None:
    write_status(path, **status)  # atomic: a reader never sees a half-written file


class BusStatus:
    """The status file of a serving bus (``--status-file``; none: nothing written)."""

    def __init__(self, args: argparse.Namespace, url: str, server: Any) -> None:
        self.path: Path | None = args.status_file
        self.args, self.url, self.server = args, url, server
        self.warned = False

    def begin(self) -> bool:
        """The first write ('starting'); False (said on stderr) if the file cannot be."""
        if self.path is None:
            return True
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            _write_status(self.path, {"node": "bus", "state": "starting", "url": self.url})
        except OSError as exc:
            print(f"{PROG}: error: cannot write status file {self.path}: {exc}",
                  file=sys.stderr)  # fmt: skip
            return False
        return True

    def write(self, state: str) -> None:
        """The state, the clients, the time; a failed write is warned about once."""
        if self.path is None:
            return
        doc = {
            "node": "bus",
            "state": state,
            "interface": self.args.interface,
            "url": self.url,
            "clients": self.server.clients,
            "time": time.time(),
            "pid": os.getpid(),
            "channel": self.args.channel,
        }
        token_file = getattr(self.server, "token_file", None)
        if token_file is not None:  # where the token is (this file is 0644: never the token)
            doc["token_file"] = str(token_file)
        try:
            _write_status(self.path, doc)
        except OSError as exc:
            if not self.warned:
                print(f"{PROG}: warning: cannot write {self.path}: {exc}", file=sys.stderr)
                self.warned = True
