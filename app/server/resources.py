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

__all__ = ["static_dir", "migrations_dir", "make_private_dir", "PRIVATE_DIR_MODE"]

# Folders the server makes for its records, frames, replays and token: the owner and the group
# (the lab) may look in, nobody else; a umask can only tighten this (000 made them 0777).
PRIVATE_DIR_MODE = 0o750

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


def make_private_dir(path: Path, mode: int = PRIVATE_DIR_MODE) -> None:
    """``mkdir -p path`` where every folder it creates gets ``mode`` at most, whatever the
    umask (``Path.mkdir(parents=True)`` gives the parents the umask's default); folders that
    exist are left as they are."""
    missing = []
    p = Path(path)
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    for d in reversed(missing):
        try:
            d.mkdir(mode=mode)
        except FileExistsError:
            continue
