"""The records of the dualcan relay bus: fixed-size binary, one per socket message.

The relay (:mod:`protocol.relay`) and its python-can client (:mod:`protocol.relaybus`)
talk over a Unix ``SOCK_SEQPACKET`` socket, so each ``send`` is one record and each
``recv`` returns exactly one: no stream framing to parse, one syscall per frame.

Frame record, 80 bytes, little-endian (``FRAME``)::

    offset size
     0     u8    kind = 1
     1     u8    flags: 1 extended id, 2 remote (RTR), 4 error frame, 8 CAN FD,
                        16 bit-rate switch, 32 error-state indicator
     2     u8    DLC as python-can's ``Message.dlc`` (an RTR frame's DLC may exceed its data)
     3     u8    data length, 0..8 (classic) or 0..64 (FD)
     4     u32   arbitration id (11 or 29 bits)
     8     f64   timestamp, Unix seconds: stamped by the relay when it takes the frame
    16     64 B  data, zero padded

Hello record, client to relay, 4 + 12·n bytes (``HELLO`` then ``n`` × ``FILTER``),
sent on connect and again on every ``set_filters``; the relay answers each with an
acknowledgement, the 4-byte hello header echoed (``HELLO``, kind 3), after which the
filters are in effect::

     0     u8    kind = 2
     1     u8    flags: 1 receive own messages, 2 direct (the client takes peer links)
     2     u16   n, the number of acceptance filters (0 = accept everything), n ≤ 64
     4 + 12·i    u32 can_id, u32 can_mask, i32 extended (-1 any, 0 standard, 1 extended)

Filters mean what python-can's ``can_filters`` mean: a frame passes if any filter has
``id & can_mask == can_id & can_mask`` (and the id type matches ``extended`` if given).

Relay to client only:

* a frame record that is the client's own frame echoed back (``receive_own_messages``)
  carries flag 64 (``F_OWN``), so the client can mark it ``is_rx=False`` as socketcan does;
  a client may not set it;
* overrun record, 8 bytes (``OVERRUN``): ``u8 kind = 4``, 3 zero bytes, ``u32 lost``: this
  many frames for this client were lost since the last record it got, because its
  receive buffer was full (it reads too slowly); sent before the next frame that fits.

Direct delivery (docs/protocol.md, "Direct delivery"): a relay without a wire grants it
to a client whose hello asks for it (flag 2) and that does not ask for its own frames.
Before the acknowledgement the relay sends that client, each with a file descriptor in
``SCM_RIGHTS``:

* log record, 4 bytes (``LOG``: ``u8 kind = 7``, 3 zero bytes), carrying the write end
  of the bus's log pipe: the client writes each frame record it sends there, before it
  sends it (80 bytes, one ``write``: atomic), and an overrun record (kind 4) when the
  pipe was full; the relay reads the pipe, so its order is the bus's;
* peer record (``PEER`` then ``n`` × ``FILTER``): ``u8 kind = 5``, ``u8 flags`` (1: a link
  comes with it), ``u16 n``, ``u32 peer``: a client of the bus, numbered by the relay,
  and its acceptance filters. With a link (one end of a ``SOCK_SEQPACKET`` pair whose
  other end the peer gets) frames for that peer go straight to it; without one the peer
  is reached through the relay. A peer record for a known peer updates its filters;
* gone record, 8 bytes (``GONE``: ``u8 kind = 6``, 3 zero bytes, ``u32 peer``): that peer
  has left.

A frame a direct client sends through the relay (for the peers without a link) carries
flag 128 (``F_DELIVERED``): its links have it and the log pipe has it, so the relay
forwards it to the others only, keeps its timestamp and does not log it again. On a link
the records are those the relay would send: frames (stamped by their sender when it
sent them) and overrun records.
"""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING, Final

if TYPE_CHECKING:  # the relay process never imports python-can
    import can

FRAME: Final = struct.Struct("<BBBBId64s")
FRAME_SIZE: Final = FRAME.size  #: 80
HELLO: Final = struct.Struct("<BBH")
FILTER: Final = struct.Struct("<IIi")
KIND_FRAME: Final = 1
KIND_HELLO: Final = 2
KIND_ACK: Final = 3
KIND_OVERRUN: Final = 4
KIND_PEER: Final = 5
KIND_GONE: Final = 6
KIND_LOG: Final = 7
OVERRUN: Final = struct.Struct("<BxxxI")
PEER: Final = struct.Struct("<BBHI")
GONE: Final = struct.Struct("<BxxxI")
LOG: Final = struct.Struct("<Bxxx")
PEER_LINK: Final = 1  #: peer record flag: a link to that peer comes with it
MAX_FILTERS: Final = 64
#: the largest valid record: a peer record with every filter (a hello has 4 bytes less)
MAX_RECORD: Final = PEER.size + MAX_FILTERS * FILTER.size

F_EXTENDED: Final = 1
F_REMOTE: Final = 2
F_ERROR: Final = 4
F_FD: Final = 8
F_BRS: Final = 16
F_ESI: Final = 32
_KNOWN_FLAGS: Final = 63
F_OWN: Final = 64  #: relay to client only: the client's own frame, echoed
#: direct client to relay only: its links and the log pipe have the frame already
F_DELIVERED: Final = 128
HELLO_OWN: Final = 1
HELLO_DIRECT: Final = 2
TIMESTAMP_OFFSET: Final = 8


def pack_frame(msg: can.Message) -> bytes:
    """One frame record for ``msg`` (timestamp 0: the relay stamps it)."""
    flags = (
        (F_EXTENDED if msg.is_extended_id else 0)
        | (F_REMOTE if msg.is_remote_frame else 0)
        | (F_ERROR if msg.is_error_frame else 0)
        | (F_FD if msg.is_fd else 0)
        | (F_BRS if msg.bitrate_switch else 0)
        | (F_ESI if msg.error_state_indicator else 0)
    )
    data = bytes(msg.data)
    return FRAME.pack(KIND_FRAME, flags, msg.dlc, len(data), msg.arbitration_id, 0.0, data)


def frame_problem(rec: bytes | bytearray | memoryview, size: int) -> str | None:
    """Why a frame record of ``size`` bytes is invalid, or None if it is a frame."""
    if size != FRAME_SIZE:
        return f"frame record of {size} bytes (expected {FRAME_SIZE})"
    flags, dlc, n, arb = rec[1], rec[2], rec[3], int.from_bytes(rec[4:8], "little")
    if flags & ~_KNOWN_FLAGS:
        return f"unknown flags 0x{flags:02X}"
    if n > (64 if flags & F_FD else 8):
        return f"data length {n} too long"
    if arb > (0x1FFFFFFF if flags & F_EXTENDED else 0x7FF):
        return f"arbitration id 0x{arb:X} out of range"
    if dlc > 64:
        return f"DLC {dlc} out of range"
    return None


def pack_hello(
    filters: can.typechecking.CanFilters | None, receive_own: bool, direct: bool = False
) -> bytes:
    """The hello record: acceptance filters, whether to echo own frames, and whether
    the client takes direct delivery."""
    fs = list(filters or [])
    if len(fs) > MAX_FILTERS:
        raise ValueError(f"at most {MAX_FILTERS} acceptance filters, got {len(fs)}")
    flags = (HELLO_OWN if receive_own else 0) | (HELLO_DIRECT if direct else 0)
    out = [HELLO.pack(KIND_HELLO, flags, len(fs))]
    for f in fs:
        ext = f.get("extended")
        out.append(FILTER.pack(f["can_id"], f["can_mask"], -1 if ext is None else int(bool(ext))))
    return b"".join(out)


def unpack_hello(
    rec: bytes | bytearray | memoryview, size: int
) -> tuple[list[tuple[int, int, int]], bool]:
    """``(filters as (can_id, can_mask, extended), receive_own)``; ValueError if malformed
    (:func:`hello_direct` reads the other flag)."""
    if size < HELLO.size:
        raise ValueError(f"hello record of {size} bytes")
    _kind, flags, n = HELLO.unpack_from(rec)
    if n > MAX_FILTERS or size != HELLO.size + n * FILTER.size:
        raise ValueError(f"hello record of {size} bytes for {n} filters")
    fs = [FILTER.unpack_from(rec, HELLO.size + i * FILTER.size) for i in range(n)]
    if any(ext not in (-1, 0, 1) for _i, _m, ext in fs):
        raise ValueError("hello record: filter 'extended' must be -1, 0 or 1")
    return fs, bool(flags & HELLO_OWN)


def hello_direct(rec: bytes | bytearray | memoryview) -> bool:
    """Whether a (valid) hello record asks for direct delivery."""
    return bool(rec[1] & HELLO_DIRECT)


def pack_peer(number: int, filters: list[tuple[int, int, int]], link: bool) -> bytes:
    """A peer record: peer ``number``'s filters as the relay holds them, and whether a
    link to it comes with the record."""
    head = PEER.pack(KIND_PEER, PEER_LINK if link else 0, len(filters), number)
    return head + b"".join(FILTER.pack(*f) for f in filters)


def unpack_peer(
    rec: bytes | bytearray | memoryview, size: int
) -> tuple[int, list[tuple[int, int, int]], bool]:
    """``(peer, filters, link)`` of a peer record; ValueError if malformed."""
    if size < PEER.size:
        raise ValueError(f"peer record of {size} bytes")
    _kind, flags, n, number = PEER.unpack_from(rec)
    if n > MAX_FILTERS or size != PEER.size + n * FILTER.size:
        raise ValueError(f"peer record of {size} bytes for {n} filters")
    fs = [FILTER.unpack_from(rec, PEER.size + i * FILTER.size) for i in range(n)]
    return number, fs, bool(flags & PEER_LINK)


#: the head of a frame record: kind, flags, DLC, data length, arbitration id, timestamp
_HEAD_TS: Final = struct.Struct("<BBBBId")
#: candump's three hex digits of every standard id, formatted once
_STD_IDENT: Final = tuple(f"{i:03X}" for i in range(0x800))


def candump_line(rec: bytes | bytearray | memoryview, channel: str) -> str:
    """The record as one candump ``-L`` line, as python-can's ``CanutilsLogWriter``
    writes a received frame (``can.LogReader`` reads it back). The relay writes one
    per frame: the head is read without the 64 data bytes, a standard id's digits
    come from a table."""
    _kind, flags, _dlc, n, arb, ts = _HEAD_TS.unpack_from(rec)
    if flags & F_ERROR:
        return f"({ts:f}) {channel} 20000080#\n"  # CAN_ERR_FLAG | CAN_ERR_BUSERROR, as python-can
    if flags & F_EXTENDED or arb >= 0x800:
        ident = f"{arb:08X}" if flags & F_EXTENDED else f"{arb:03X}"
    else:
        ident = _STD_IDENT[arb]
    if flags & F_REMOTE:
        return f"({ts:f}) {channel} {ident}#R R\n"
    data = rec[16 : 16 + n].hex().upper()
    if flags & F_FD:
        fd = (1 if flags & F_BRS else 0) | (2 if flags & F_ESI else 0)
        return f"({ts:f}) {channel} {ident}##{fd:X}{data} R\n"
    return f"({ts:f}) {channel} {ident}#{data} R\n"
