"""Controllers installed the way a package installs them (issue 37): a ``.dist-info`` with
its ``entry_points.txt`` in a directory on the path, which is what ``pip install -e`` leaves
beside a ``.pth``. The directory (and the example package's source) goes on this process's
``sys.path`` and on ``PYTHONPATH``, so the loop process (``python -m app.loop.child``, which
inherits the environment) finds the same entry points."""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TIP_P = REPO / "examples" / "controllers" / "softarm_tip_p"


def write_dist(where: Path, name: str, version: str, entry_points: dict[str, str]) -> Path:
    """A distribution's metadata declaring ``entry_points`` in softarm's group."""
    dist = where / f"{name.replace('-', '_')}-{version}.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    lines = "".join(f"{k} = {v}\n" for k, v in entry_points.items())
    (dist / "entry_points.txt").write_text(f"[softarm.controllers]\n{lines}")
    return dist


def install(monkeypatch, where: Path) -> None:
    """The example package (tip-p, from its own pyproject's entry point) and the tests'
    misbehaving controller, installed for this process and its children."""
    import tomllib

    project = tomllib.loads((TIP_P / "pyproject.toml").read_text())["project"]
    write_dist(where, project["name"], project["version"],
               project["entry-points"]["softarm.controllers"])
    write_dist(where, "softarm-test-misbehave", "0.0.1",
               {"test-misbehave": "tests.helpers.misbehaving_controller:Misbehave"})
    paths = [str(where), str(TIP_P), str(REPO)]
    for p in reversed(paths):
        monkeypatch.syspath_prepend(p)
    old = os.environ.get("PYTHONPATH")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(paths + ([old] if old else [])))
    importlib.invalidate_caches()
    assert "tip-p" in _names() and "test-misbehave" in _names(), sys.path[:4]


def _names() -> set[str]:
    from importlib import metadata
    return {ep.name for ep in metadata.entry_points(group="softarm.controllers")}
