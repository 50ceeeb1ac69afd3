"""`pip install .` as a lab installs a release: build the wheel, install it (no dependencies:
they come from this environment's site-packages) into a fresh venv, and from another directory
run `softarm shape`, start `softarm serve` on a temporary database and load the dashboard."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import fastapi
import httpx
import pytest

from tests.helpers.server_harness import free_port

REPO = Path(__file__).resolve().parents[2]
TOKEN = "wheel-test-token-1234"


def _run(*cmd: str | Path, cwd: Path, timeout: float = 180.0) -> str:
    r = subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True,
                       timeout=timeout)
    assert r.returncode == 0, f"{cmd}\n{r.stdout}\n{r.stderr}"
    return r.stdout


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, Path]:
    """(the venv's bin directory, an empty working directory elsewhere)."""
    tmp = tmp_path_factory.mktemp("wheel")
    # A clean copy of the working tree: setuptools' in-tree build/ would otherwise be reused.
    src = tmp / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "*.egg-info", "__pycache__", "data", ".hypothesis",
        ".ruff_cache", ".pytest_cache", "*.db*"))
    # pip's own build isolation (setuptools from the configured, here local, indexes).
    _run(sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", tmp / "dist", src,
         cwd=tmp)
    (wheel,) = (tmp / "dist").glob("softarm-*.whl")
    _run(sys.executable, "-m", "venv", "--without-pip", tmp / "venv", cwd=tmp)
    py = tmp / "venv" / "bin" / "python"
    _run(sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "--no-index", "-q",
         wheel, cwd=tmp)
    # The dependencies: this environment's packages, after the venv's own (so the wheel's
    # app/ and core/ win over any editable checkout listed there).
    site = Path(_run(py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])",
                     cwd=tmp).strip())
    (site / "_deps.pth").write_text(str(Path(fastapi.__file__).resolve().parent.parent) + "\n")
    elsewhere = tmp / "elsewhere"
    elsewhere.mkdir()
    return py.parent, elsewhere


@pytest.mark.slow
def test_the_installed_package_imports_from_the_venv_not_the_checkout(installed):
    bin_dir, cwd = installed
    where = _run(bin_dir / "python", "-c", "import app, core; print(app.__file__); "
                 "print(core.__file__)", cwd=cwd).split()
    assert all(str(bin_dir.parent) in w for w in where), where


@pytest.mark.slow
def test_softarm_shape_runs_from_another_directory(installed):
    bin_dir, cwd = installed
    out = json.loads(_run(bin_dir / "softarm", "shape", "--p1-kpa", "20", "--p2-kpa", "0",
                          "--json", cwd=cwd))
    assert len(out["theta_markers_rad"]) == 10 and out["tip_y_m"] != 0.0


@pytest.mark.slow
def test_softarm_serve_runs_and_serves_the_dashboard(installed):
    bin_dir, cwd = installed
    port = free_port()
    env = dict(os.environ, SOFTARM_TOKEN=TOKEN, SOFTARM_FLUSH_S="0.2")
    proc = subprocess.Popen([bin_dir / "softarm", "serve", "--db", cwd / "data" / "lab.db",
                             "--port", str(port), "--no-viser", "--state", "truth"],
                            cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{base}/api/health", timeout=1).json()["status"] == "ok":
                    break
            except httpx.HTTPError:
                pass
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "softarm serve did not come up"
            time.sleep(0.2)
        page = httpx.get(f"{base}/", params={"token": TOKEN}, timeout=5)
        assert page.status_code == 200 and "/static/js/app.js" in page.text
        js = httpx.get(f"{base}/static/js/app.js", timeout=5)
        assert js.status_code == 200 and "import" in js.text
        assert (cwd / "data" / "lab.db").is_file()  # migrations from the wheel ran
    finally:
        proc.terminate()
        proc.wait(15)
