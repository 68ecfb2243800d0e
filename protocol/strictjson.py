"""Strict JSON for every summary and status file: no NaN, no Infinity.

``json.dumps`` writes ``NaN`` and ``Infinity`` by default, which is not JSON (RFC 8259):
``jq``, browsers and most parsers refuse the file. A value that is not finite is also a
finding, so it is never silently dropped either: :func:`dumps` writes it as ``null``
and names it, with its path, under the document's top-level ``"non_finite"`` key::

    {"max_abs_law_torque": null, ..., "non_finite": {"count": 1,
     "fields": {"max_abs_law_torque": "inf"}}}

Encoding is ``json.dumps(..., allow_nan=False)``: should anything slip through (a type
this walk does not know), writing fails loudly instead of writing NaN.
"""

from __future__ import annotations

import json
import math
from typing import Any

__all__ = ["dumps", "finite", "loads_strict"]

NON_FINITE_KEY = "non_finite"


def _label(x: float) -> str:
    return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")


def finite(doc: Any, path: str = "", found: dict[str, str] | None = None) -> Any:
    """``doc`` with every non-finite float (also numpy's) replaced by None; the paths of
    the replaced ones (``a.b[3]``) go into ``found`` with ``"nan"``, ``"inf"``, ``"-inf"``."""
    if hasattr(doc, "dtype") and getattr(doc, "shape", None) == ():
        doc = doc.item()  # a numpy scalar as the Python number it is
    if isinstance(doc, float):
        if math.isfinite(doc):
            return doc
        if found is not None:
            found[path or "."] = _label(doc)
        return None
    if isinstance(doc, dict):
        return {k: finite(v, f"{path}.{k}" if path else str(k), found) for k, v in doc.items()}
    if isinstance(doc, list | tuple):
        return [finite(v, f"{path}[{i}]", found) for i, v in enumerate(doc)]
    return doc


def dumps(doc: Any, indent: int | None = 2, sort_keys: bool = False) -> str:
    """Strict JSON text of ``doc`` (unknown types as ``str``); a dict document gets the
    ``"non_finite"`` record when anything was replaced."""
    found: dict[str, str] = {}
    clean = finite(doc, "", found)
    if found and isinstance(clean, dict):
        clean[NON_FINITE_KEY] = {"count": len(found), "fields": found}
    return json.dumps(clean, indent=indent, default=str, allow_nan=False, sort_keys=sort_keys)


def loads_strict(text: str) -> Any:
    """Parse JSON refusing ``NaN``/``Infinity`` (what a strict parser does)."""

    def refuse(token: str) -> Any:
        raise ValueError(f"not JSON: {token}")

    return json.loads(text, parse_constant=refuse)
