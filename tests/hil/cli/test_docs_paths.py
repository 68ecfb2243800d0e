"""``--help`` names where ``docs/`` is on this installation: the source tree's in a
clone; an installed wheel's copy under ``<prefix>/share/doc/dualcan/docs`` otherwise
(tests/packaging/test_wheel.py checks the real wheel)."""

from __future__ import annotations

from pathlib import Path

import pytest

import hil.docpaths as docpaths
from hil.cli import main

ROOT = Path(__file__).resolve().parents[3]


def test_help_names_the_docs_of_this_tree(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["sim", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert f"docs/… named here are in {ROOT / 'docs'}" in out
    assert (ROOT / "docs" / "dualcan-layout.json").is_file()


def test_an_installed_copy_is_found_when_there_is_no_source_tree(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    installed = tmp_path / docpaths.INSTALLED
    installed.mkdir(parents=True)
    monkeypatch.setattr(docpaths, "_candidates", lambda: [tmp_path / "no-src", installed])
    assert docpaths.docs_dir() is None  # the markers are not there yet
    for m in docpaths.MARKERS:
        (installed / m).write_text("x")
    assert docpaths.docs_dir() == installed
    assert docpaths.docs_line() == f"docs/… named here are in {installed}"
