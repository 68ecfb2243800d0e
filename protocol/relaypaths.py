"""Where a dualcan relay's socket is: the default path, the sockets of this user that a
relay serves now, why one cannot be joined (:mod:`protocol.relaybus`, whose names these
are: it re-exports them), and its directory made safe to serve in. Its own room because
it changes with where relays live, not with the records or the python-can contract."""

from __future__ import annotations

import glob
import os
import socket
import stat
import tempfile
from pathlib import Path
from typing import Final

from protocol.errors import BusOpenError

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


def prepare_socket_dir(path: str | os.PathLike[str]) -> Path:
    """Make ``path``'s directory (mode 0700) and check that only this user can enter it;
    remove a stale socket left at ``path``. Returns ``path``."""
    p = Path(path)
    if len(os.fsencode(p)) > 107:
        raise BusOpenError(f"socket path too long for a Unix socket (max 107 bytes): {p}")
    d = p.parent
    try:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = d.stat()
    except OSError as exc:
        raise BusOpenError(f"cannot create the bus socket directory {d}: {exc.strerror}") from exc
    if st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise BusOpenError(
            f"bus socket directory {d} must belong to this user with mode 0700 "
            f"(it has uid {st.st_uid}, mode {stat.S_IMODE(st.st_mode):04o})"
        )
    if p.exists() or p.is_symlink():
        if not stat.S_ISSOCK(p.lstat().st_mode):
            raise BusOpenError(f"{p} exists and is not a socket")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            probe.connect(str(p))
        except OSError:
            p.unlink()  # stale: nobody listens
        else:
            raise BusOpenError(f"a bus relay already listens on {p} (another 'dualcan bus'?)")
        finally:
            probe.close()
    return p
