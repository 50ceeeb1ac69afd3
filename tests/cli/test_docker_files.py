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


# -- the compose file as the Docker tooling reads it (issue 36) -----------------------------------
# No image is built here: `podman build` (Debian's podman, vfs storage) cannot pull the base
# image python:3.11-slim, because this network reaches no container registry (DNS: "lookup
# registry-1.docker.io: no such host"). Debian's docker-compose validates the file, resolves
# its anchors and profiles, and its normalised output is checked against what the server needs.
# CI installs docker-compose and sets SOFTARM_REQUIRE_COMPOSE=1, so there it fails, not skips.

def _compose_config() -> dict:
    import os
    import shutil
    import subprocess

    exe = shutil.which("docker-compose")
    if exe is None:
        if os.environ.get("SOFTARM_REQUIRE_COMPOSE") == "1":
            pytest.fail("SOFTARM_REQUIRE_COMPOSE=1 but no docker-compose (apt-get install "
                        "docker-compose)")
        pytest.skip("no docker-compose (Debian: apt-get install docker-compose)")
    out = subprocess.run([exe, "-f", str(ROOT / "docker-compose.yml"), "config"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300,
                         env={**os.environ, "COMPOSE_PROFILES": "hardware,postgres"})
    assert out.returncode == 0, out.stderr
    return yaml.safe_load(out.stdout)


def _flag(cmd: list[str], name: str) -> str | None:
    return cmd[cmd.index(name) + 1] if name in cmd else None


def test_docker_compose_validates_the_file_and_it_gives_the_server_what_it_needs():
    config = _compose_config()
    services = config["services"]
    assert {"twin", "softarm", "softarm-hardware", "softarm-pg", "postgres"} <= set(services)
    dockerfile = (ROOT / "Dockerfile").read_text()
    # The image's user owns /data, the volume every server keeps its records and replays in.
    assert "USER softarm" in dockerfile and "chown softarm /data" in dockerfile
    for name in ("softarm", "softarm-hardware", "softarm-pg"):
        svc = services[name]
        cmd = svc["command"]
        port, viser_port = _flag(cmd, "--port"), _flag(cmd, "--viser-port")
        # Both listen where a published port reaches them, and are published on loopback only.
        assert _flag(cmd, "--host") == "0.0.0.0" and _flag(cmd, "--viser-host") == "0.0.0.0"
        published = {p.removesuffix("/tcp") for p in svc["ports"]}
        assert published == {f"127.0.0.1:{port}:{port}", f"127.0.0.1:{viser_port}:{viser_port}"}
        # Records in the volume (SQLite under /data, or PostgreSQL with its files under /data).
        assert "softarm-data:/data:rw" in svc["volumes"] or "softarm-data:/data" in svc["volumes"]
        where = _flag(cmd, "--db") or _flag(cmd, "--data-dir")
        assert where is not None and where.startswith("/data"), (name, cmd)
        # The healthcheck asks the server's own health route on the port it serves.
        check = " ".join(svc["healthcheck"]["test"])
        assert f"http://127.0.0.1:{port}/api/health" in check, check
        # One rig per container: its loop real-time (rt_priority is 0 by default), which needs
        # the capability; the token passes through from the host when set.
        assert svc["environment"].get("SOFTARM_RT_PRIORITY") == "50", name
        assert "SYS_NICE" in svc.get("cap_add", []), name
        assert "SOFTARM_TOKEN" in svc["environment"], name
    # The sim server reaches its twin service's board and shared memory by the names the twin
    # is started with.
    twin = services["twin"]["command"]
    import json

    ends = json.loads(services["softarm"]["environment"]["SOFTARM_TWIN_ENDPOINTS"])
    name = _flag(twin, "--name")
    assert ends["camera"] == f"{name}-camera" and ends["truth"] == f"{name}-truth"
    assert ends["board_port"] == f"socket://twin:{_flag(twin, '--board-tcp').split(':')[1]}"
    assert services["softarm"]["ipc"] == "service:twin"
    assert services["twin"]["ipc"] == "shareable"
    # The PostgreSQL server's URL names the postgres service and its database and user.
    url = services["softarm-pg"]["environment"]["SOFTARM_DB_URL"]
    env = services["postgres"]["environment"]
    assert url.startswith(f"postgresql+psycopg://{env['POSTGRES_USER']}:")
    assert url.endswith(f"@postgres:5432/{env['POSTGRES_DB']}")
