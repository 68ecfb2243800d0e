"""Opening python-can buses.

Every dualcan node talks to a python-can :class:`can.BusABC` obtained from
:func:`open_bus`. Which bus, in order:

1. ``interface`` / ``channel`` given by the caller (a channel containing ``://`` means
   ``remote``; a channel that is a path to a socket, or ends in ``.sock``, means the
   relay ``dualcan``; another bare channel means ``socketcan`` unless python-can's
   configuration names an interface);
2. python-can's own configuration, if it names an interface: an explicit
   ``config_file``, then ``can.rc``, then ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_CONFIG``,
   then the default files (``~/.canrc``, ``can.ini``, ...);
3. the embedded default: the relay bus, ``interface="dualcan"`` on the socket
   :func:`protocol.relaybus.default_socket_path` (``$DUALCAN_BUS`` if it is a path),
   served by :class:`protocol.relay.Relay` (``dualcan bus``); or, if ``$DUALCAN_BUS``
   is a URL (``ws://bus:54701/``), ``interface="remote"`` on it.

``interface="remote"`` (python-can-remote, :mod:`protocol.remote`) stays available: its
server (:mod:`protocol.remoteserver`) is ``dualcan bus --interface remote``, its default
URL ``$DUALCAN_BUS`` if that is a URL, else ``ws://127.0.0.1:54701/``. It is imported only
when used.

User errors (unknown interface, missing network device, no server listening, a config
file that does not exist) raise :class:`BusOpenError`, a :class:`ValueError` with a
one-line message, never a raw traceback.
"""

from __future__ import annotations

import os
import stat
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from protocol.errors import BusOpenError

if TYPE_CHECKING:  # python-can is imported when a bus is opened: 'dualcan bus' needs none
    import can

__all__ = [
    "DEFAULT_CHANNEL",
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "DEFAULT_URL",
    "ENV_URL",
    "IN_PROCESS_ONLY",
    "RELAY",
    "BusOpenError",
    "default_url",
    "open_bus",
    "resolve_bus",
]

DEFAULT_HOST: Final = "127.0.0.1"
DEFAULT_PORT: Final = 54701  # python-can-remote's default port
DEFAULT_URL: Final = f"ws://{DEFAULT_HOST}:{DEFAULT_PORT}/"
DEFAULT_CHANNEL: Final = "dualcan"  #: name of the remote server's python-can virtual channel
ENV_URL: Final = "DUALCAN_BUS"  #: overrides the embedded default (a socket path or a URL)
REMOTE: Final = "remote"
RELAY: Final = "dualcan"  #: the relay bus' python-can interface name
#: python-can interfaces whose buses exist inside one process only (``virtual``: a
#: module-level dict of queues); commands that run nodes as processes refuse them
IN_PROCESS_ONLY: Final = frozenset({"virtual"})


def __getattr__(name: str) -> Any:
    """python-can-remote's classes, imported on first use (start-up time)."""
    if name == "EmbeddedBusServer":
        from protocol import remoteserver

        return remoteserver.EmbeddedBusServer
    if name == "RemoteBus":
        from protocol import remote

        return remote.RemoteBus
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _is_socket_path(channel: Any) -> bool:
    text = str(channel)
    if text.endswith(".sock"):
        return True
    try:
        return text.startswith(("/", ".")) and stat.S_ISSOCK(os.stat(text).st_mode)
    except OSError:
        return False


def default_url() -> str:
    """Default python-can-remote URL: ``$DUALCAN_BUS`` if it is a URL, else
    ``ws://127.0.0.1:54701/``."""
    env = os.environ.get(ENV_URL, "").strip()
    return env if "://" in env else DEFAULT_URL


def default_channel() -> str:
    """The relay bus' default socket path (see :func:`protocol.relaybus.default_socket_path`)."""
    from protocol.relaybus import default_socket_path

    return default_socket_path()


def _python_can_config(config_file: str | os.PathLike[str] | None) -> dict[str, Any]:
    """python-can's configuration sources merged (first wins), without validation."""
    import can

    sources: list[dict[str, Any]] = []
    if config_file is not None:
        if not Path(config_file).is_file():
            raise BusOpenError(f"python-can config file not found: {config_file}")
        sources.append(can.util.load_file_config(config_file))
    sources += [dict(can.rc), can.util.load_environment_config()]
    if config_file is None:
        sources.append(can.util.load_file_config())
    merged: dict[str, Any] = {}
    for src in sources:
        src = dict(src)
        if "bustype" in src:  # legacy key, as python-can does
            src.setdefault("interface", src.pop("bustype"))
            src.pop("bustype", None)
        for key, val in src.items():
            if key not in merged and val not in (None, ""):
                merged[key] = can.util.cast_from_string(val) if isinstance(val, str) else val
    return merged


def resolve_bus(
    interface: str | None = None,
    channel: Any = None,
    config_file: str | os.PathLike[str] | None = None,
) -> tuple[str, Any, str]:
    """``(interface, channel, source)`` that :func:`open_bus` would use; ``source`` is
    ``"arguments"``, ``"python-can config"`` or ``"embedded default"``."""
    import can

    cfg = _python_can_config(config_file)
    cfg_if = cfg.get("interface")
    if interface is not None:
        source = "arguments"
        if channel is None:
            if cfg_if == interface:
                channel = cfg.get("channel")
            elif interface == REMOTE:
                channel = default_url()
            elif interface == RELAY:
                channel = default_channel()
    elif channel is not None:
        source = "arguments"
        if "://" in str(channel):
            interface = REMOTE
        elif _is_socket_path(channel):
            interface = RELAY
        elif cfg_if:
            interface = str(cfg_if)
        else:
            interface = "socketcan"
    elif cfg_if:
        interface, channel, source = str(cfg_if), cfg.get("channel"), "python-can config"
        if interface == REMOTE and channel is None:
            channel = default_url()
        elif interface == RELAY and channel is None:
            channel = default_channel()
    elif "://" in os.environ.get(ENV_URL, ""):
        interface, channel, source = REMOTE, default_url(), "embedded default"
    else:
        interface, channel, source = RELAY, default_channel(), "embedded default"
    if interface not in can.VALID_INTERFACES and interface != RELAY:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise BusOpenError(f"unknown CAN interface {interface!r} (python-can knows: {known})")
    return interface, channel, source


def open_bus(
    interface: str | None = None,
    channel: Any = None,
    config_file: str | os.PathLike[str] | None = None,
    *,
    connect_timeout: float = 5.0,
    nodelay: bool = True,
    **kwargs: Any,
) -> can.BusABC:
    """Open a python-can bus (see the module doc for which one).

    ``kwargs`` go to the interface (e.g. ``bitrate``, ``receive_own_messages``). For
    ``remote`` they are sent to the server, which applies them to its virtual bus;
    python-can config values other than interface/channel are not forwarded to a
    remote server. ``connect_timeout`` applies to ``remote`` and ``dualcan``, ``nodelay``
    to ``remote`` only.

    :raises BusOpenError: for anything the user can fix (one-line message).
    """
    import can

    interface, channel, _source = resolve_bus(interface, channel, config_file)
    if interface == RELAY:  # direct: works without the entry point installed too
        from protocol.relaybus import RelayBus

        return RelayBus(channel, connect_timeout=connect_timeout, **kwargs)
    if interface == REMOTE:
        from protocol.remote import RemoteBus

        return RemoteBus(str(channel), connect_timeout=connect_timeout, nodelay=nodelay, **kwargs)
    if interface == "socketcan":
        if channel is None:
            raise BusOpenError("socketcan needs a channel, e.g. --channel vcan0")
        dev = Path("/sys/class/net") / str(channel)
        if sys.platform.startswith("linux") and not dev.exists():
            raise BusOpenError(
                f"CAN network device {channel!r} does not exist (no {dev}); a virtual one: "
                f"'sudo modprobe vcan && sudo ip link add dev {channel} type vcan && "
                f"sudo ip link set up {channel}', or use the embedded default bus"
            )
    try:
        full = can.util.load_config(
            path=config_file,
            config={"interface": interface, "channel": channel, **kwargs},
        )
        return can.Bus(ignore_config=True, **full)
    except Exception as exc:  # a user-facing boundary: any backend failure is one line
        raise BusOpenError(
            f"cannot open CAN bus interface={interface!r} channel={channel!r}: "
            f"{type(exc).__name__}: {exc}"
        ) from exc
