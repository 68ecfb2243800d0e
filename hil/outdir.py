"""Output paths, checked before anything starts: run folders and status files.

Two runs never share an output folder:

* a default folder (``runs/<time>-...``) is created exclusively (``mkdir`` without
  ``exist_ok``, atomic in the file system); if another run took that name, even a
  process started in the same second, the next free ``<name>-2``, ``<name>-3``, ...
  is taken;
* an explicit ``--out`` that already holds a run (any of :data:`RUN_FILES`) is
  refused unless the user says so (``--force``; ``montecarlo`` has ``--resume``).
  With ``--force`` the previous run's files are removed first, so nothing of it is
  mistaken for the new run's.

An output path that cannot be written (inside a file, an existing file, a read-only
or virtual file system) is a user error: one line, exit 2, before any process starts.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from protocol.configtools import ConfigError

#: the files a run leaves in its folder (run, sim, jitter, montecarlo): one of them
#: present means the folder holds a run
RUN_FILES = (
    "summary.json",
    "can.log",
    "results.csv",
    "campaign.json",
    "jitter.json",
    "series.npz",
    "truth.npz",
    "controller.json",
    "emulator.json",
    "timing.npz",
    "emulator_timing.npz",
    "cyclictest.npz",
    "path.png",
    "jitter.png",
    "table1.txt",
    "controller.out",
    "emulator.out",
    "bus.out",
    "recorder.out",
    "recorder.json",
    "run.mcap",
)

#: how many ``-N`` suffixes a default name may take before giving up
MAX_SUFFIX = 1000


def _why(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def new_run_dir(base: Path) -> Path:
    """Create and return a new folder ``base``, else ``base-2``, ``base-3``, ...

    Exclusive: of two processes asking for the same ``base`` at the same moment, each
    gets its own folder (``mkdir`` either creates the name or fails for both but one).
    """
    try:
        base.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create the output folder {base.parent}: {_why(exc)}") from None
    for i in range(1, MAX_SUFFIX + 1):
        candidate = base if i == 1 else base.with_name(f"{base.name}-{i}")
        try:
            candidate.mkdir()
        except FileExistsError:
            continue
        except OSError as exc:
            raise ConfigError(f"cannot create the output folder {candidate}: {_why(exc)}") from None
        _check_writable(candidate, "output folder")
        return candidate
    raise ConfigError(f"cannot create the output folder {base}: {MAX_SUFFIX} names taken")


def held_run(path: Path) -> str | None:
    """The first file of :data:`RUN_FILES` in ``path``, or None (absent, empty, unrelated)."""
    return next((name for name in RUN_FILES if (path / name).exists()), None)


def prepare_out(
    out: str | None, default: Path | None, force: bool = False, flag: str = "--force"
) -> Path:
    """The output folder of a command: ``out`` as the user gave it, else a new one
    named after ``default``; created, checked writable and free.

    ``force``: an ``out`` holding a run is emptied of that run's files and reused
    (``flag`` is the option that says so, named in the refusal).
    """
    if out is None:
        if default is None:  # pragma: no cover - programming error
            raise ValueError("prepare_out: neither out nor default")
        return new_run_dir(default)
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"--out {out}: not a folder (a file of that name exists)")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot create the folder: {_why(exc)}") from None
    held = held_run(path)
    if held is not None:
        if not force:
            raise ConfigError(
                f"--out {out}: already holds a run ({held}); choose a new folder "
                f"or add {flag} to {'continue' if flag == '--resume' else 'overwrite'} it"
            )
        if flag == "--force":
            remove_run(path)
    _check_writable(path, f"--out {out}")
    return path


def remove_run(path: Path) -> None:
    """Delete the files of a previous run in ``path`` (only those of :data:`RUN_FILES`)."""
    for name in RUN_FILES:
        try:
            (path / name).unlink(missing_ok=True)
        except OSError as exc:
            raise ConfigError(f"--out {path}: cannot remove the old {name}: {_why(exc)}") from None


def _check_writable(path: Path, what: str) -> None:
    """A file can be created in ``path`` (permissions, read-only or virtual file systems)."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".dualcan-probe-", dir=path)
    except OSError as exc:
        raise ConfigError(f"{what}: cannot write in {path}: {_why(exc)}") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)


def check_status_file(path: str | None, node: str) -> None:
    """Write a first ``starting`` status to ``path`` (``--status-file``), or say why not."""
    if path is None:
        return
    from protocol.status import write_status

    if Path(path).is_dir():
        raise ConfigError(f"--status-file {path}: is a folder, expected a file path")
    existing = next((a for a in Path(path).parents if a.exists()), None)
    if existing is not None and not existing.is_dir():
        raise ConfigError(f"--status-file {path}: {existing} is a file, not a folder")
    try:
        write_status(path, node=node, state="starting", pid=os.getpid())
    except OSError as exc:
        raise ConfigError(f"--status-file {path}: cannot write: {_why(exc)}") from None
