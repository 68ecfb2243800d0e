"""docs/config.md is current, covers every table and key, and every doc link resolves."""

from __future__ import annotations

import argparse
import dataclasses
import re
from pathlib import Path

import pytest

from hil.cli import COMMANDS, build_parser
from hil.cli.configdoc import CONFIG_TABLES, field_comments, render
from hil.runconfig import KNOWN_TABLES

ROOT = Path(__file__).resolve().parents[3]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")


def test_the_committed_config_md_is_what_the_generator_prints() -> None:
    committed = (ROOT / "docs" / "config.md").read_text(encoding="utf-8")
    assert committed == render(), "regenerate: python -m hil.cli.configdoc > docs/config.md"


def test_every_table_a_config_file_may_hold_is_documented() -> None:
    assert {t.name for t in CONFIG_TABLES()} >= set(KNOWN_TABLES)


def _keys(path: str, instance: object) -> list[str]:
    out = []
    for f in dataclasses.fields(instance):  # type: ignore[arg-type]
        value = getattr(instance, f.name)
        if dataclasses.is_dataclass(value):
            out += _keys(f"{path}.{f.name}", value)
        else:
            out.append(f"{path}|{f.name}")
    return out


def test_every_key_has_a_row_under_its_table() -> None:
    text = render()
    sections = dict(re.findall(r"#+ `\[([\w.]+)\]`\n(.*?)(?=\n#+ `\[|\Z)", text, re.S))
    for t in CONFIG_TABLES():
        for key in _keys(t.name, t.defaults() if t.defaults else t.cls()):
            table, name = key.split("|")
            assert f"| `{name}` |" in sections[table], f"[{table}] {name} missing"


def test_field_comments_are_read_from_the_source() -> None:
    from plant_emulator.config import EmulatorNodeConfig

    c = field_comments(EmulatorNodeConfig)
    assert c["overspeed"].startswith("divergence guard [rad/s]: a wheel faster than this")
    assert c["idle_exit"].startswith("exit when no frame at all arrives for this long")
    assert c["clock"] == ""


def test_accepted_ranges_come_from_the_validation() -> None:
    text = render()
    assert "| `stale_periods` | an integer | `5` | an integer >= 1 and <= 100 |" in text
    assert "a fraction of T in (0, 1]" in text  # rx_budget, as __post_init__ says it


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(md: Path) -> set[str]:
    return {_slug(h) for h in re.findall(r"^#+ (.+)$", md.read_text(encoding="utf-8"), re.M)}


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves_inside_the_repository(doc: Path) -> None:
    text = doc.read_text(encoding="utf-8")
    text = re.sub(r"```.*?```", "", text, flags=re.S)  # code blocks hold no links
    for m in LINK.finditer(text):
        target = m.group(1) or m.group(2)
        if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        dest = (doc.parent / file_part).resolve() if file_part else doc
        assert dest.is_relative_to(ROOT), f"{doc.name}: {target} leaves the repository"
        assert dest.exists(), f"{doc.name}: {target} does not exist"
        if anchor and dest.suffix == ".md":
            assert anchor in _anchors(dest), f"{doc.name}: {target}: no such heading"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_doc_points_outside_the_repository(doc: Path) -> None:
    text = doc.read_text(encoding="utf-8")
    assert "../shared" not in text and "/work/" not in text
    if doc.name == "README.md":
        assert "DESIGN.md" not in text  # the design lives outside the repository


def test_every_doc_the_help_names_exists() -> None:
    named = set()
    for name in COMMANDS:
        parser = build_parser(only=name)
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        named |= set(re.findall(r"docs/[\w.-]+\.md", sub.choices[name].format_help()))
    assert "docs/config.md" in named
    for path in named:
        assert (ROOT / path).is_file(), path
