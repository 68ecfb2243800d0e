"""The secret a python-can-remote bus server demands of every client (``--interface remote``).

python-can-remote has no authentication: anyone who reaches the port drives the motors,
and on one machine every local user reaches ``127.0.0.1``. So our server
(:class:`protocol.remoteserver.EmbeddedBusServer`) refuses a WebSocket upgrade that does not
carry its token (HTTP 401), and never serves without one:

* the server takes ``$DUALCAN_BUS_TOKEN`` if set, else draws 256 random bits
  (:func:`secrets.token_urlsafe`), and writes the token to a file of mode 0600
  (``--token-file``, default :func:`default_token_path`: ``remote-<port>.token`` in the
  user-only directory of the relay's socket, mode 0700), removed when it stops;
* our client (:class:`protocol.remote.RemoteBus`) sends it in the ``X-Dualcan-Token``
  header, from (first found): ``token=`` (python-can config key ``token``),
  ``$DUALCAN_BUS_TOKEN``, the file ``$DUALCAN_BUS_TOKEN_FILE``, the default file for the
  URL's port. So the same user's clients on the same machine need nothing; another
  user cannot read the file; containers share the file on a volume. A browser (the trace
  page) may give it in the URL instead: ``ws://127.0.0.1:54701/?token=...``. The token
  never goes on a command line (``ps`` shows those to every user).

A token file that others may read, or that is not ours, is refused (one line).
"""

from __future__ import annotations

import contextlib
import hmac
import os
import secrets
import stat
import urllib.parse
from pathlib import Path
from typing import Final

from protocol.errors import BusOpenError

__all__ = [
    "ENV_TOKEN",
    "ENV_TOKEN_FILE",
    "TOKEN_HEADER",
    "client_token",
    "default_token_path",
    "read_token",
    "server_token",
    "token_matches",
    "write_token",
]

ENV_TOKEN: Final = "DUALCAN_BUS_TOKEN"
ENV_TOKEN_FILE: Final = "DUALCAN_BUS_TOKEN_FILE"
TOKEN_HEADER: Final = "X-Dualcan-Token"
TOKEN_QUERY: Final = "token"  #: ws://host:port/?token=... (browsers cannot set headers)


def default_token_path(port: int) -> Path:
    """``remote-<port>.token`` beside the relay's default socket (a 0700 directory)."""
    from protocol.relaybus import default_socket_path

    return Path(default_socket_path()).parent / f"remote-{port}.token"


def server_token() -> str:
    """``$DUALCAN_BUS_TOKEN``, else a fresh random one."""
    return os.environ.get(ENV_TOKEN, "").strip() or secrets.token_urlsafe(32)


def _private_dir(d: Path) -> None:
    try:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = d.stat()
    except OSError as exc:
        raise BusOpenError(f"cannot create the token directory {d}: {exc.strerror}") from exc
    if st.st_uid != os.getuid():
        raise BusOpenError(f"token directory {d} belongs to uid {st.st_uid}, not to this user")


def write_token(path: str | os.PathLike[str], token: str) -> Path:
    """Write ``token`` to ``path`` as a file of mode 0600 (born so: a temporary file
    renamed into place, never a window with wider modes); its directory is created
    0700 if missing and must be this user's."""
    p = Path(path)
    _private_dir(p.parent)
    tmp = p.with_name(f".{p.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    try:
        with os.fdopen(fd, "w", encoding="ascii") as fh:
            fh.write(token + "\n")
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return p


def read_token(path: str | os.PathLike[str]) -> str:
    """The token in ``path``; refused if the file is not a regular file of this user
    that only this user can read."""
    p = Path(path)
    try:
        st = p.lstat()
        if not stat.S_ISREG(st.st_mode):
            raise BusOpenError(f"bus token file {p} is not a regular file")
        if st.st_uid != os.getuid() or st.st_mode & 0o077:
            raise BusOpenError(
                f"bus token file {p} must belong to this user with mode 0600 "
                f"(it has uid {st.st_uid}, mode {stat.S_IMODE(st.st_mode):04o})"
            )
        token = p.read_text(encoding="ascii").strip()
    except OSError as exc:
        raise BusOpenError(f"cannot read the bus token file {p}: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise BusOpenError(f"bus token file {p} is not a token (not ASCII)") from exc
    if not token:
        raise BusOpenError(f"bus token file {p} is empty")
    return token


def client_token(url: str, token: str | None = None) -> str | None:
    """The token a client sends to the server at ``url`` (see the module doc), or None."""
    if token:
        return token
    env = os.environ.get(ENV_TOKEN, "").strip()
    if env:
        return env
    env_file = os.environ.get(ENV_TOKEN_FILE, "").strip()
    if env_file:
        return read_token(env_file)
    port = urllib.parse.urlparse(url if "://" in url else "ws://" + url).port
    if port is not None:
        p = default_token_path(port)
        try:
            found = p.exists()
        except PermissionError:  # another user's directory: no token for us
            found = False
        if found:
            return read_token(p)
    return None


def token_matches(expected: str, given: str | None) -> bool:
    """Constant-time comparison (no timing oracle on the token)."""
    return given is not None and hmac.compare_digest(expected.encode(), given.encode())


def request_token(headers: object, path: str) -> str | None:
    """The token of an HTTP request: the header, else the URL's ``?token=``."""
    get = getattr(headers, "get", None)
    given = get(TOKEN_HEADER) if get is not None else None
    if given:
        return str(given).strip()
    q = urllib.parse.parse_qs(urllib.parse.urlsplit(path).query)
    vals = q.get(TOKEN_QUERY)
    return vals[0] if vals else None
