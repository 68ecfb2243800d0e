"""The image built and run for real, with podman (the engine this machine has).

- the image is built once per session by docker/build-standin.sh on the local stand-in
  base (mmdebstrap), in a podman storage of the tests' own (``$DUALCAN_PODMAN_STATE``,
  default /var/tmp/dualcan-podman), with docker/podman/containers.conf;
- ``docker run``-equivalent: the image's ``dualcan run --seconds 10`` completes as the
  unprivileged user and writes its outputs to /data (a named volume);
- the compose stack (bus, emulator, controller on the internal network) under
  podman-compose: the controller's run completes, every HEALTHCHECK passes while it runs,
  and ``down -v`` leaves no container, network or volume behind (a short run, with the
  wall-clock limits widened for a loaded machine: see WIDE_LIMITS).

podman 4.3 without systemd runs no health check on its own and podman-compose cannot wait
for ``condition: service_healthy`` on it, so the test does what that condition means: it
starts each service once the ones it depends on pass ``podman healthcheck run``.
Skips (naming what is missing) only where podman, mmdebstrap or podman-compose cannot be had.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

yaml = pytest.importorskip("yaml")

REPO = Path(__file__).resolve().parents[2]
DOCKER = REPO / "docker"
IMAGE = "dualcan:0.1.0"
PROJECT = "dualcan-ci"  # never the user's own `dualcan` stack
UID = 10001
SERVICES = ("bus", "emulator", "controller")  # in the order their depends_on asks
CONTROLLER_SECONDS = 20

# this interpreter's podman-compose (the test extras), else the one on PATH
PODMAN_COMPOSE: list[str] = (
    [sys.executable, "-m", "podman_compose"]
    if importlib.util.find_spec("podman_compose")
    else [p for p in [shutil.which("podman-compose")] if p]
)

# The first test builds the image inside its set-up: a cold build (base file system and
# image) takes 3-4 min on a quiet machine and more under load, past the suite's 300 s.
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]


def podman_env() -> dict[str, str]:
    """podman's settings for this machine and a storage of the tests' own."""
    state = Path(os.environ.get("DUALCAN_PODMAN_STATE", "/var/tmp/dualcan-podman"))
    state.mkdir(parents=True, exist_ok=True)
    storage = state / "storage.conf"
    storage.write_text(
        f'[storage]\ndriver = "overlay"\ngraphroot = "{state}/root"\nrunroot = "{state}/run"\n',
        encoding="utf-8",
    )
    env = dict(os.environ)
    env["CONTAINERS_CONF"] = str(DOCKER / "podman" / "containers.conf")
    env["CONTAINERS_STORAGE_CONF"] = str(storage)
    return env


def sh(
    *cmd: str | Path, env: dict[str, str], timeout: float = 120, check: bool = True
) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(
        [str(c) for c in cmd], env=env, capture_output=True, text=True, timeout=timeout
    )
    if check:
        assert result.returncode == 0, f"{cmd}: exit {result.returncode}\n{result.stderr[-3000:]}"
    return result


def names(env: dict[str, str], *what: str) -> set[str]:
    """Names of podman's containers / networks / volumes."""
    fmt = "{{.Names}}" if what[0] == "ps" else "{{.Name}}"
    return set(sh("podman", *what, "--format", fmt, env=env).stdout.split())


@pytest.fixture(scope="session")
def engine() -> Iterator[dict[str, str]]:
    """The image, built once per session (layer cache kept between sessions)."""
    missing = [t for t in ("podman", "mmdebstrap") if not shutil.which(t)]
    if not PODMAN_COMPOSE:
        missing.append("podman-compose")
    if missing:
        pytest.skip(f"{', '.join(missing)} not installed (.ci/run installs them)")
    env = podman_env()
    start = time.monotonic()
    sh(DOCKER / "build-standin.sh", env=env, timeout=1500)
    print(f"\nimage {IMAGE} built in {time.monotonic() - start:.1f} s")
    yield env
    sh("podman", "image", "prune", "--force", env=env, check=False)  # our storage only


# A loaded 2-core CI machine stalls a process for more than half a second now and then:
# the test widens the limits that guard the wall clock (the axes' torque watchdog, the
# controller's stale-feedback floor, heartbeat and lockstep timeouts) so that it sees the
# plumbing, not the load. The defaults are the robot's (docs/faults.md).
WIDE_LIMITS = "[node]\nstale_floor = 2.0\nheartbeat_timeout = 2.0\nlockstep_timeout = 2.0\n"
WIDE_WATCHDOG = "1s"  # the ceiling of the drives' watchdog (protocol.hardware.CEILINGS)
NODE_CONFIG = "/etc/dualcan/ci-node.toml"


def wide_limits(tmp_path: Path) -> Path:
    path = tmp_path / "ci-node.toml"
    path.write_text(WIDE_LIMITS, encoding="utf-8")
    path.chmod(0o644)  # read by uid 10001
    return path


def test_the_image_runs_python_3_11_as_the_unprivileged_user(engine: dict[str, str]) -> None:
    out = sh(
        "podman", "run", "--rm", "--no-healthcheck", "--network", "none", "--entrypoint",
        "python", IMAGE, "-c", "import os, sys; print(os.getuid(), *sys.version_info[:2])",
        env=engine,
    )  # fmt: skip
    assert out.stdout.split() == [str(UID), "3", "11"], out.stdout
    (info,) = json.loads(sh("podman", "image", "inspect", IMAGE, env=engine).stdout)
    check = info["Healthcheck"]["Test"]
    assert check[:4] == ["CMD", "python", "-m", "hil.health"], check


def test_docker_run_equivalent_writes_a_dry_run_to_data(
    engine: dict[str, str], tmp_path: Path
) -> None:
    volume = f"dualcan-test-{os.getpid()}"
    try:
        run = sh(
            "podman", "run", "--rm", "--no-healthcheck", "--network", "none",
            "-v", f"{volume}:/data", "-v", f"{wide_limits(tmp_path)}:{NODE_CONFIG}:ro", IMAGE,
            "run", "--seconds", "10", "--no-progress", "--out", "/data/run1",
            "--config", NODE_CONFIG, "--watchdog", WIDE_WATCHDOG,
            env=engine, timeout=300,
        )  # fmt: skip
        assert "\nok: 200 steps" in run.stdout, run.stdout  # 10 s at T = 50 ms
        where = sh("podman", "volume", "inspect", "--format", "{{.Mountpoint}}", volume, env=engine)
        out = Path(where.stdout.strip()) / "run1"
        summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
        assert summary["ok"] is True and summary["steps"] == 200
        for name in ("summary.json", "can.log", "path.png"):
            assert (out / name).stat().st_uid == UID, f"{name} not written by uid {UID}"
    finally:
        sh("podman", "volume", "rm", "--force", volume, env=engine, check=False)


# --------------------------------------------------------------------------- compose


def compose(env: dict[str, str], override: Path, *args: str, timeout: float = 120) -> None:
    sh(
        *PODMAN_COMPOSE, "-p", PROJECT, "-f", DOCKER / "compose.yaml", "-f", override, *args,
        env=env, timeout=timeout,
    )  # fmt: skip


def container(service: str) -> str:
    return f"{PROJECT}_{service}_1"


def healthy(env: dict[str, str], service: str) -> bool:
    return (
        sh("podman", "healthcheck", "run", container(service), env=env, check=False).returncode == 0
    )


def state(env: dict[str, str], service: str) -> str:
    """podman's state of the service's container: created, running, exited, ..."""
    out = sh("podman", "inspect", "--format", "{{.State.Status}}", container(service), env=env)
    return out.stdout.strip()


def wait_healthy(env: dict[str, str], service: str, limit: float = 120) -> None:
    """What ``depends_on: condition: service_healthy`` waits for."""
    deadline = time.monotonic() + limit
    while not healthy(env, service):
        assert state(env, service) != "exited", f"{service} exited before it was healthy"
        assert time.monotonic() < deadline, f"{service} not healthy within {limit} s"
        time.sleep(0.5)


def ci_override(tmp_path: Path) -> Path:
    """An override file: a short controller run, with the wide limits."""
    spec = yaml.safe_load((DOCKER / "compose.yaml").read_text(encoding="utf-8"))
    services = spec["services"]
    controller: list[str] = list(services["controller"]["command"])
    controller[controller.index("--seconds") + 1] = str(CONTROLLER_SECONDS)
    node_config = wide_limits(tmp_path)
    override = {
        "services": {
            "emulator": {
                "command": [*services["emulator"]["command"], "--watchdog", WIDE_WATCHDOG]
            },
            "controller": {
                "command": [*controller, "--config", NODE_CONFIG],
                "volumes": [f"{node_config}:{NODE_CONFIG}:ro"],
            },
        }
    }
    path = tmp_path / "ci.yaml"
    path.write_text(yaml.safe_dump(override), encoding="utf-8")
    return path


def controller_status(env: dict[str, str]) -> dict[str, Any]:
    """The controller's status file as it reads now ({} before it is written)."""
    out = sh(
        "podman", "exec", container("controller"), "cat", "/run/dualcan/status.json",
        env=env, check=False,
    )  # fmt: skip
    if out.returncode != 0 or not out.stdout.strip():
        return {}
    status: dict[str, Any] = json.loads(out.stdout)
    return status


def controller_runs(env: dict[str, str]) -> bool:
    """Its container is up and its status file says its loop runs (not yet done)."""
    return (
        state(env, "controller") == "running" and controller_status(env).get("state") == "running"
    )


def stack_logs(env: dict[str, str]) -> str:
    """The last lines each service printed (dualcan's nodes log to stderr)."""
    out = []
    for service in SERVICES:
        logs = sh("podman", "logs", "--tail", "5", container(service), env=env, check=False)
        out.append(f"--- {service}:\n{logs.stdout}{logs.stderr}")
    return "\n".join(out)


def test_compose_stack_runs_healthy_and_leaves_nothing(
    engine: dict[str, str], tmp_path: Path
) -> None:
    before = {w: names(engine, *w.split()) for w in ("ps -a", "network ls", "volume ls")}
    override = ci_override(tmp_path)
    start = time.monotonic()
    try:
        for service in SERVICES:
            compose(engine, override, "up", "-d", "--no-deps", service)
            if service != "controller":
                wait_healthy(engine, service)
        while int(controller_status(engine).get("cycles") or 0) < 1:
            assert state(engine, "controller") != "exited", (
                "controller exited before its first step"
            )
            time.sleep(0.2)
        print(f"\ncompose: start to the controller's first step {time.monotonic() - start:.1f} s")
        net = sh("podman", "network", "inspect", f"{PROJECT}_canbus", env=engine).stdout
        assert json.loads(net)[0]["internal"] is True
        rounds = 0
        while True:
            results = {s: healthy(engine, s) for s in SERVICES}
            if not controller_runs(engine):
                break  # the round may have seen its run end: not counted
            assert all(results.values()), f"unhealthy while the controller runs: {results}"
            rounds += 1
        assert rounds >= 2, "too few health rounds during the run to tell"
        code = sh("podman", "wait", container("controller"), env=engine).stdout.strip()
        logs = sh("podman", "logs", container("controller"), env=engine)
        assert code == "0", logs.stdout + logs.stderr
        done = re.search(r"done: completed (\d+) cycles", logs.stderr)
        assert done, logs.stderr  # a realtime run may skip cycles under load: counted, not fixed
        assert 0 < int(done.group(1)) <= CONTROLLER_SECONDS * 20, done.group(0)
    except AssertionError as exc:
        raise AssertionError(f"{exc}\n{stack_logs(engine)}") from None
    finally:
        compose(engine, override, "down", "-v", "--timeout", "10", timeout=300)
    after = {w: names(engine, *w.split()) for w in before}
    assert after == before, f"left behind: { {w: after[w] - before[w] for w in after} }"
