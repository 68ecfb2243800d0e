"""Where the documentation is, for ``--help`` and messages that name ``docs/…``.

In a clone or an editable install, the source tree's ``docs/``; in an installed wheel,
the copy pyproject's ``[tool.setuptools.data-files]`` puts under
``<prefix>/share/doc/dualcan/docs`` (the Markdown pages, ``dualcan-layout.json`` for
Foxglove, the figures; the README beside them, its links intact). :func:`docs_dir`
finds whichever is there.
"""

from __future__ import annotations

import os
import sysconfig
from pathlib import Path

#: where a wheel installs the documentation, under its installation's data prefix
INSTALLED = Path("share") / "doc" / "dualcan" / "docs"
#: the files ``--help`` and the docs point at: one must be there for a copy to count
MARKERS = ("config.md", "dualcan-layout.json")


def _candidates() -> list[Path]:
    source = Path(__file__).resolve().parents[1] / "docs"
    prefixes = [sysconfig.get_path("data")]
    scheme = f"{os.name}_user"
    if scheme in sysconfig.get_scheme_names():
        prefixes.append(sysconfig.get_path("data", scheme))
    return [source, *(Path(p) / INSTALLED for p in prefixes)]


def docs_dir() -> Path | None:
    """The directory holding this installation's docs (config.md, the layout), or None."""
    for d in _candidates():
        if all((d / m).is_file() for m in MARKERS):
            return d
    return None


def docs_line() -> str:
    """One line for ``--help``: where ``docs/…`` is on this installation."""
    d = docs_dir()
    if d is None:
        return "docs/ (not installed here: see the project's repository)"
    return f"docs/… named here are in {d}"
