"""Where a dualcan relay's socket is: the default path, the sockets of this user that a
relay serves now, and why one cannot be joined (:mod:`protocol.relaybus`, whose
names these are: it re-exports them). Its own room because it changes with where
relays live, not with the records or the python-can contract."""

from __future__ import annotations

import glob
import os
import socket
import stat
import tempfile
from pathlib import Path
from typing import Final

ENV_BUS: Final = "DUALCAN_BUS"  #: a socket path (or, with ``://``, a python-can-remote URL)
SOCKET_NAME: Final = "bus.sock"


def default_socket_path() -> str:
    """``$DUALCAN_BUS`` if it is a path, else ``$XDG_RUNTIME_DIR/dualcan/bus.sock``,
    else ``/tmp/dualcan-<uid>/bus.sock`` (a directory only this user may enter)."""
    env = os.environ.get(ENV_BUS, "").strip()
    if env and "://" not in env:
        return env
    runtime = os.environ.get("XDG_RUNTIME_DIR", "")
    if runtime and Path(runtime).is_dir():
        return str(Path(runtime) / "dualcan" / SOCKET_NAME)
    return f"/tmp/dualcan-{os.getuid()}/{SOCKET_NAME}"


def candidate_sockets() -> list[str]:
    """This user's relay sockets that may be listening (their order of discovery)."""
    found = [default_socket_path()]
    for d in {tempfile.gettempdir(), "/tmp"}:
        found += sorted(glob.glob(os.path.join(d, "dualcan-run-*", SOCKET_NAME)))
        found += sorted(glob.glob(os.path.join(d, f"dualcan-{os.getuid()}", "*.sock")))
    runtime = os.environ.get("XDG_RUNTIME_DIR", "")
    if runtime:
        found += sorted(glob.glob(os.path.join(runtime, "dualcan", "*.sock")))
    return list(dict.fromkeys(found))


def relay_listens(path: str) -> bool:
    """A socket of this user at ``path`` accepts a connection (a relay serves it)."""
    try:
        st = os.stat(path)
    except OSError:
        return False
    if not stat.S_ISSOCK(st.st_mode) or st.st_uid != os.getuid():
        return False
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        probe.settimeout(0.5)
        probe.connect(path)
        return True
    except OSError:
        return False
    finally:
        probe.close()


def connect_error(path: str, exc: OSError) -> str:
    if isinstance(exc, FileNotFoundError | ConnectionRefusedError):
        why = "no bus relay listening (start one with 'dualcan bus')"
    elif isinstance(exc, PermissionError):
        why = "permission denied (the relay's socket belongs to another user)"
    elif isinstance(exc, TimeoutError):
        why = "timed out"
    else:
        why = exc.strerror or f"{type(exc).__name__}: {exc}"
    return f"cannot connect to the CAN bus relay at {path}: {why}"
