"""Node status files: a small JSON object rewritten atomically (temp file + rename).

Shared by every node so the Docker health check (``python -m hil.health``) can read
any of them. ``time`` is Unix time of the write; ``fault`` is null or a fault label.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from protocol import strictjson


def write_status(path: str | os.PathLike[str], **fields: Any) -> None:
    """Atomically replace the status file at ``path`` with ``fields`` as JSON.

    ``time`` defaults to now; ``fault`` defaults to None. Unencodable values are
    written as ``str()``. The parent directory is created if missing.
    """
    target = Path(path)
    record: dict[str, Any] = {"fault": None, **fields}
    record.setdefault("time", time.time())
    text = strictjson.dumps(record, indent=None, sort_keys=True) + "\n"
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


class StatusWriter:
    """Rate-limited status file: ``update(**fields)`` writes at most every ``period_s``."""

    def __init__(self, path: str | os.PathLike[str] | None, node: str, period_s: float = 0.5):
        self.path = path
        self.node = node
        self.period = period_s
        self._last = -1e18

    def due(self) -> bool:
        """An :meth:`update` now would write (a file, and its period has passed): a
        caller may skip building the fields otherwise."""
        return self.path is not None and time.monotonic() - self._last >= self.period

    def update(self, force: bool = False, **fields: Any) -> None:
        if self.path is None:
            return
        now = time.monotonic()
        if force or now - self._last >= self.period:
            self._last = now
            with contextlib.suppress(OSError):  # a status file must never take a node down
                write_status(self.path, node=self.node, **fields)
