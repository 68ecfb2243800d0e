"""The relay bus's CAN log, and its log pipe: every frame of the bus, in the bus's order.

:class:`CanLog` is can.log as the relay writes it: a candump ``-L`` line per frame, the
lines of what one wake-up relayed made after its frames are forwarded (not between the
two frames of a torque pair), in order, flushed at least every ``flush_period`` seconds.

With direct delivery (:mod:`protocol.relay`, docs/protocol.md "Direct delivery") the
clients send their frames to each other, so the relay no longer sees them go by. Every
sender writes each frame record into this one pipe before it sends the frame (one
80-byte ``write``, atomic below ``PIPE_BUF``), and the relay writes into it what it
forwards itself, before forwarding: a frame is in the pipe before anyone can have
answered it, so the pipe's order is the bus's. The relay reads it on a timer
(:meth:`LogPipe.read`), which wakes no one per frame.

A sender that finds the pipe full loses that line and writes an overrun record (kind 4,
``u32`` lines lost) before its next frame record; the relay counts them. The pipe is a
byte stream: a record that is not a frame or an overrun record ends that read (the rest
of it cannot be framed) and is counted.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from collections.abc import Callable
from typing import Final

from protocol.errors import BusOpenError
from protocol.relayrecord import (
    FRAME_SIZE,
    KIND_FRAME,
    KIND_OVERRUN,
    OVERRUN,
    candump_line,
    frame_problem,
)

__all__ = ["PIPE_SIZE", "CanLog", "LogPipe"]

PIPE_SIZE: Final = 1 << 20  #: requested capacity [bytes] (the kernel may cap it)
_F_SETPIPE_SZ: Final = 1031


class CanLog:
    """can.log at ``path``, channel field ``channel``; BusOpenError if it cannot be made."""

    def __init__(self, path: str | os.PathLike[str], channel: str, flush_period: float) -> None:
        try:
            self._f = open(path, "w", encoding="ascii", buffering=1 << 16)  # noqa: SIM115
        except OSError as exc:
            raise BusOpenError(f"cannot write the CAN log {path}: {exc.strerror}") from exc
        self.channel = channel
        self.flush_period = flush_period
        self._due = time.monotonic() + flush_period
        self._records: list[bytes] = []  #: taken since the lines were last written

    def add(self, rec: bytes | memoryview) -> None:
        """A frame record to log (a copy: ``rec`` may view a buffer used again)."""
        self._records.append(bytes(rec))

    def write(self) -> None:
        """The lines of the records taken since the last call, in order; a flush if due."""
        if self._records:
            ch = self.channel
            self._f.write("".join([candump_line(r, ch) for r in self._records]))
            self._records.clear()
        if time.monotonic() >= self._due:
            self._f.flush()
            self._due = time.monotonic() + self.flush_period

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._due = 0.0
            self.write()
            self._f.close()


class LogPipe:
    """The pipe (both ends non-blocking; the write end is handed to direct clients) and
    what was read from it: ``lost`` lines (writers found it full), ``corrupt`` reads."""

    def __init__(self) -> None:
        self.r, self.w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        for size in (PIPE_SIZE, 1 << 18):  # Linux's default is 64 KiB; fs.pipe-max-size
            with contextlib.suppress(OSError):
                fcntl.fcntl(self.w, _F_SETPIPE_SZ, size)
                break
        self.lost = 0  #: frames whose record did not fit the pipe (told by their writers)
        self.corrupt = 0  #: reads cut short by a malformed record
        self._carry = b""  #: a record cut by the end of a read

    def write(
        self, rec: bytes | bytearray | memoryview, line: Callable[[memoryview], None]
    ) -> None:
        """A record the relay forwards, into the pipe; if it is full, what it holds is
        read first (each frame to ``line``)."""
        for _ in range(2):
            try:
                os.write(self.w, rec)
                return
            except BlockingIOError:
                self.read(line)
        self.lost += 1

    def read(self, line: Callable[[memoryview], None]) -> int:
        """Read what the pipe holds: each frame record, in order, to ``line``; overrun
        records counted in :attr:`lost`. Returns the frames read."""
        data = self._carry
        while True:
            try:
                chunk = os.read(self.r, PIPE_SIZE)
            except (BlockingIOError, InterruptedError):
                break
            if not chunk:
                break
            data += chunk
        self._carry = b""
        view, i, end, frames = memoryview(data), 0, len(data), 0
        while i < end:
            kind = data[i]
            if kind == KIND_FRAME and end - i >= FRAME_SIZE:
                rec = view[i : i + FRAME_SIZE]
                if frame_problem(rec, FRAME_SIZE) is not None:
                    self.corrupt += 1
                    break
                line(rec)
                frames += 1
                i += FRAME_SIZE
            elif kind == KIND_OVERRUN and end - i >= OVERRUN.size:
                self.lost += OVERRUN.unpack_from(data, i)[1]
                i += OVERRUN.size
            elif kind in (KIND_FRAME, KIND_OVERRUN):
                self._carry = bytes(view[i:])  # the rest of it is still on its way
                break
            else:
                self.corrupt += 1
                break
        return frames

    def close(self) -> None:
        for fd in (self.r, self.w):
            with contextlib.suppress(OSError):
                os.close(fd)
