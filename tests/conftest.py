"""Shared fixtures."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from support import Nodes


@pytest.fixture
def nodes(tmp_path: Path) -> Iterator[Nodes]:
    """Child node processes of this test, killed when it ends."""
    n = Nodes(tmp_path)
    try:
        yield n
    finally:
        n.close()
