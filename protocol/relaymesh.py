"""The relay's side of direct delivery: who has links, and the records that say so.

A relay without a wire grants direct delivery (docs/protocol.md, "Direct delivery") to a
client that asks for it: before acknowledging its hello the relay hands it the log
pipe's write end and, for every other direct client, one end of a new ``SOCK_SEQPACKET``
pair (the other end to that client), each in a peer record with the other's filters;
a client without links is named in a peer record without one (reached through the
relay). Filters that change and clients that leave are told to every direct client, in
peer and gone records (:mod:`protocol.relayrecord`).

:class:`Mesh` keeps the direct clients and sends those records. The relay never waits:
a record that does not fit a client's buffer now is owed to it (with its descriptor)
and sent before any later frame for that client, which is lost while one is owed, as on
an overrun.
"""

from __future__ import annotations

import contextlib
import socket
from collections.abc import Callable, Iterable
from typing import Final

from protocol.relayclient import Client, offer
from protocol.relayrecord import GONE, KIND_GONE, KIND_LOG, LOG, pack_peer

__all__ = ["Mesh"]

SNDBUF: Final = 1 << 20  #: requested send buffer of each link end [bytes] (kernel-capped)


class Mesh:
    """The direct clients of one relay, and the control records owed to any client.

    ``log_fd``: the log pipe's write end (None: the relay grants no direct delivery);
    ``forget``: called when a client is found gone (the relay's routes are stale)."""

    def __init__(self, log_fd: int | None, forget: Callable[[], None]) -> None:
        self.log_fd = log_fd
        self.direct: list[Client] = []  #: in the order they joined
        self.behind: set[Client] = set()  #: clients owed control records
        self._forget = forget

    def introduce(self, c: Client, wants_direct: bool, clients: Iterable[Client]) -> None:
        """After a hello of ``c`` (before its acknowledgement): make it a direct client if
        it asks and may (the log pipe and a link to every direct client, each told of it;
        told of the others' filters), or tell every direct client its filters (new or
        changed). ``clients``: the relay's, ``c`` among them."""
        if c.direct or not (wants_direct and self.log_fd is not None and not c.own):
            for o in list(self.direct):
                if o is not c:
                    self.tell(o, pack_peer(c.number, c.filters, link=False))
            return
        self.tell(c, LOG.pack(KIND_LOG), self.log_fd)
        for o in clients:
            if o is c or o.gone:
                continue
            if not o.direct:
                self.tell(c, pack_peer(o.number, o.filters, link=False))
                continue
            mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            for end in (mine, theirs):
                with contextlib.suppress(OSError):
                    end.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SNDBUF)
            self.tell(o, pack_peer(c.number, c.filters, link=True), theirs)
            self.tell(c, pack_peer(o.number, o.filters, link=True), mine)
        c.direct = True
        self.direct.append(c)

    def left(self, c: Client, tell: bool = True) -> None:
        """``c`` has left the relay: forgotten, and (``tell``) every direct client told."""
        if c in self.direct:
            self.direct.remove(c)
        self.behind.discard(c)
        _close_pending(c)
        if tell:
            for o in list(self.direct):
                self.tell(o, GONE.pack(KIND_GONE, c.number))

    def tell(self, o: Client, rec: bytes, fd: int | socket.socket | None = None) -> None:
        """A control record to ``o`` (with a descriptor: the log pipe's, or a link end,
        which is closed once sent), in order after those still owed to it."""
        o.pending.append((rec, fd))
        self.catch_up(o)

    def catch_up(self, o: Client) -> bool:
        """Send ``o`` the control records owed to it; whether none is left."""
        while o.pending:
            rec, fd = o.pending[0]
            try:
                if fd is None:
                    o.sock.send(rec)
                else:
                    socket.send_fds(o.sock, [rec], [fd if isinstance(fd, int) else fd.fileno()])
            except (BlockingIOError, InterruptedError):
                self.behind.add(o)
                return False
            except OSError:
                o.gone = True  # it has left: nothing more to tell it
                self._forget()
                _close_pending(o)
                break
            o.pending.pop(0)
            if isinstance(fd, socket.socket):
                fd.close()
        self.behind.discard(o)
        return True

    def catch_up_all(self) -> None:
        for o in list(self.behind):
            self.catch_up(o)

    def forward_indirect(self, rec: memoryview, clients: Iterable[Client]) -> None:
        """A direct client's frame (already on its links and in the log pipe) to the
        clients without a link that take it, with its sender's timestamp."""
        key = (int.from_bytes(rec[4:8], "little"), bool(rec[1] & 1))
        for c in [c for c in clients if not c.direct and not c.gone and c.accepts(*key)]:
            try:
                offer(c, rec, self.catch_up)
            except OSError:
                c.gone = True
                self._forget()


def _close_pending(c: Client) -> None:
    """Drop the control records owed to ``c``, closing the link ends among them."""
    for _rec, fd in c.pending:
        if isinstance(fd, socket.socket):
            fd.close()
    c.pending.clear()
