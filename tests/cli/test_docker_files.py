"""The container files, read (no Docker engine runs on the dev machines): every server service
publishes the dashboard and viser's 3D view on the host's loopback only and tells viser to listen
where a published port reaches it; the build context leaves out build outputs."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

yaml = pytest.importorskip("yaml")


def _servers() -> dict[str, dict]:
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    return {name: svc for name, svc in compose["services"].items()
            if "serve" in (svc.get("command") or [])}


def test_every_server_publishes_viser_on_the_hosts_loopback():
    servers = _servers()
    assert set(servers) == {"softarm", "softarm-hardware", "softarm-pg"}
    for name, svc in servers.items():
        cmd = svc["command"]
        viser_port = cmd[cmd.index("--viser-port") + 1]
        assert cmd[cmd.index("--viser-host") + 1] == "0.0.0.0", name
        # Published, and only on the host's loopback (viser has no authentication).
        assert f"127.0.0.1:{viser_port}:{viser_port}" in svc["ports"], (name, svc["ports"])
        assert all(p.startswith("127.0.0.1:") for p in svc["ports"]), (name, svc["ports"])


def test_the_image_exposes_both_ports_and_ignores_build_outputs():
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert "EXPOSE 8000 8080" in dockerfile and '"--viser-host", "0.0.0.0"' in dockerfile
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert {"build", "dist", ".venv", "data"} <= set(ignored)
