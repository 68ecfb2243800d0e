"""Reading a dualcan ``run.mcap`` back: its raw CAN frames as python-can messages.

Uses the ``mcap`` package (the viz extra). The frames come from the
``/can/frames`` channel (``dualcan.CanFrame``, JSON) in the order they were
written (the channel's sequence numbers), with the capture timestamps of can.log:
what :func:`hil.replay.log.load_log` needs to replay a recording bit for bit.

A file cut by a crash (no summary or footer: the recording of a ``kill -9``-ed run,
:mod:`hil.recording.stream`) is read linearly up to its last complete record.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

import can

from hil.recording.channels import T_FRAMES, message_from_frame

MISSING_READER = "reading MCAP needs the mcap package (pip install 'dualcan[viz]')"


class McapFrameReader:
    """Iterates the raw frames of a recording; ``stop()`` closes the file."""

    def __init__(self, path: str | Path) -> None:
        try:
            from mcap.reader import make_reader
        except ImportError:
            raise ValueError(MISSING_READER) from None
        self._fh = open(path, "rb")  # noqa: SIM115 - closed by stop()
        try:
            self.complete = _ends_with_magic(self._fh)
            self._reader = make_reader(self._fh)
            self._reader.get_header()
        except Exception:
            self._fh.close()
            raise

    def _records(self) -> Iterator[tuple[Any, Any, Any]]:
        if self.complete:
            yield from self._reader.iter_messages(topics=[T_FRAMES], log_time_order=False)
            return
        from mcap.exceptions import McapError
        from mcap.reader import NonSeekingReader

        self._fh.seek(0)
        try:
            yield from NonSeekingReader(self._fh).iter_messages(
                topics=[T_FRAMES], log_time_order=False
            )
        except (McapError, EOFError, ValueError, struct.error):
            return  # the cut: what came before it is all there is

    def __iter__(self) -> Iterator[can.Message]:
        found = False
        for _schema, channel, msg in self._records():
            found = True
            if channel.message_encoding != "json":
                raise ValueError(f"{T_FRAMES}: expected json, got {channel.message_encoding}")
            yield message_from_frame(json.loads(msg.data))
        if not found:
            raise ValueError(f"no {T_FRAMES} channel with frames (not a dualcan recording?)")

    def stop(self) -> None:
        self._fh.close()


def _ends_with_magic(fh: BinaryIO) -> bool:
    """The file ends with MCAP's magic: it was finished (footer written)."""
    size = fh.seek(0, os.SEEK_END)
    if size < 16:
        fh.seek(0)
        return False
    fh.seek(size - 8)
    tail = fh.read(8)
    fh.seek(0)
    return tail == b"\x89MCAP0\r\n"
