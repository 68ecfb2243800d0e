"""A CAN frame's length on the wire, bit for bit: what a bit rate makes of it in time.

Pure functions, no I/O. The frame formats are those of ISO 11898-1 (classical CAN) and
the Bosch CAN Specification 2.0 (1991), part A (standard, 11-bit identifier) and part B
(extended, 29-bit), section 3.1 "Frame types":

    data frame, standard format (part A, fig. 3.1.1):
        SOF 1 | identifier 11 | RTR 1 | IDE 1 | r0 1 | DLC 4 | data 8·n | CRC 15
        | CRC delimiter 1 | ACK slot 1 | ACK delimiter 1 | EOF 7
    extended format (part B): SOF | base id 11 | SRR 1 | IDE 1 | id extension 18
        | RTR 1 | r1 1 | r0 1 | DLC 4 | data | CRC 15 | ... as above
    then interframe space: intermission 3 (bus idle follows, 0 bits when busy).

A remote frame (RTR recessive) has no data field whatever its DLC (section 3.1.2).
The CRC sequence (section 3.1.1, "CRC field") is the remainder of the polynomial
division of the destuffed bit stream SOF..data (the 15 lowest coefficients 0) by the
generator x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1 (0x4599), register initial 0.
Bit stuffing (section 5, "Bit stuffing"): in SOF..CRC sequence, after five consecutive
bits of equal value the transmitter inserts one of the opposite value; the stuff bit
counts toward the next run. CRC delimiter, ACK field, EOF and intermission are fixed
form, not stuffed. Dominant is 0, recessive 1.

Bounds (a check on all of it): a standard data frame of n bytes is 47 + 8n bits
unstuffed (34 + 8n of them stuffed), at most ⌊(34 + 8n − 1)/4⌋ stuff bits more: 8 bytes
are 111..135 bits, 0.111..0.135 ms at 1 Mbit/s.

CAN FD frames (which the relay carries but the dualcan nodes never send) and error
frames are not modelled bit by bit: an FD frame is timed as the longest classical frame
of its header (:func:`frame_bits` says so by its name, ``fd_bound``), an error frame as
its error flag, delimiter and intermission (6 + 8 + 3).
"""

from __future__ import annotations

from typing import Final

__all__ = [
    "CRC_TABLE",
    "ERROR_FRAME_BITS",
    "TRAILER_BITS",
    "arbitration_key",
    "crc15",
    "fd_bound",
    "frame_bits",
    "stuff_bit_count",
    "stuff_steps",
    "stuffed_region",
]

CRC15_POLY: Final = 0x4599  #: x^15+x^14+x^10+x^8+x^7+x^4+x^3+1, the top term implied
#: CRC delimiter 1, ACK slot 1, ACK delimiter 1, EOF 7, intermission 3: fixed form, unstuffed
TRAILER_BITS: Final = 1 + 2 + 7 + 3
ERROR_FRAME_BITS: Final = 6 + 8 + 3  #: error flag, error delimiter, intermission
_STUFF_RUN: Final = 5


def _crc_table() -> tuple[int, ...]:
    """The register after shifting in one byte from state ``(i << 7)``: byte-at-a-time
    form of the shift register below (the CRC is linear: same remainder)."""
    table = []
    for i in range(256):
        reg = i << 7
        for _ in range(8):
            reg = ((reg << 1) ^ CRC15_POLY) if reg & 0x4000 else reg << 1
        table.append(reg & 0x7FFF)
    return tuple(table)


_TABLE: Final = _crc_table()
#: the byte-at-a-time CRC-15 step (:func:`_crc`): register ``r`` and byte ``b`` give
#: ``((r << 8) & 0x7FFF) ^ CRC_TABLE[((r >> 7) ^ b) & 0xFF]`` (for array forms of it)
CRC_TABLE: Final = _TABLE


def _crc(value: int, length: int) -> int:
    """CRC-15 of the ``length`` bits of ``value`` (MSB first), a byte at a time: zeros
    put in front to fill the first byte leave a register that starts at 0 at 0."""
    reg = 0
    for byte in value.to_bytes((length + 7) // 8, "big"):
        reg = ((reg << 8) & 0x7FFF) ^ _TABLE[((reg >> 7) ^ byte) & 0xFF]
    return reg


def crc15(bits: str) -> int:
    """The CRC-15 of a destuffed bit stream (SOF..data, ``"0"``/``"1"``), the shift
    register of the Bosch CAN 2.0 spec, section 3.1.1 (``CRC_RG`` shifted left, xor
    0x4599 when the bit shifted in differs from ``CRC_RG(14)``), computed through
    :data:`_TABLE` a byte at a time."""
    return _crc(int(bits, 2) if bits else 0, len(bits))


def _header(arb: int, extended: bool, remote: bool, dlc: int) -> tuple[int, int]:
    """SOF through DLC, the arbitration and control fields: (bits, how many)."""
    rtr = 1 if remote else 0
    if not extended:  # SOF 0, id 11, RTR, IDE=0, r0=0, DLC 4
        return ((arb & 0x7FF) << 7) | (rtr << 6) | (dlc & 0xF), 19
    base, ext = (arb >> 18) & 0x7FF, arb & 0x3FFFF  # SRR=1, IDE=1, id 18, RTR, r1=r0=0
    return (base << 27) | (3 << 25) | (ext << 7) | (rtr << 6) | (dlc & 0xF), 39


def _region(
    arb: int, data: bytes, extended: bool, remote: bool, dlc: int | None
) -> tuple[int, int]:
    """SOF..CRC sequence of a classical frame as (bits, how many), the CRC computed."""
    bits, n = _header(arb, extended, remote, len(data) if dlc is None else dlc)
    if not remote and data:
        bits, n = (bits << (8 * len(data))) | int.from_bytes(data, "big"), n + 8 * len(data)
    return (bits << 15) | _crc(bits, n), n + 15


def stuffed_region(
    arb: int, data: bytes, *, extended: bool = False, remote: bool = False, dlc: int | None = None
) -> str:
    """The destuffed bits SOF..CRC sequence of a classical frame, the CRC computed."""
    bits, n = _region(arb, data, extended, remote, dlc)
    return f"{bits:0{n}b}"


def _stuff_step(state: int, value: int, n: int) -> tuple[int, int]:
    """Stuff bits in the ``n`` bits of ``value`` from ``state`` (0: no bit yet, else
    1 + 4·last + run − 1: the last bit's value and its run, 1..4), and the state after."""
    last, run = (-1, 0) if state == 0 else divmod(state - 1, 4)
    run += 1 if state else 0
    count = 0
    for i in range(n - 1, -1, -1):
        b = (value >> i) & 1
        run = run + 1 if b == last else 1
        last = b
        if run == _STUFF_RUN:
            count += 1
            last, run = 1 - b, 1  # the stuff bit, of the opposite value
    return count, 1 + 4 * last + run - 1


_STEPS: dict[int, tuple[tuple[int, int], ...]] = {}


def _steps(n: int) -> tuple[tuple[int, int], ...]:
    """``_stuff_step`` of every state and ``n``-bit chunk, made on first use."""
    table = _STEPS.get(n)
    if table is None:
        table = tuple(_stuff_step(st, v, n) for st in range(9) for v in range(1 << n))
        _STEPS[n] = table
    return table


def stuff_steps(n: int) -> tuple[tuple[int, int], ...]:
    """The stuffing step of every state and ``n``-bit chunk (for array forms of
    :func:`stuff_bit_count`): entry ``state · 2ⁿ + chunk`` is (stuff bits in the chunk,
    the state after it); state 0 is "no bit yet", the one a frame starts in."""
    return _steps(n)


def _stuff_count(bits: int, n: int) -> int:
    """Stuff bits in the ``n`` bits of ``bits``: the head (``n`` mod 8 bits) then whole
    bytes, each through the table of chunk steps."""
    count = state = 0
    head = n % 8
    if head:
        count, state = _steps(head)[bits >> (n - head)]
    step8 = _steps(8)
    for byte in (bits & ((1 << (n - head)) - 1)).to_bytes((n - head) // 8, "big"):
        c, state = step8[state << 8 | byte]
        count += c
    return count


def stuff_bit_count(bits: str) -> int:
    """Stuff bits a transmitter inserts into ``bits`` (``"0"``/``"1"``; section 5): one
    after every run of five equal bits, the stuff bit itself starting the next run."""
    return _stuff_count(int(bits, 2) if bits else 0, len(bits))


def frame_bits(
    arb: int,
    data: bytes,
    *,
    extended: bool = False,
    remote: bool = False,
    dlc: int | None = None,
    fd: bool = False,
    error: bool = False,
) -> int:
    """Bits from SOF to the end of the intermission of one frame, stuff bits counted."""
    if error:
        return ERROR_FRAME_BITS
    if fd:
        return fd_bound(len(data), extended)
    bits, n = _region(arb, data, extended, remote, dlc)
    return n + _stuff_count(bits, n) + TRAILER_BITS


def fd_bound(n: int, extended: bool) -> int:
    """An FD frame of ``n`` bytes timed as the worst case of a classical frame with its
    data at the nominal rate (no bit-rate switch): an upper bound, not its exact bits."""
    stuffed = (54 if extended else 34) + 8 * n
    return stuffed + (stuffed - 1) // 4 + TRAILER_BITS


def arbitration_key(arb: int, extended: bool, remote: bool) -> int:
    """The arbitration field as the bus compares it, dominant (0) winning: the lower key
    wins. Base id first; then RTR of a standard frame against SRR (always recessive) of
    an extended one, then IDE: a standard data frame beats its remote frame, and both
    beat an extended frame of the same base id (Bosch CAN 2.0 part B, section 3.1.1)."""
    if not extended:
        return ((arb & 0x7FF) << 21) | ((1 if remote else 0) << 20)
    base, ext = (arb >> 18) & 0x7FF, arb & 0x3FFFF
    return (base << 21) | (1 << 20) | (1 << 19) | (ext << 1) | (1 if remote else 0)
