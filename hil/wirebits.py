"""The bits on the wire of many frames at once: :func:`protocol.canwire.frame_bits` in
numpy, for the account of a whole ``can.log`` at the end of a run (:mod:`hil.bitrate`).

Frame by frame, a 180-s run's 26 000 frames took 0.13 s of the launcher's end (most of
them are seen once: a torque or an estimate repeats rarely). Here the frames of one
shape (standard or extended, data or remote, payload length) go through the same
steps as ``canwire`` in columns: the CRC-15 a byte at a time through
:data:`protocol.canwire.CRC_TABLE`, then the stuff bits a byte at a time through
:func:`protocol.canwire.stuff_steps`. The same integers (``tests/hil/test_bitrate.py``
compares every frame with ``frame_bits``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from protocol.canwire import CRC_TABLE, TRAILER_BITS, frame_bits, stuff_steps

I64 = npt.NDArray[np.int64]
_FLAG_EXT, _FLAG_RTR, _FLAG_ERR, _FLAG_FD = 1, 2, 4, 8
_CRC: I64 = np.array(CRC_TABLE, dtype=np.int64)


def _table(n: int) -> tuple[I64, I64]:
    """:func:`stuff_steps` of ``n`` as two arrays: stuff bits, next state."""
    steps = np.array(stuff_steps(n), dtype=np.int64)
    return steps[:, 0].copy(), steps[:, 1].copy()


def many_frame_bits(
    arbs: Sequence[int], flags: Sequence[int], dlcs: Sequence[int], datas: Sequence[bytes]
) -> I64:
    """``frame_bits`` of each frame (relay record flags: 1 ext, 2 RTR, 4 error, 8 FD;
    a remote frame's payload is empty), as one array."""
    n = len(arbs)
    out = np.zeros(n, dtype=np.int64)
    shapes: dict[tuple[int, int], list[int]] = {}
    for i in range(n):
        f = flags[i]
        if f & (_FLAG_ERR | _FLAG_FD):  # not modelled bit by bit: frame_bits says how
            out[i] = frame_bits(arbs[i], datas[i], extended=bool(f & _FLAG_EXT),
                                remote=bool(f & _FLAG_RTR), dlc=dlcs[i], error=bool(f & 4),
                                fd=bool(f & 8))  # fmt: skip
        else:
            shapes.setdefault((f, len(datas[i])), []).append(i)
    for (f, m), rows in shapes.items():
        idx = np.array(rows, dtype=np.int64)
        arb = np.array([arbs[i] for i in rows], dtype=np.int64)
        dlc = np.array([dlcs[i] for i in rows], dtype=np.int64)
        data = np.frombuffer(b"".join(datas[i] for i in rows), dtype=np.uint8)
        data = data.reshape(len(rows), m)
        out[idx] = _classical(arb, dlc, data, bool(f & _FLAG_EXT), bool(f & _FLAG_RTR))
    return out


def _classical(arb: I64, dlc: I64, data: npt.NDArray[np.uint8], ext: bool, rtr: bool) -> I64:
    """Classical frames of one shape: canwire's ``_header``, ``_region`` (CRC) and
    ``_stuff_count``, column by column."""
    r = 1 if rtr else 0
    if ext:
        base, low = (arb >> 18) & 0x7FF, arb & 0x3FFFF
        head, nh = (base << 27) | (3 << 25) | (low << 7) | (r << 6) | (dlc & 0xF), 39
    else:
        head, nh = ((arb & 0x7FF) << 7) | (r << 6) | (dlc & 0xF), 19
    hb = (nh + 7) // 8  # the header in whole bytes, zeros in front: the CRC is unchanged
    shifts = 8 * np.arange(hb - 1, -1, -1, dtype=np.int64)
    msg = np.hstack([((head[:, None] >> shifts) & 0xFF).astype(np.uint8), data])
    reg = np.zeros(len(arb), dtype=np.int64)
    for j in range(msg.shape[1]):
        reg = ((reg << 8) & 0x7FFF) ^ _CRC[((reg >> 7) ^ msg[:, j]) & 0xFF]
    crc_bits = ((reg[:, None] >> np.arange(14, -1, -1, dtype=np.int64)) & 1).astype(np.uint8)
    region = np.hstack([np.unpackbits(msg, axis=1)[:, 8 * hb - nh :], crc_bits])
    length = region.shape[1]  # SOF..CRC sequence: nh + 8 m + 15
    head_n = length % 8
    count = np.zeros(len(arb), dtype=np.int64)
    state = np.zeros(len(arb), dtype=np.int64)
    if head_n:  # the first length mod 8 bits, from state 0 (no bit yet)
        c, s = _table(head_n)
        first = region[:, :head_n].astype(np.int64) @ (1 << np.arange(head_n - 1, -1, -1))
        count, state = c[first], s[first]
    c8, s8 = _table(8)
    for col in np.packbits(region[:, head_n:], axis=1).T:
        step = (state << 8) | col
        count += c8[step]
        state = s8[step]
    total: I64 = length + count + TRAILER_BITS
    return total
