"""The wheel, installed as a user would: built from a copy of the repository, installed
into a fresh virtual environment outside it (no system site-packages: the editable install
of the repository would hide a broken wheel), and run from an empty directory.

- every package and subpackage is in the wheel, with its package data (protocol/wmr.dbc and
  any ``*.toml`` beside it), and nothing from tests/ or docker/; the docs ``--help``
  points at and the Foxglove layout as data files (``share/doc/dualcan/docs``), and the
  installed ``dualcan --help`` names the directory that holds them;
- ``dualcan sim --seconds 5`` and a lockstep ``dualcan run --seconds 5`` complete with the
  venv's interpreter importing the installed files, not the repository's.

The venv's pip reaches the index as the machine's pip does (its configuration and cache).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
ROOMS = ("firmware", "plant_emulator", "protocol", "hil")
PROBE = "package-data-probe.toml"
DATA = "dualcan-0.1.0.data"  #: the wheel's data-files, installed under the prefix
DOCS = "share/doc/dualcan/docs"
COPY_IGNORE = shutil.ignore_patterns(
    ".git", ".venv", "build", "runs", "*.egg-info", "__pycache__", "*.pyc", ".*_cache"
)

pytestmark = pytest.mark.slow


def clean_env(**extra: str) -> dict[str, str]:
    """The environment without anything that would put the repository on sys.path."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PYTHONNOUSERSITE"] = "1"
    env["MPLBACKEND"] = "Agg"
    env.update(extra)
    return env


def run(cmd: list[str | Path], cwd: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(
        [str(c) for c in cmd],
        cwd=cwd,
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )
    assert result.returncode == 0, f"{cmd}: exit {result.returncode}\n{result.stderr[-3000:]}"
    return result


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel built from a copy of the repository (tests/ included in the copy, so
    leaving it out is the package discovery's doing); the work tree stays untouched."""
    base = tmp_path_factory.mktemp("wheel")
    src = base / "src"
    shutil.copytree(REPO, src, ignore=COPY_IGNORE)
    assert (src / "tests" / "packaging" / "test_wheel.py").exists()
    # a hardware profile as a later one would sit beside the DBC: package data too
    (src / "protocol" / PROBE).write_text("# not a real profile\n", encoding="utf-8")
    out = base / "dist"
    run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", out, src],
        cwd=base,
        timeout=300,
    )
    (found,) = out.glob("dualcan-*.whl")
    return found


@pytest.fixture(scope="module")
def venv(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv outside the repository with the wheel (and its dependencies) in it."""
    root = tmp_path_factory.mktemp("venv") / "v"
    assert not root.resolve().is_relative_to(REPO)
    run([sys.executable, "-m", "venv", root], cwd=root.parent, timeout=300)
    cfg = (root / "pyvenv.cfg").read_text(encoding="utf-8")
    assert "include-system-site-packages = false" in cfg, cfg
    run(
        [root / "bin" / "python", "-m", "pip", "install", "-q", wheel], cwd=root.parent, timeout=900
    )
    return root


def test_the_wheel_holds_every_package_its_data_and_no_tests(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    packages = {
        p.parent.relative_to(REPO).as_posix() for room in ROOMS for p in (REPO / room).rglob("*.py")
    }
    assert {"firmware/core", "plant_emulator/physics"} <= packages  # what once was left out
    for pkg in packages:
        assert f"{pkg}/__init__.py" in names, f"the wheel lacks the package {pkg}"
    data = {p.name for p in (REPO / "protocol").glob("*") if p.suffix in (".dbc", ".toml")}
    assert "wmr.dbc" in data
    for name in data | {PROBE}:
        assert f"protocol/{name}" in names, f"the wheel lacks the package data protocol/{name}"
    tops = {n.split("/")[0] for n in names}
    assert tops - {"dualcan-0.1.0.dist-info", DATA} == set(ROOMS), tops
    assert not any(n.startswith(("tests/", "docs/", "docker/")) for n in names)
    for doc in [*(p.name for p in (REPO / "docs").glob("*.md")), "dualcan-layout.json"]:
        assert f"{DATA}/data/{DOCS}/{doc}" in names, f"the wheel lacks docs/{doc}"
    entry_points = zipfile.ZipFile(wheel).read("dualcan-0.1.0.dist-info/entry_points.txt")
    assert b"dualcan = hil.cli:main" in entry_points


def test_the_installed_commands_run_from_an_empty_directory(venv: Path, tmp_path: Path) -> None:
    where = run(
        [venv / "bin" / "python", "-c", "import firmware.core, hil; print(hil.__file__)"],
        cwd=tmp_path,
        timeout=120,
    )
    assert Path(where.stdout.strip()).is_relative_to(venv), where.stdout  # not the repository's
    dualcan = venv / "bin" / "dualcan"
    helptext = " ".join(run([dualcan, "--help"], tmp_path, 120).stdout.split())
    where_docs = venv / DOCS
    assert f"docs/… named here are in {where_docs}" in helptext, helptext
    assert (where_docs / "config.md").is_file() and (where_docs / "dualcan-layout.json").is_file()
    sim = run([dualcan, "sim", "--seconds", "5", "--out", tmp_path / "sim"], tmp_path, 300)
    assert "final error" in sim.stdout, sim.stdout
    assert (tmp_path / "sim" / "summary.json").exists()
    out = tmp_path / "run"
    run(
        [dualcan, "run", "--clock", "lockstep", "--seconds", "5", "--no-progress", "--out", out],
        cwd=tmp_path,
        timeout=300,
    )
    summary = json.loads((tmp_path / "run" / "summary.json").read_text(encoding="utf-8"))
    assert summary["ok"] is True and summary["steps"] == 100, summary  # 5 s at T = 50 ms
    assert (tmp_path / "run" / "can.log").stat().st_size > 0
