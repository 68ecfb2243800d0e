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

**The launcher's death is a bounded, ordered stop** (``kill -9`` of ``dualcan run``):
the nodes hear SIGTERM and make their safe stop (zero torques, IDLE, Estop if the drives
do not acknowledge) and write their summaries, over a bus that outlives them: the bus
process serves on until its clients have left, at most :data:`BUS_LINGER` seconds; the
recorder follows ``can.log`` until it is quiet, at most :data:`RECORDER_LINGER`. Each
child that finds its parent gone when SIGTERM arrives arms a hard bound
(:func:`bound_if_orphaned`: SIGALRM, whose default action ends the process, after its
own grace), so no child outlives the command by more than :data:`ORPHAN_BOUND`.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable

#: environment variable naming the parent's pid (and the signal) for ``python -m hil``
ENV = "DUALCAN_DIE_WITH_PARENT"
PR_SET_PDEATHSIG = 1

#: after the launcher's death: a node's safe stop and summary must be done by then [s]
NODE_GRACE = 3.0
#: ... the bus serves until its clients have left, at most this long [s]
BUS_LINGER = 3.5
#: ... the recorder follows can.log until it is quiet, at most this long [s]
RECORDER_LINGER = 4.5
#: no child outlives the command by more than this [s] (each grace, plus a hard bound)
ORPHAN_BOUND = 5.0

_parent: int | None = None  #: the pid that started this process (from_env / die_with_parent)


def die_with_parent(sig: int = signal.SIGTERM, parent: int | None = None) -> bool:
    """Have the kernel send ``sig`` to this process when its parent dies.

    ``parent``: the pid that started this process; if the parent is already another
    process (the starter died first, this process was re-parented), ``sig`` is sent
    now. Returns whether the request is in place.
    """
    global _parent
    if parent is not None:
        _parent = parent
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


def parent_gone() -> bool:
    """The process that started this one has died (this one was re-parented)."""
    return _parent is not None and os.getppid() != _parent


def bound_if_orphaned(seconds: float) -> bool:
    """If the parent is gone: end this process by SIGALRM (default action: terminate)
    ``seconds`` from now, whatever it is doing then. Call it from a SIGTERM handler, so a
    safe stop that hangs still ends. Returns whether the bound was armed."""
    if not parent_gone():
        return False
    signal.signal(signal.SIGALRM, signal.SIG_DFL)
    signal.setitimer(signal.ITIMER_REAL, max(seconds, 0.01))
    return True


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


def exit_without_collecting() -> None:
    """Only the interpreter's exit follows (a command's own process, at its end): what
    is alive now dies with the process, so the collector's last passes over it are
    skipped (``gc.freeze``; matplotlib's figure, numpy and python-can: 0.1 s of the
    launcher's exit, docs/timing.md). Objects are still released, files closed and
    ``atexit`` run as at any exit."""
    import gc

    gc.freeze()
