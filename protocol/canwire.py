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

import re
from typing import Final

__all__ = [
    "ERROR_FRAME_BITS",
    "TRAILER_BITS",
    "arbitration_key",
    "crc15",
    "fd_bound",
    "frame_bits",
    "stuff_bit_count",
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


def crc15(bits: str) -> int:
    """The CRC-15 of a destuffed bit stream (SOF..data, ``"0"``/``"1"``), the shift
    register of the Bosch CAN 2.0 spec, section 3.1.1: ``CRC_RG`` shifted left, xor
    0x4599 when the bit shifted in differs from ``CRC_RG(14)``. Whole bytes of the
    stream's tail go through :data:`_TABLE`, the head bit by bit."""
    head = len(bits) % 8
    reg = 0
    for b in bits[:head]:
        nxt = (b == "1") ^ ((reg >> 14) & 1)
        reg = (reg << 1) & 0x7FFF
        if nxt:
            reg ^= CRC15_POLY
    for i in range(head, len(bits), 8):
        reg = ((reg << 8) & 0x7FFF) ^ _TABLE[((reg >> 7) ^ int(bits[i : i + 8], 2)) & 0xFF]
    return reg


def _header(arb: int, extended: bool, remote: bool, dlc: int) -> str:
    """SOF through DLC: the arbitration field and the control field."""
    rtr = "1" if remote else "0"
    if not extended:  # SOF, id 11, RTR, IDE=0, r0=0, DLC
        return f"0{arb & 0x7FF:011b}{rtr}00{dlc & 0xF:04b}"
    base, ext = (arb >> 18) & 0x7FF, arb & 0x3FFFF  # SRR=1, IDE=1, then r1=r0=0
    return f"0{base:011b}11{ext:018b}{rtr}00{dlc & 0xF:04b}"


def stuffed_region(
    arb: int, data: bytes, *, extended: bool = False, remote: bool = False, dlc: int | None = None
) -> str:
    """The destuffed bits SOF..CRC sequence of a classical frame, the CRC computed."""
    n = len(data) if dlc is None else dlc
    bits = _header(arb, extended, remote, n)
    if not remote and data:
        bits += f"{int.from_bytes(data, 'big'):0{8 * len(data)}b}"
    return bits + f"{crc15(bits):015b}"


_RUNS: Final = re.compile("0+|1+")


def stuff_bit_count(bits: str) -> int:
    """Stuff bits a transmitter inserts into ``bits`` (section 5): one after every run of
    five equal bits, the stuff bit itself starting the next run. Run by run: a run of
    ``L`` equal bits that a stuff bit of its value precedes (``carry`` 1) is stuffed
    first after ``5 - carry`` bits, then after every 5 more (each stuff bit, of the
    other value, restarts the count); one that ends on a stuff bit hands it on."""
    count = carry = 0
    for m in _RUNS.finditer(bits):
        left = m.end() - m.start() - (_STUFF_RUN - carry)
        if left < 0:
            carry = 0
            continue
        count += 1 + left // _STUFF_RUN
        carry = 1 if left % _STUFF_RUN == 0 else 0
    return count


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
    region = stuffed_region(arb, data, extended=extended, remote=remote, dlc=dlc)
    return len(region) + stuff_bit_count(region) + TRAILER_BITS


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
