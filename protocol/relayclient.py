"""The relay's view of one client (:mod:`protocol.relay`): its socket, acceptance
filters and counters, and the two records the relay sends it besides frames (the
overrun count, its own frame echoed). Its own room because it changes with what a
client may ask of the relay (filters, echo), not with the relay's loop."""

from __future__ import annotations

import socket
from typing import Final

from protocol.relayrecord import F_OWN, KIND_OVERRUN, OVERRUN

_STD_ALL: Final = 0x7FF
_EXT_ALL: Final = 0x1FFFFFFF


class Client:
    """One connected client: its socket, acceptance filters and counters."""

    __slots__ = ("dropped", "exact", "fd", "gone", "masks", "owed", "own", "reset", "sock")

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.fd = sock.fileno()
        self.own = False
        self.exact: frozenset[tuple[int, bool]] | None = None  #: None = accept all
        self.masks: tuple[tuple[int, int, int], ...] = ()  #: the filters that are not exact
        self.dropped = 0  #: frames lost because its socket buffer was full
        self.owed = 0  #: of those, how many it has not been told of yet (an overrun record)
        self.reset = False  #: it closed with frames unread (ECONNRESET seen)
        #: a forward to it found the peer closed: nothing more is sent to it, and what it
        #: sent before closing is still read (and logged) before it is dropped
        self.gone = False

    def set_filters(self, filters: list[tuple[int, int, int]], own: bool) -> None:
        self.own = own
        if not filters:
            self.exact, self.masks = None, ()
            return
        exact, masks = set(), []
        for can_id, mask, ext in filters:
            if ext != -1 and mask == (_EXT_ALL if ext else _STD_ALL):
                exact.add((can_id & mask, bool(ext)))
            else:
                masks.append((can_id, mask, ext))
        self.exact, self.masks = frozenset(exact), tuple(masks)

    def accepts(self, arb: int, extended: bool) -> bool:
        """python-can's filter semantics (``BusABC._matches_filters``)."""
        if self.exact is None or (arb, extended) in self.exact:
            return True
        for can_id, mask, ext in self.masks:
            if (ext == -1 or ext == extended) and (arb ^ can_id) & mask == 0:
                return True
        return False


def tell_overrun(c: Client) -> None:
    """The overrun record: ``c`` lost ``c.owed`` frames to its full receive buffer since
    the last record it got. Raises BlockingIOError if that buffer is still full."""
    c.sock.send(OVERRUN.pack(KIND_OVERRUN, min(c.owed, 0xFFFFFFFF)))
    c.owed = 0


def send_echo(c: Client, buf: bytearray, rec: memoryview) -> None:
    """The sender's own frame back to it (``receive_own_messages``), flagged ``F_OWN``
    so that it reads ``is_rx=False``, as socketcan's echo; ``rec`` views ``buf``."""
    buf[1] |= F_OWN
    try:
        c.sock.send(rec)
    finally:
        buf[1] &= ~F_OWN & 0xFF
