"""Package boundaries of DESIGN.md: firmware and plant_emulator never import each other."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ALLOWED = {
    "firmware": {"protocol"},
    "plant_emulator": {"protocol"},
    "protocol": set(),
}
PROJECT = {"firmware", "plant_emulator", "protocol", "hil"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_only_what_design_allows(package: str) -> None:
    files = sorted((ROOT / package).rglob("*.py"))
    assert files
    for f in files:
        bad = (_imports(f) & PROJECT) - ALLOWED[package] - {package}
        assert not bad, f"{f.relative_to(ROOT)} imports {sorted(bad)}"


@pytest.mark.parametrize(
    ("package", "forbidden"), [("firmware", "plant_emulator"), ("plant_emulator", "firmware")]
)
def test_importing_a_node_package_does_not_load_the_other(package: str, forbidden: str) -> None:
    """Dynamic check too: import every module of one package, the other is never loaded."""
    mods = [
        ".".join(p.relative_to(ROOT).with_suffix("").parts)
        for p in (ROOT / package).rglob("*.py")
        if p.name != "__main__.py"
    ]
    code = (
        "import importlib, sys\n"
        f"for m in {mods!r}: importlib.import_module(m)\n"
        f"bad = [m for m in sys.modules if m.split('.')[0] == {forbidden!r}]\n"
        "print(bad); raise SystemExit(1 if bad else 0)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_checker_has_teeth(tmp_path: Path) -> None:
    f = tmp_path / "x.py"
    f.write_text("from plant_emulator.physics import model\nimport hil.cli\n")
    assert _imports(f) & PROJECT == {"plant_emulator", "hil"}
