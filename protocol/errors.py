"""The error every bus opener raises for what the user can fix (no heavy imports)."""

from __future__ import annotations


class BusOpenError(ValueError):
    """The bus could not be opened because of what the user asked for. One line."""
