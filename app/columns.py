"""A trial's record as flat columns: nested dicts to ``prefix.key.sub`` names.

One flattening for the two places that name a record's columns: the client's DataFrame
(app.client) and the server's diff of two trials (app.server.services.service), so a column in one
is
the key in the other.
"""

from __future__ import annotations

from typing import Any

__all__ = ["flatten"]


def flatten(prefix: str, value: Any, out: dict[str, Any] | None = None) -> dict[str, Any]:
    """Nested dicts to ``prefix.key.sub`` columns (lists stay whole)."""
    out = {} if out is None else out
    if isinstance(value, dict):
        for k, v in value.items():
            flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        out[prefix] = value
    return out
