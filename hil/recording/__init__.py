"""Run recordings (run.mcap) and the live Foxglove view, shared by every command.

Whether they can be written at all is asked here, without importing the writer.
"""

MISSING_EXTRA = "foxglove-sdk is not installed (pip install 'dualcan[viz]')"


def viz_available() -> str | None:
    """None if the recording can be written, else why not (one line)."""
    try:
        import foxglove  # noqa: F401
    except ImportError:
        return MISSING_EXTRA
    return None
