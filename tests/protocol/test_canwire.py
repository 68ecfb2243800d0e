"""A frame's bits on the wire: against a bit-string reference, hand-worked frames, bounds."""

from __future__ import annotations

import random

import pytest

from protocol.canwire import (
    TRAILER_BITS,
    arbitration_key,
    crc15,
    frame_bits,
    stuff_bit_count,
    stuffed_region,
)

GENERATOR = (1 << 15) | 0x4599  #: x^15+x^14+x^10+x^8+x^7+x^4+x^3+1


def reference_crc(bits: str) -> int:
    """The CRC as the spec defines it: the remainder of the stream's polynomial times
    x^15 divided by the generator, long division on Python integers."""
    rem = int(bits, 2) << 15 if bits else 0
    for shift in range(rem.bit_length() - 16, -1, -1):
        if rem >> (shift + 15) & 1:
            rem ^= GENERATOR << shift
    return rem


def reference_stuffed(bits: str) -> str:
    """The stream as sent: a stuff bit of the other value after five equal bits (the
    stuff bit counting toward the next run), built bit by bit."""
    out, run, last = [], 0, ""
    for b in bits:
        out.append(b)
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            last = "1" if b == "0" else "0"
            out.append(last)
            run = 1
    return "".join(out)


def reference_frame(arb: int, data: bytes, remote: bool = False) -> str:
    """A standard frame, SOF..CRC sequence, from the field table of CAN 2.0 part A."""
    fields = "0" + format(arb, "011b") + ("1" if remote else "0") + "0" + "0"
    fields += format(len(data), "04b")
    if not remote:
        fields += "".join(format(b, "08b") for b in data)
    return fields + format(reference_crc(fields), "015b")


def test_the_crc_is_the_polynomial_remainder() -> None:
    rng = random.Random(1)
    for n in [1, 7, 8, 19, 20, 83, 200]:
        for _ in range(50):
            bits = "".join(rng.choice("01") for _ in range(n))
            assert crc15(bits) == reference_crc(bits), bits
    assert crc15("0" * 40) == 0  # the register starts at 0


def test_stuff_bits_match_the_bit_by_bit_reference() -> None:
    rng = random.Random(2)
    for _ in range(3000):
        n = rng.randrange(1, 140)
        p = rng.choice([0.5, 0.1, 0.9])  # long runs as often as short ones
        bits = "".join("1" if rng.random() < p else "0" for _ in range(n))
        assert stuff_bit_count(bits) == len(reference_stuffed(bits)) - n, bits


@pytest.mark.parametrize("n", range(9))
def test_frames_match_the_reference_and_the_bounds(n: int) -> None:
    """Every standard data frame of n bytes: 47 + 8n bits unstuffed, at most
    ⌊(34 + 8n − 1)/4⌋ stuff bits (8 bytes: 111..135), the reference's length exactly."""
    rng = random.Random(n)
    for _ in range(400):
        arb, data = rng.randrange(0x800), bytes(rng.randrange(256) for _ in range(n))
        if rng.random() < 0.3:
            data = bytes([rng.choice([0, 255])] * n)  # the runs stuffing is about
        ref = reference_frame(arb, data)
        assert stuffed_region(arb, data) == ref
        bits = frame_bits(arb, data)
        assert bits == len(reference_stuffed(ref)) + TRAILER_BITS
        assert 47 + 8 * n <= bits <= 47 + 8 * n + (34 + 8 * n - 1) // 4


def test_a_frame_worked_by_hand() -> None:
    """Id 0, no data: SOF..DLC are 19 dominant bits and the CRC of zeros is zero, so 34
    zeros: a stuff bit after each five, 6 in all; 34 + 6 + 13 = 53 bits."""
    assert stuffed_region(0, b"") == "0" * 34
    assert frame_bits(0, b"") == 53
    # id 0x7F0 (7 ones, 4 zeros), no data: 0 1111111 0000 0 0 0 0000 then its CRC; the
    # ones need one stuff after five, the zeros one after the first five of them
    region = stuffed_region(0x7F0, b"")
    assert region[:19] == "0" + "11111110000" + "000" + "0000"
    assert frame_bits(0x7F0, b"") == 34 + stuff_bit_count(region) + TRAILER_BITS
    assert stuff_bit_count(region[:19]) == 1 + 2  # 1111111: one; 0000000+0000 (11 zeros): two


def test_8_byte_frames_span_111_to_135_bits() -> None:
    """The short end is reached: id 0x2AA with 0x55 bytes alternates from SOF to the
    data, and its CRC happens to hold no run of five: no stuff bit, 47 + 64 = 111. The
    long end needs every stuff bit to begin a run of four, its CRC too: the longest of
    a search is within it, and all-zero data, whose 64 dominant bits alone take 12
    stuff bits, is near it."""
    assert stuff_bit_count(stuffed_region(0x2AA, bytes([0x55] * 8))) == 0
    assert frame_bits(0x2AA, bytes([0x55] * 8)) == 111
    patterns = [bytes(8), bytes([0x78, 0x3C, 0x1E, 0x0F] * 2), bytes([0xF0] * 8)]
    longest = max(frame_bits(arb, d) for arb in range(0x800) for d in patterns)
    assert 111 + 12 < longest <= 135


def test_a_remote_frame_has_no_data_field_whatever_its_dlc() -> None:
    fields = "0" + format(0x009, "011b") + "1" + "00" + "1000"  # RTR recessive, DLC 8
    ref = fields + format(reference_crc(fields), "015b")
    assert stuffed_region(0x009, b"", remote=True, dlc=8) == ref
    assert frame_bits(0x009, b"", remote=True, dlc=8) == len(reference_stuffed(ref)) + 13
    assert 47 <= frame_bits(0x009, b"", remote=True, dlc=8) <= 47 + 8


def test_extended_frames_have_their_longer_header() -> None:
    """CAN 2.0 part B: SOF, base id 11, SRR 1, IDE 1, id extension 18, RTR, r1, r0, DLC."""
    arb, data = 0x1ABCDE5, bytes([0xA5, 0, 0xFF])
    fields = "0" + format(arb >> 18, "011b") + "11" + format(arb & 0x3FFFF, "018b") + "000"
    fields += "0011" + "".join(format(b, "08b") for b in data)
    ref = fields + format(reference_crc(fields), "015b")
    assert stuffed_region(arb, data, extended=True) == ref
    assert frame_bits(arb, data, extended=True) == len(reference_stuffed(ref)) + TRAILER_BITS
    bits = frame_bits(0x1ABCDE, bytes(8), extended=True)
    assert 67 + 64 <= bits <= 67 + 64 + (54 + 64 - 1) // 4


def test_arbitration_key_orders_as_the_bus_does() -> None:
    data = arbitration_key(0x009, False, False)
    rtr = arbitration_key(0x009, False, True)
    ext = arbitration_key(0x009 << 18, True, False)
    assert data < rtr < ext  # data beats remote; standard beats extended of its base id
    assert arbitration_key(0x008, False, True) < data  # a lower id wins whatever its kind
    highest_ext_below = arbitration_key((0x7FE << 18) | 0x3FFFF, True, True)
    assert arbitration_key(0x7FF, False, False) > highest_ext_below  # the base id first
