"""Fixtures of the hil tests."""

from __future__ import annotations

from typing import Any

import pytest

import hil.plots


@pytest.fixture
def figs(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Every matplotlib figure hil.plots saves during the test, in order (still saved)."""
    got: list[Any] = []
    real = hil.plots._save
    monkeypatch.setattr(hil.plots, "_save", lambda fig, out: (got.append(fig), real(fig, out))[1])
    return got
