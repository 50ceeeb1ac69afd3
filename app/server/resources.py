"""Where the shipped files are: the dashboard (static/), the rig files (rigs/) and the Alembic
scripts (migrations/).

In the source tree they sit at the top level, next to app/ and core/. A wheel ships them as
package data (pyproject.toml maps them to ``app/static``, ``core/rigs`` and ``app/migrations``),
read through ``importlib.resources``; the source layout is the fallback, so a checkout and an
editable install work unchanged.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["static_dir", "migrations_dir"]

_SOURCE_ROOT = Path(__file__).resolve().parents[2]


def _packaged(package: str, name: str) -> Path | None:
    try:
        p = resources.files(package) / name
    except ModuleNotFoundError:
        return None
    # Wheels install as plain directories, so the Traversable is a real path.
    path = Path(str(p))
    return path if path.is_dir() else None


def static_dir() -> Path | None:
    """The dashboard's files, or None when neither layout has them."""
    p = _packaged("app", "static") or _SOURCE_ROOT / "static"
    return p if p.is_dir() else None


def migrations_dir() -> Path:
    return _packaged("app", "migrations") or _SOURCE_ROOT / "migrations"
