"""hil.timing.duration: durations as typed on a command line."""

from __future__ import annotations

import pytest

from hil.timing.duration import parse_duration


def test_parse_duration() -> None:
    assert parse_duration("1ms") == pytest.approx(1e-3)
    assert parse_duration("500us") == pytest.approx(5e-4)
    assert parse_duration("0.01") == pytest.approx(0.01)
    with pytest.raises(ValueError):
        parse_duration("fast")
