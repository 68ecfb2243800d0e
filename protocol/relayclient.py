"""The relay's view of one client (:mod:`protocol.relay`): its socket, acceptance
filters and counters, and the two records the relay sends it besides frames (the
overrun count, its own frame echoed). Its own room because it changes with what a
client may ask of the relay (filters, echo), not with the relay's loop."""

from __future__ import annotations

import socket
from collections.abc import Callable
from typing import Final

from protocol.relayrecord import F_OWN, KIND_OVERRUN, OVERRUN

_STD_ALL: Final = 0x7FF
_EXT_ALL: Final = 0x1FFFFFFF


class Client:
    """One connected client: its socket, acceptance filters and counters."""

    __slots__ = (
        "direct",
        "dropped",
        "exact",
        "fd",
        "filters",
        "gone",
        "masks",
        "number",
        "owed",
        "own",
        "pending",
        "reset",
        "sock",
    )

    def __init__(self, sock: socket.socket, number: int = 0) -> None:
        self.sock = sock
        self.fd = sock.fileno()
        self.number = number  #: the relay's name for it in peer records (never reused)
        self.own = False
        self.direct = False  #: it has the log pipe and links to the other direct clients
        self.filters: list[tuple[int, int, int]] = []  #: as its hello gave them
        #: control records owed to it, in order (with the descriptor each carries): its
        #: buffer was full when they were due
        self.pending: list[tuple[bytes, int | socket.socket | None]] = []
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
        self.filters = list(filters)
        self.exact, self.masks = compile_filters(filters)

    def accepts(self, arb: int, extended: bool) -> bool:
        """python-can's filter semantics (``BusABC._matches_filters``)."""
        return accepts(self.exact, self.masks, arb, extended)


Exact = frozenset[tuple[int, bool]] | None  #: None: every frame passes
Masks = tuple[tuple[int, int, int], ...]


def compile_filters(filters: list[tuple[int, int, int]]) -> tuple[Exact, Masks]:
    """Acceptance filters ``(can_id, can_mask, extended)`` as a set of the exact ids they
    take (a full mask and a given id type) and the masked rest; no filter takes all."""
    if not filters:
        return None, ()
    exact, masks = set(), []
    for can_id, mask, ext in filters:
        if ext != -1 and mask == (_EXT_ALL if ext else _STD_ALL):
            exact.add((can_id & mask, bool(ext)))
        else:
            masks.append((can_id, mask, ext))
    return frozenset(exact), tuple(masks)


def accepts(exact: Exact, masks: Masks, arb: int, extended: bool) -> bool:
    """Whether filters compiled by :func:`compile_filters` pass a frame, with python-can's
    semantics (``BusABC._matches_filters``)."""
    if exact is None or (arb, extended) in exact:
        return True
    for can_id, mask, ext in masks:
        if (ext == -1 or ext == extended) and (arb ^ can_id) & mask == 0:
            return True
    return False


def offer(
    c: Client, rec: memoryview, catch_up: Callable[[Client], bool], echo: bytearray | None = None
) -> None:
    """One frame to ``c`` the relay's way: after what is owed to it (its control records,
    ``catch_up``, then the count of frames it lost), never waiting: a full buffer loses
    the frame, counted as a receive overrun. ``echo``: ``c`` sent it, and ``rec`` views
    this buffer (:func:`send_echo`). Any other OSError is the caller's to judge."""
    if c.pending and not catch_up(c):
        c.dropped += 1
        c.owed += 1
        return
    try:
        if c.owed:
            tell_overrun(c)
        if echo is not None:
            send_echo(c, echo, rec)
        else:
            c.sock.send(rec)
    except (BlockingIOError, InterruptedError):
        c.dropped += 1  # a receive overrun, as a CAN controller's
        c.owed += 1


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
