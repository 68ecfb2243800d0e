"""The ``dualcan`` command line.

Each subcommand lives in its own module ``hil.cli.<name>`` exposing
``add_arguments(parser)`` and ``run(args) -> int``: it parses, validates, calls the
shared orchestration or a study, and prints; no subcommand module imports another.
Modules are imported only when their subcommand is chosen, so ``dualcan --help`` is
instant.

Exit codes (the README's table): 0 success, 1 the run failed (the message names the
fault class), 2 user error (bad arguments or configuration: one line naming the
problem, never a traceback), 130 stopped by SIGINT/SIGTERM, and for ``controller``
alone the firmware's fault classes 3-11 (:class:`firmware.faults.Fault`).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import signal
import sys
from collections.abc import Sequence

from hil import lifeline
from protocol.configtools import ConfigError
from protocol.errors import BusOpenError

#: name -> (module, one-line help). Order is the order shown by ``--help``.
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("hil.cli.run", "HIL dry run: bus + emulator + controller processes, with outputs"),
    "sim": ("hil.cli.sim", "one trial in one process (no CAN), prints the paper's cost"),
    "montecarlo": ("hil.cli.montecarlo", "the paper's Monte Carlo comparison (Table I, Fig. 2)"),
    "jitter": ("hil.cli.jitter", "realtime loop timing over CAN, compared with cyclictest"),
    "bus": (
        "hil.cli.bus",
        "run the embedded default bus (the relay on a Unix socket; or python-can-remote)",
    ),
    "emulator": ("hil.cli.emulator", "the plant-emulator node (two ODrive-like axes + robot)"),
    "controller": ("hil.cli.controller", "the firmware node (dual adaptive controller)"),
    "fuzz": ("hil.cli.fuzz", "a hostile node: floods and malformed frames"),
    "replay": ("hil.cli.replay", "re-run the firmware core on a recorded CAN log and compare"),
}


def _fill_whole_words(text: str, width: int, indent: str) -> str:
    """argparse's paragraph fill, but never breaking a word at a hyphen (a path such as
    /tmp/pytest-of-root/... stays whole, to be copied)."""
    import textwrap

    text = " ".join(text.split())
    return textwrap.fill(
        text, width, initial_indent=indent, subsequent_indent=indent, break_on_hyphens=False
    )


class _TopFormatter(argparse.HelpFormatter):
    def _fill_text(self, text: str, width: int, indent: str) -> str:
        return _fill_whole_words(text, width, indent)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's default in its help, the cantools way.

    argparse's formatter appends ``(default: %(default)s)``; this one leaves alone a
    help text that already says what the default is (an option whose default is
    computed, ``None`` in argparse, must say it in words) and flags that are off
    unless given.
    """

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        return _fill_whole_words(text, width, indent)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or action.nargs == 0 or action.default is None:
            return text
        return super()._get_help_string(action) or text


def package_version() -> str:
    """The installed distribution's version (the package metadata), else 'unknown'."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("dualcan")
    except PackageNotFoundError:  # pragma: no cover - running from a bare source tree
        return "unknown"


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors one line (``dualcan run: error: ...``, exit 2) like
    every other user error, instead of the whole usage before it."""

    def error(self, message: str) -> None:  # type: ignore[override]
        text = " ".join(message.split())  # argparse may wrap a long message
        self.exit(2, f"{self.prog}: error: {text} (see '{self.prog} --help')\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    from hil.docpaths import docs_line

    docs = docs_line()
    parser = _Parser(
        prog="dualcan",
        formatter_class=_TopFormatter,
        description="Dual adaptive control of a differential-drive robot over CAN "
        "(Bugeja & Fabri). Firmware, plant emulator, HIL dry runs, timing, Monte Carlo.",
        epilog="Run 'dualcan COMMAND --help' for a command's options. "
        "Exit codes: 0 ok, 1 run failed, 2 usage/config error, 130 interrupted; "
        f"controller: 3-11 its fault class. {docs}.",
    )
    parser.add_argument("--version", action="version", version=f"dualcan {package_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(
            name, help=help_, description=help_, epilog=f"{docs}.", formatter_class=HelpFormatter
        )
        if only is None or name == only:
            mod = importlib.import_module(module)
            _raise_if_interrupted()
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
    return parser


def _handled_interrupt() -> None:
    """CPython (3.11) may keep a flag that a KeyboardInterrupt went unhandled (seen
    when it lands while the command's modules are imported) and then end the process
    by SIGINT, whatever exit code was asked for; this one was handled: clear the flag."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.c_int.in_dll(ctypes.pythonapi, "_Py_UnhandledKeyboardInterrupt").value = 0


#: Set by the interrupt handlers below: a signal asked this command to stop.
_interrupted = False


def _terminated(_signum: int, _frame: object) -> None:
    """SIGTERM and SIGINT, for a command that does not handle them itself: as Ctrl-C,
    and remembered, since a library's bare ``except:`` may swallow the
    KeyboardInterrupt while the command's modules are imported."""
    global _interrupted
    _interrupted = True
    raise KeyboardInterrupt


def _raise_if_interrupted() -> None:
    """An interrupt that arrived while imports ran, and was swallowed there, still stops."""
    if _interrupted:
        raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    global _interrupted
    _interrupted = False  # each call starts unasked (tests call main in one process)
    lifeline.from_env()  # a child of a dualcan command dies with it (hil.lifeline)
    own_process = argv is None  # the command line's (dualcan, python -m hil), not a test's
    argv = list(sys.argv[1:] if argv is None else argv)
    chosen = next((a for a in argv if not a.startswith("-")), None)
    old_term = signal.getsignal(signal.SIGTERM)
    if old_term is signal.SIG_DFL:  # as Ctrl-C: exit 130, outputs written
        signal.signal(signal.SIGTERM, _terminated)
    old_int = signal.getsignal(signal.SIGINT)
    if old_int is signal.default_int_handler:  # Python's own, remembered as well
        signal.signal(signal.SIGINT, _terminated)
    try:
        code = _main(argv, chosen)
        if code == 130:  # the command handled an interrupt itself
            _handled_interrupt()
        return code
    except KeyboardInterrupt:  # also while the command's modules are imported
        print(f"dualcan {chosen if chosen in COMMANDS else ''}: interrupted", file=sys.stderr)
        _handled_interrupt()
        return 130
    except BrokenPipeError:  # the reader of our output left (`dualcan run | head -1`)
        return _reader_gone()
    finally:
        if old_term is signal.SIG_DFL:
            signal.signal(signal.SIGTERM, old_term)
        if old_int is signal.default_int_handler:
            signal.signal(signal.SIGINT, old_int)
        if own_process:
            lifeline.exit_without_collecting()


def _reader_gone() -> int:
    """Stop as a command whose reader has gone does (SIGPIPE's exit status, 141), with no
    traceback; the command's own clean-up (nodes stopped, outputs written) has run on
    the way out. Standard output goes to /dev/null, so the interpreter's final flush
    finds nothing to fail on."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
    return 128 + signal.SIGPIPE


def _main(argv: list[str], chosen: str | None) -> int:
    only = chosen if chosen in COMMANDS else "__none__"
    parser = build_parser(only=only)
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # named by the command's parser, not the top one
        name = f"dualcan {args.command}" if getattr(args, "command", None) else "dualcan"
        print(
            f"{name}: error: unrecognized arguments: {' '.join(unknown)} (see '{name} --help')",
            file=sys.stderr,
        )
        return 2
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    _raise_if_interrupted()
    try:
        from hil.cli.tables import check_every_table

        check_every_table(getattr(args, "config", None))
        return int(args._run(args))
    except (ConfigError, BusOpenError) as exc:
        print(f"dualcan {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
