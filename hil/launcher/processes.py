"""The run's child processes: the node commands, their environment, starting and
stopping them, the live view beside them, and reading what they left behind."""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

from hil import lifeline
from hil.launcher.options import RunOptions

ROOT = Path(__file__).resolve().parents[2]  # the folder that holds hil/ (hil/launcher/ is two down)


def node_cmd(name: str, opts: RunOptions, iface: str, chan: str, out: Path) -> list[str]:
    cmd = [sys.executable, "-m", "hil", name, "--interface", iface, "--channel", chan]
    cmd += ["--clock", opts.clock, "--seed", str(opts.seed), "--scenario", opts.scenario]
    if opts.period is not None:
        cmd += ["--period", f"{opts.period}"]
    if opts.config:
        cmd += ["--config", opts.config]
    cmd += ["--summary", str(out / f"{name}.json")]
    if name == "emulator":
        cmd += ["--truth-out", str(out / "truth.npz"), "--idle-exit", "10"]
        if opts.emulator_faults:
            cmd += ["--faults", opts.emulator_faults]
        cmd += list(opts.extra_emulator)
    else:
        cmd += ["--mode", opts.mode, "--seconds", f"{opts.seconds}"]
        if opts.recording:
            cmd += ["--steps-out", str(out / "steps.npz")]
        if opts.clock == "realtime":
            cmd += ["--timing-out", str(out / "timing.npz")]
        if opts.faults:
            cmd += ["--faults", opts.faults]
        cmd += list(opts.extra_controller)
    return cmd


def child_env() -> dict[str, str]:
    """This checkout first on the path, unbuffered output, and tied to this process:
    SIGTERM (a node's safe stop) when the launcher dies, even by SIGKILL."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (
        os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else ""
    )
    env["PYTHONUNBUFFERED"] = "1"
    return lifeline.child_env(env, signal.SIGTERM)


def spawn(cmd: list[str], log_path: Path) -> subprocess.Popen[bytes]:
    env = child_env()
    fh = open(log_path, "wb")  # noqa: SIM115 - handed to the child, closed by the OS
    # Own process group: a Ctrl-C at the terminal reaches the launcher only, which then
    # stops the nodes in order (the controller first, while the drives can still
    # acknowledge IDLE) instead of every process at once.
    return subprocess.Popen(
        cmd, stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=os.getcwd(), process_group=0
    )


def start_live(
    opts: RunOptions, iface: str, chan: str, out: Path
) -> subprocess.Popen[bytes] | None:
    """The live view (``--live``) on the run's bus, before the nodes start."""
    if opts.live is None:
        return None
    from hil.recording.live import start_live

    args = ["--clock", opts.clock, "--scenario", opts.scenario, "--seconds", f"{opts.seconds}"]
    if opts.period is not None:
        args += ["--period", f"{opts.period}"]
    if opts.config:
        args += ["--config", opts.config]
    try:
        p, url = start_live(iface, chan, opts.live, args, out / "live.out")
    except (RuntimeError, OSError) as exc:  # the run goes on without it
        print(f"dualcan run: no live view: {exc}", file=sys.stderr, flush=True)
        return None
    print(f"live view: {url} (Foxglove: open connection, Foxglove WebSocket)", flush=True)
    return p


#: what the recorder says it wrote, beside run.mcap (hil.recording.stream --finish)
RECORDER_RESULT = "recorder.json"


def start_recorder(opts: RunOptions, out: Path, period: float) -> subprocess.Popen[bytes] | None:
    """``run.mcap`` written while the run goes (:mod:`hil.recording.stream`), from
    ``can.log`` as the bus writes it, and in lockstep finished by it when the run ends;
    None without recording or the viz extra."""
    from hil.recording import viz_available

    if not opts.recording or viz_available() is not None:
        return None
    (out / RECORDER_RESULT).unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "hil.recording.stream", str(out / "can.log"),
           str(out / "run.mcap"), "--clock", opts.clock, "--period", repr(period)]  # fmt: skip
    if opts.clock == "lockstep":
        cmd += ["--finish", str(out / RECORDER_RESULT), "--scenario", opts.scenario,
                "--seconds", f"{opts.seconds}"]  # fmt: skip
        if opts.config:
            cmd += ["--config", opts.config]
    return spawn(cmd, out / "recorder.out")


def ask_recorder_to_finish(p: subprocess.Popen[bytes] | None) -> None:
    """The log is complete: SIGINT has the recorder read the rest and finish its file
    (in lockstep with the run's records); the launcher meanwhile makes the summary."""
    if p is not None and p.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            p.send_signal(signal.SIGINT)


def recorder_to_the_fore(p: subprocess.Popen[bytes] | None) -> None:
    """The loop is over: the recorder (niced, :mod:`hil.recording.stream`) back at the
    launcher's own priority, to catch up with the log and finish the file; it is on the
    path to the command's exit. Lowering a nice value needs CAP_SYS_NICE: without it
    the recorder stays where it is."""
    if p is not None and p.poll() is None:
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, p.pid, os.getpriority(os.PRIO_PROCESS, 0))


def recorder_result(
    p: subprocess.Popen[bytes] | None, out: Path, grace: float = 10.0
) -> dict[str, Any] | None:
    """Once the recorder has ended (SIGKILL after ``grace`` s): what it says it wrote
    (``written`` true: run.mcap is the full recording), or None."""
    if p is None:
        return None
    try:
        wait_exit(p, grace)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(5)
        return None
    return read_json(out / RECORDER_RESULT) if p.returncode == 0 else None


def wait_exit(p: subprocess.Popen[bytes], timeout: float) -> int:
    """``p.wait(timeout)``, woken by the child's exit itself: Popen.wait with a timeout
    polls, sleeping up to 50 ms between looks, and four such waits stand between a
    run's last frame and its summary. Linux's pidfd becomes readable when the process
    ends; elsewhere (or without pidfd) this is ``p.wait(timeout)``."""
    if p.poll() is not None:
        return p.returncode
    try:
        fd = os.pidfd_open(p.pid)  # the child is not reaped yet: poll() said so
    except (AttributeError, OSError):
        return p.wait(timeout)
    try:
        ready, _, _ = select.select([fd], [], [], timeout)
    finally:
        os.close(fd)
    if not ready:
        raise subprocess.TimeoutExpired(p.args, timeout)
    return p.wait()  # it has ended: reaped at once


def describe(p: subprocess.Popen[bytes] | None) -> tuple[int | None, str | None]:
    if p is None or p.returncode is None:
        return None, None
    rc = p.returncode
    if rc < 0:
        return rc, signal.Signals(-rc).name
    return rc, None


def terminate(p: subprocess.Popen[bytes], grace: float) -> None:
    if p.poll() is None:
        _signal_then_kill(p, signal.SIGTERM, grace)


def _signal_then_kill(p: subprocess.Popen[bytes], sig: int, grace: float) -> None:
    """``sig`` (the child's own clean stop), ``grace`` seconds for it, then SIGKILL."""
    with contextlib.suppress(ProcessLookupError):
        p.send_signal(sig)
    try:
        wait_exit(p, grace)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(5)


def read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
        return data if isinstance(data, dict) else None
    except (OSError, ValueError):
        return None


def tail(path: Path, n: int = 6) -> list[str]:
    try:
        return path.read_text(errors="replace").splitlines()[-n:]
    except OSError:
        return []
