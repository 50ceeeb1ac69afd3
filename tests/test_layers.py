"""The layer rules of docs/architecture.md, read from the imports (every ``import`` and
``from ... import`` in a module, at any depth: a lazy import inside a function is still a
dependency).

- core imports nothing of app; app.server imports nothing of app.cli; app.cli reaches the
  server only to serve (app/cli/serve.py); the public client imports nothing of either.
- No device imports another device: the drivers share only core/devices/base.py (the
  protocols and the refusal rule) and core/devices/protocol.py (the wire format).
- No import circles inside core (a module that imports one that imports it back).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DEVICE_MODULES = {"core.devices.base", "core.devices.protocol", "core.devices"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports (``from a.b import c`` counts a.b and a.b.c)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out.update(f"{node.module}.{alias.name}" for alias in node.names)
    return out


def _modules(package: str) -> dict[str, set[str]]:
    return {_module_name(p): _imports(p) for p in sorted((ROOT / package).rglob("*.py"))}


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def _offenders(mods: dict[str, set[str]], forbidden: str, allowed: set[str] = frozenset()
               ) -> list[str]:
    return sorted(f"{m} imports {i}" for m, imps in mods.items() if m not in allowed
                  for i in imps if _within(i, forbidden))


def test_core_imports_no_app():
    assert _offenders(_modules("core"), "app") == []


def test_the_server_never_imports_the_cli():
    assert _offenders(_modules("app/server"), "app.cli") == []


def test_the_cli_reaches_the_server_only_to_serve():
    assert _offenders(_modules("app/cli"), "app.server", {"app.cli.serve"}) == []


@pytest.mark.parametrize("forbidden", ["app.server", "app.cli"])
def test_the_public_client_imports_neither_room(forbidden):
    mods = {_module_name(ROOT / "app/client.py"): _imports(ROOT / "app/client.py"),
            _module_name(ROOT / "app/columns.py"): _imports(ROOT / "app/columns.py")}
    assert _offenders(mods, forbidden) == []


def test_no_device_imports_another():
    mods = {m: i for m, i in _modules("core/devices").items()
            if m not in SHARED_DEVICE_MODULES}
    bad = sorted(f"{m} imports {i}" for m, imps in mods.items() for i in imps
                 if _within(i, "core.devices") and i not in SHARED_DEVICE_MODULES
                 and not _within(i, m)
                 and not any(_within(i, s) for s in SHARED_DEVICE_MODULES - {"core.devices"}))
    assert bad == []


def test_no_import_circles_in_core():
    mods = _modules("core")
    names = set(mods)
    graph = {m: {i for i in imps if i in names and i != m} for m, imps in mods.items()}
    circles = sorted(f"{a} <-> {b}" for a, deps in graph.items() for b in deps
                     if a < b and a in graph.get(b, ()))
    assert circles == []


def test_app_keeps_few_modules_at_its_top():
    """The server and the CLI live in rooms of their own; app/ keeps the public client."""
    top = sorted(p.name for p in (ROOT / "app").glob("*.py"))
    assert top == ["__init__.py", "client.py", "columns.py"]


@pytest.mark.parametrize("forbidden", ["fastapi", "sqlmodel", "sqlalchemy", "uvicorn", "viser",
                                       "starlette", "app.server", "app.cli"])
def test_the_loop_process_code_imports_no_web_and_no_records(forbidden):
    """app/loop is what runs in the loop process: no web framework, no database, no server
    room (the web process reaches it through app/loop/protocol.py, never the reverse)."""
    assert _offenders(_modules("app/loop"), forbidden) == []


def test_the_server_keeps_its_modules_in_rooms():
    """app/server's top holds the composition root and what every room shares; the rest live
    in api/, services/, records/ and supervision/ (docs/architecture.md, "Layers")."""
    top = sorted(p.stem for p in (ROOT / "app/server").glob("*.py") if p.stem != "__init__")
    assert top == ["lab", "resources", "settings", "telemetry", "viz"]
    rooms = sorted(p.name for p in (ROOT / "app/server").iterdir()
                   if p.is_dir() and (p / "__init__.py").exists())
    assert rooms == ["api", "records", "services", "supervision"]


@pytest.mark.parametrize("folder", ["tests/core", "tests/devices", "tests/vision"])
@pytest.mark.parametrize("forbidden", ["app.server.lab", "app.server.api", "app.server.supervision",
                                       "tests.helpers.server_harness",
                                       "tests.helpers.browser_harness"])
def test_the_tests_of_core_start_no_server(folder, forbidden):
    """A test that needs a live server (the lab, its API, its loop client) belongs in
    tests/server or tests/browser; the tests of core, the devices and vision import none."""
    assert _offenders(_modules(folder), forbidden) == []
