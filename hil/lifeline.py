"""No child outlives the command that started it, whatever kills the command.

Linux: ``prctl(PR_SET_PDEATHSIG, sig)`` asks the kernel to send ``sig`` to a process
when the thread that started it exits, ``kill -9`` included. It must be set in the
child; the child then checks that its parent is still the one that started it
(the parent may have died before the request took effect).

* ``python -m hil ...`` children (the bus, the emulator, the controller) get
  :data:`ENV` in their environment (:func:`child_env`); ``hil.cli.main`` calls
  :func:`from_env` first thing. SIGTERM: a node's clean, safe stop.
* pool workers (``dualcan montecarlo``) call :func:`die_with_parent` with SIGKILL in
  their initializer: a worker has nothing to save. When the last of them is gone, the
  multiprocessing resource tracker reads end-of-file on its pipe and exits too.
* other programs (cyclictest) get :func:`preexec` as ``preexec_fn``.

Elsewhere (not Linux) these do nothing and say so by returning False.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable

#: environment variable naming the parent's pid (and the signal) for ``python -m hil``
ENV = "DUALCAN_DIE_WITH_PARENT"
PR_SET_PDEATHSIG = 1


def die_with_parent(sig: int = signal.SIGTERM, parent: int | None = None) -> bool:
    """Have the kernel send ``sig`` to this process when its parent dies.

    ``parent``: the pid that started this process; if the parent is already another
    process (the starter died first, this process was re-parented), ``sig`` is sent
    now. Returns whether the request is in place.
    """
    if sys.platform != "linux":
        return False
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        ok = bool(libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0)
    except (OSError, AttributeError):
        return False
    if ok and parent is not None and os.getppid() != parent:
        os.kill(os.getpid(), sig)
    return ok


def child_env(env: dict[str, str], sig: int = signal.SIGTERM) -> dict[str, str]:
    """``env`` for a ``python -m hil`` child that must die (by ``sig``) with this process."""
    return {**env, ENV: f"{os.getpid()}:{int(sig)}"}


def from_env() -> bool:
    """In a ``python -m hil`` child: honour :data:`ENV` (then remove it, so the
    child's own children are not tied to the wrong parent)."""
    value = os.environ.pop(ENV, None)
    if not value:
        return False
    try:
        pid, sig = (int(x) for x in value.split(":"))
    except ValueError:
        return False
    return die_with_parent(sig, pid)


def preexec(sig: int = signal.SIGKILL) -> Callable[[], None]:
    """A ``preexec_fn`` for a program that cannot ask itself (e.g. cyclictest)."""
    parent = os.getpid()

    def in_child() -> None:  # pragma: no cover - runs in the child, before exec
        die_with_parent(sig, parent)

    return in_child
