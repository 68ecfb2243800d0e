"""Package boundaries of DESIGN.md and the sizes a reader can hold.

firmware and plant_emulator never import each other, protocol imports neither; the
rooms of hil/ import one way; no module of any package over 400 lines, no function
over 60 without its written reason."""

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
    ("package", "forbidden"),
    [
        ("firmware", "plant_emulator"),
        ("plant_emulator", "firmware"),
        ("protocol", "firmware"),
        ("protocol", "plant_emulator"),
        ("protocol", "hil"),
    ],
)
def test_importing_a_package_does_not_load_what_it_may_not_import(
    package: str, forbidden: str
) -> None:
    """Dynamic check too: import every module of one package, the forbidden one is
    never loaded (lazy imports and imports of imports included)."""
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


# ------------------------------------------------------------------ the rooms of hil/
#: The studies: each may import the shared orchestration (hil/ itself and
#: hil/recording/) and the three node packages, never another study nor the CLI.
STUDIES = ("montecarlo", "timing", "faults", "replay")
#: hil/ modules and packages that are not a study: the shared orchestration.
CLI = "cli"


def _hil_imports(path: Path) -> set[str]:
    """Every ``hil.…`` module a file imports, lazily inside functions too, as dotted
    names; ``from hil.x import y`` counts as ``hil.x.y`` when y is a module."""
    tree = ast.parse(path.read_text(), str(path))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "hil"}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module.split(".")[0] != "hil":
                continue
            out.add(node.module)
            for a in node.names:
                sub = ROOT / Path(*node.module.split("."), a.name)
                if sub.with_suffix(".py").exists() or (sub / "__init__.py").exists():
                    out.add(f"{node.module}.{a.name}")
    return out


def _room(module: str) -> str:
    """``hil.timing.jitter`` -> 'timing'; ``hil.launcher`` and ``hil.recording.x`` ->
    'shared'; ``hil.cli…`` -> 'cli'."""
    parts = module.split(".")
    if len(parts) < 2:
        return "shared"
    if parts[1] == CLI:
        return CLI
    return parts[1] if parts[1] in STUDIES else "shared"


def _module_of(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")


def _violations(room: str) -> list[str]:
    bad = []
    for f in sorted((ROOT / "hil").rglob("*.py")):
        me = _module_of(f)
        if _room(me) != room:
            continue
        for dep in sorted(_hil_imports(f)):
            there = _room(dep)
            if room in STUDIES and there not in ("shared", room):
                bad.append(f"{me} imports {dep} (study {room!r} may import the shared rooms only)")
            if room == "shared" and there != "shared" and me != "hil.__main__":
                bad.append(f"{me} imports {dep} (the shared orchestration imports no study)")
            if room == CLI and there == CLI and dep != "hil.cli" and me != "hil.cli":
                bad.append(f"{me} imports {dep} (a subcommand module imports no other one)")
    return bad


@pytest.mark.parametrize("room", [*STUDIES, "shared", CLI])
def test_rooms_of_hil_import_one_way(room: str) -> None:
    """Studies import the shared orchestration, never each other; the shared rooms import
    no study; ``hil.cli`` is imported by the entry point alone (``hil/__main__.py`` and
    ``pyproject.toml``), and its subcommand modules not by each other."""
    assert not _violations(room), "\n".join(_violations(room))


def test_the_room_checker_has_teeth(tmp_path: Path) -> None:
    f = ROOT / "hil" / "timing" / "__init__.py"
    assert _room(_module_of(f)) == "timing"
    assert _room("hil.recording.live") == _room("hil.launcher") == "shared"
    assert _room("hil.cli.run") == CLI
    g = tmp_path / "x.py"
    g.write_text("def f():\n    from hil.montecarlo import campaign\n    import hil.faults.spec\n")
    assert _hil_imports(g) == {"hil.montecarlo", "hil.montecarlo.campaign", "hil.faults.spec"}


# ------------------------------------------------------------ sizes a reader can hold
MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 60
#: A function may be longer when the comment block right above it (or above its
#: decorators) says why, in a line starting with this.
LONG_REASON = "# long because"


def _reason_above(lines: list[str], first: int) -> bool:
    """A line of the comment block right above line ``first`` (1-based) starts with
    LONG_REASON (the reason may run on over the lines below it)."""
    i = first - 2
    while i >= 0 and lines[i].strip().startswith("#"):
        if lines[i].strip().startswith(LONG_REASON):
            return True
        i -= 1
    return False


def _long_functions(path: Path) -> list[str]:
    lines = path.read_text().splitlines()
    tree = ast.parse("\n".join(lines), str(path))
    out = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        length = (node.end_lineno or node.lineno) - node.lineno + 1
        first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
        if length > MAX_FUNCTION_LINES and not _reason_above(lines, first):
            out.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {length} lines")
    return out


def _unreadable(files: list[Path]) -> list[str]:
    """Modules over MAX_MODULE_LINES and functions over MAX_FUNCTION_LINES without reason."""
    bad = []
    for f in files:
        n = len(f.read_text().splitlines())
        if n > MAX_MODULE_LINES:
            bad.append(f"{f.relative_to(ROOT)}: {n} lines")
        bad += _long_functions(f)
    return bad


@pytest.mark.parametrize("room", [*STUDIES, "shared", CLI])
def test_modules_and_functions_of_hil_stay_readable(room: str) -> None:
    """No module of hil/ over 400 lines; no function over 60 without its reason above it."""
    files = [f for f in sorted((ROOT / "hil").rglob("*.py")) if _room(_module_of(f)) == room]
    assert files
    bad = _unreadable(files)
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_modules_and_functions_of_the_node_packages_stay_readable(package: str) -> None:
    """The same rule for firmware/, plant_emulator/ and protocol/."""
    files = sorted((ROOT / package).rglob("*.py"))
    assert files
    bad = _unreadable(files)
    assert not bad, "\n".join(bad)


def test_the_size_checker_has_teeth(tmp_path: Path) -> None:
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    f = tmp_path / "m.py"
    f.write_text(f"def long():\n{body}\n")
    assert len(_long_functions_at(f)) == 1
    f.write_text(f"{LONG_REASON} it is a table\ndef long():\n{body}\n")
    assert _long_functions_at(f) == []
    f.write_text(f"{LONG_REASON} it is a table,\n# read as one\ndef long():\n{body}\n")
    assert _long_functions_at(f) == []  # a reason may take more than one line
    f.write_text(f"{LONG_REASON} it is a table\n\ndef long():\n{body}\n")
    assert len(_long_functions_at(f)) == 1  # ... right above it, not further up


def _long_functions_at(path: Path) -> list[str]:
    """:func:`_long_functions` for a file outside the repository."""
    global ROOT
    saved, ROOT = ROOT, path.parent
    try:
        return _long_functions(path)
    finally:
        ROOT = saved
