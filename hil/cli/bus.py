"""``dualcan bus``: run the embedded default CAN bus.

By default the relay bus (:mod:`protocol.relay`) on a Unix socket only this user can
open; nodes join it with ``interface="dualcan"`` and the printed socket path (the
default path needs no option at all). ``--log FILE`` has the relay write the bus's CAN
log itself. ``--interface remote`` (implied by ``--host``/``--port``) runs
python-can-remote's server relaying a python-can ``virtual`` bus on 127.0.0.1 instead,
for its browser view and for other machines or containers. Prints the socket path or
URL as one line on stdout, then serves until SIGTERM/SIGINT (exit 0); with
``--linger S`` a SIGTERM lets the clients finish first (at most S seconds: what
``dualcan run`` uses so that its nodes' safe stop is still relayed after its death).
``--measure SECONDS`` instead measures the round-trip latency through it and exits.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType

from hil import lifeline
from hil.busnode import STATUS_PERIOD, BusStatus, apply_bus_config, bus_server, exposure_warning
from hil.cliargs import (
    add_bitrate_argument,
    add_config_argument,
    add_direct_argument,
    number_of_seconds,
)
from protocol.bus import DEFAULT_CHANNEL, DEFAULT_HOST, DEFAULT_PORT, RELAY, BusOpenError


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0..65535 (0 = a free port), got {value}")
    return value


def _seconds(text: str) -> float:
    value = number_of_seconds(text)
    if not 0 < value < 1e6:
        raise argparse.ArgumentTypeError(f"seconds must be > 0, got {text}")
    return value


def _linger(text: str) -> float:
    value = number_of_seconds(text)
    if not 0 <= value <= 60:
        raise argparse.ArgumentTypeError(f"linger must be 0..60 s, got {text}")
    return value


# long because one add_argument per option, in --help order
def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_argument(
        parser,
        "TOML with a [bus] table: host, port, channel, bitrate (docs/config.md; default: none)",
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
    add_bitrate_argument(parser)
    add_direct_argument(parser)
    parser.add_argument(
        "--load-file",
        type=Path,
        metavar="FILE",
        help="with --bitrate: on exit write the wire's load (JSON: bit rate, busy time, load, "
        "frames and bits per id, waits for the bus) to FILE (default: only said on stderr)",
    )
    parser.add_argument(
        "--host",
        default=None,
        help=f"address to listen on (default: {DEFAULT_HOST}). WARNING: anything but a loopback "
        "address exposes the bus, and so the robot's motors, to everyone who can reach "
        "the port and has the token (sent in the clear: ws://, no TLS)",
    )
    parser.add_argument(
        "--port",
        type=_port,
        default=None,
        help=f"TCP port (default: {DEFAULT_PORT}; 0 = any free port, see the printed URL)",
    )
    parser.add_argument(
        "--channel",
        "-c",
        default=None,
        help=f"{RELAY}: the socket path (default: $DUALCAN_BUS, else "
        "$XDG_RUNTIME_DIR/dualcan/bus.sock or /tmp/dualcan-UID/bus.sock); remote: the "
        f"server's python-can virtual channel (default: {DEFAULT_CHANNEL})",
    )
    parser.add_argument(
        "--token-file",
        type=Path,
        metavar="PATH",
        help="remote: write the token every client must present here, mode 0600 "
        "($DUALCAN_BUS_TOKEN, else a random one; default: remote-PORT.token beside the "
        "relay's default socket, where this user's clients find it; docs/protocol.md)",
    )
    parser.add_argument(
        "--linger",
        type=_linger,
        default=0.0,
        metavar="SECONDS",
        help="on SIGTERM, serve on until every client has left, at most SECONDS (so the nodes' "
        "safe-stop frames still reach the bus and the log; the launcher of 'dualcan run' "
        f"uses {lifeline.BUS_LINGER:g}; default: stop at once)",
    )
    parser.add_argument(
        "--remove-dir",
        action="store_true",
        help=f"with {RELAY}: remove the socket's directory on exit if it is then empty "
        "(a private run directory; default: keep it)",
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


def run(args: argparse.Namespace) -> int:
    apply_bus_config(args)
    warning = exposure_warning(args)
    if warning is not None:
        print(warning, file=sys.stderr)
    stop = threading.Event()

    lingering = [0.0]  #: how long to serve on after the stop was asked

    def on_signal(signum: int, frame: FrameType | None) -> None:
        if signum == signal.SIGTERM:
            lingering[0] = args.linger
            lifeline.bound_if_orphaned(args.linger + 1.0)
        stop.set()

    # before the server starts: a stop asked for while it starts is a clean stop
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        server = bus_server(args)
        url = server.start()
    except BusOpenError as exc:
        for s, h in old.items():
            signal.signal(s, h)
        print(f"dualcan bus: error: {exc}", file=sys.stderr)
        return 2
    token_file = getattr(server, "token_file", None)
    if token_file is not None:
        print(f"dualcan bus: clients must present the token in {token_file} (mode 0600; "
              "this user's clients find it)", file=sys.stderr, flush=True)  # fmt: skip
    status = BusStatus(args, url, server)
    try:
        if not status.begin():
            return 2
        status.write("running")
        print(url, flush=True)
        if args.measure is not None:
            return _measure(url, args, stop, lambda: status.write("running"))
        while not stop.wait(STATUS_PERIOD):
            status.write("running")
        _linger_for_clients(server, lingering[0])
        return 0
    finally:
        server.stop()
        status.write("stopped")
        for s, h in old.items():
            signal.signal(s, h)
        if args.remove_dir and args.interface == RELAY:
            with contextlib.suppress(OSError):
                os.rmdir(Path(args.channel).parent)  # only if empty: nothing else is lost


def _linger_for_clients(server: object, seconds: float) -> None:
    """Serve on while clients are connected, at most ``seconds``: after the launcher's
    death the nodes' safe stops are still sent (zero torque, IDLE, Estop) and logged."""
    t_end = time.monotonic() + seconds
    while getattr(server, "clients", 0) > 0 and time.monotonic() < t_end:
        time.sleep(0.02)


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
