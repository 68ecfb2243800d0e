"""A direct client's view of its bus: its peers, their links, and the log pipe.

The relay (:mod:`protocol.relay`) grants direct delivery to a client that asks for it
(:mod:`protocol.relayrecord`, "Direct delivery"): it hands the client the log pipe and a
link to every other direct client, and tells it every client's acceptance filters. The
client then sends a frame itself: into the log pipe first (so the pipe's order is the
bus's: a reply is always written after the frame it answers), then over the link of
every peer that takes it, then, flagged ``F_DELIVERED``, through the relay if a client
without a link takes it. A frame wakes its receivers only.

:class:`Peers` holds that view for :class:`protocol.relaybus.RelayBus`; it never waits:
a link whose receive buffer is full loses the frame (counted, and told to that peer by
an overrun record before the next frame that fits, as the relay does), a full log pipe
loses the frame's log line (counted, and told to the relay the same way).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import select
import socket
import termios
from typing import Final

from protocol.relayclient import Exact, Masks, accepts, compile_filters
from protocol.relayrecord import (
    GONE,
    KIND_OVERRUN,
    OVERRUN,
    unpack_peer,
)

__all__ = ["Peer", "Peers", "record_waiting"]

_ROUTES_MAX: Final = 4096  #: (id, extended) pairs whose receivers are remembered at once


class Peer:
    """Another client of the bus: its filters and, for a direct one, the link to it."""

    __slots__ = ("dropped", "exact", "leaving", "link", "masks", "number", "owed")

    def __init__(self, number: int) -> None:
        self.number = number
        self.exact: Exact = None
        self.masks: Masks = ()
        self.link: socket.socket | None = None  #: None: reached through the relay
        self.dropped = 0  #: frames for it lost: its link's buffer was full
        self.owed = 0  #: of those, how many it has not been told of yet
        #: it has left the bus (the relay said so): its link is read to what it holds, then
        #: closed; nothing more is sent to it
        self.leaving = False


class Peers:
    """The peers of one direct client, the routes of its frames, its link sockets
    (registered in ``ep``, an epoll the client waits on) and the log pipe's write end."""

    def __init__(self, ep: select.epoll, log_fd: int) -> None:
        self.ep = ep
        self.log_fd = log_fd
        self.log_owed = 0  #: frames whose log record did not fit the pipe, not told yet
        self.log_lost = 0  #: all of them
        self.refused = 0  #: links closed because their peer sent an invalid record
        self.by_number: dict[int, Peer] = {}
        self.links: dict[int, Peer] = {}  #: link fd -> its peer
        #: (id, extended) -> (peers with a link that take it, whether a peer without one does)
        self._routes: dict[tuple[int, bool], tuple[tuple[Peer, ...], bool]] = {}

    # ------------------------------------------------------------ what the relay says
    def peer_record(self, rec: bytes, fds: list[int]) -> None:
        """A peer record (and the link that came with it, if any): a new peer, or new
        filters of a known one. ValueError if malformed (the fds are closed)."""
        try:
            number, filters, link = unpack_peer(rec, len(rec))
            if link != bool(fds) or len(fds) > 1:
                raise ValueError("peer record: a link flag without its descriptor, or more")
        except ValueError:
            for fd in fds:
                os.close(fd)
            raise
        p = self.by_number.get(number)
        if p is None:
            p = self.by_number[number] = Peer(number)
        p.exact, p.masks = compile_filters(filters)
        if fds:
            self._unlink(p)
            sock = socket.socket(fileno=fds[0])
            sock.setblocking(False)
            p.link = sock
            self.links[sock.fileno()] = p
            self.ep.register(sock.fileno(), select.EPOLLIN)
        self._routes.clear()

    def gone_record(self, rec: bytes) -> None:
        """A gone record: that peer has left. Nothing more is sent to it; its link, if it
        still holds frames (sent before it left: the relay saw it go after it closed its
        links, or it died, which sends nothing more), is read to the end of them first
        (:meth:`drained`), then closed, so that the record cannot overtake its frames."""
        p = self.by_number.pop(GONE.unpack_from(rec)[1], None)
        if p is None:
            return
        self._routes.clear()
        if p.link is not None and record_waiting(p.link):
            p.leaving = True
        else:
            self._unlink(p)

    def drained(self, p: Peer) -> None:
        """After a read of a leaving peer's link: closed once it holds nothing more."""
        if p.link is not None and not record_waiting(p.link):
            self._unlink(p)

    def link_closed(self, fd: int, invalid: bool = False) -> None:
        """The peer at the far end of link ``fd`` closed it (or sent an invalid record,
        ``invalid``): frames for it go nowhere until the relay says more of it."""
        p = self.links.get(fd)
        if p is not None:
            self.refused += invalid
            self._unlink(p)
            self._routes.clear()

    def _unlink(self, p: Peer) -> None:
        if p.link is None:
            return
        fd = p.link.fileno()
        self.links.pop(fd, None)
        with contextlib.suppress(OSError, ValueError):
            self.ep.unregister(fd)
        p.link.close()
        p.link = None
        p.exact, p.masks = frozenset(), ()  # a closed link takes nothing (not the relay's)

    # ------------------------------------------------------------ sending
    def route(self, arb: int, extended: bool) -> tuple[tuple[Peer, ...], bool]:
        """(the peers with a link that take the frame, whether one without a link does)."""
        key = (arb, extended)
        r = self._routes.get(key)
        if r is None:
            if len(self._routes) >= _ROUTES_MAX:
                self._routes.clear()
            linked, relayed = [], False
            for p in self.by_number.values():
                if accepts(p.exact, p.masks, arb, extended):
                    if p.link is not None:
                        linked.append(p)
                    else:
                        relayed = True
            r = self._routes[key] = (tuple(linked), relayed)
        return r

    def log(self, rec: bytes | bytearray) -> None:
        """``rec`` into the log pipe (an overrun record first if some did not fit).
        BrokenPipeError if the relay has closed it."""
        try:
            if self.log_owed:
                os.write(self.log_fd, OVERRUN.pack(KIND_OVERRUN, min(self.log_owed, 0xFFFFFFFF)))
                self.log_owed = 0
            os.write(self.log_fd, rec)
        except BlockingIOError:
            self.log_owed += 1
            self.log_lost += 1

    def deliver(self, rec: bytes | bytearray, linked: tuple[Peer, ...]) -> None:
        """``rec`` over the link of each of ``linked``; never waits."""
        for p in linked:
            link = p.link
            if link is None:
                continue
            try:
                if p.owed:
                    link.send(OVERRUN.pack(KIND_OVERRUN, min(p.owed, 0xFFFFFFFF)))
                    p.owed = 0
                link.send(rec)
            except (BlockingIOError, InterruptedError):
                p.dropped += 1
                p.owed += 1
            except OSError:  # the peer closed its end (EPIPE, ECONNRESET), or the link broke:
                self.link_closed(link.fileno())  # that peer's loss, not the bus's

    def close(self) -> None:
        for p in list(self.by_number.values()):
            self._unlink(p)
        self.by_number.clear()
        self._routes.clear()
        with contextlib.suppress(OSError):
            os.close(self.log_fd)


def record_waiting(sock: socket.socket) -> bool:
    """Whether a record waits on ``sock`` (``FIONREAD``: the next record's size); no
    buffer shared between callers, so any thread may ask."""
    try:
        return any(fcntl.ioctl(sock.fileno(), termios.FIONREAD, bytes(4)))
    except OSError:
        return False
