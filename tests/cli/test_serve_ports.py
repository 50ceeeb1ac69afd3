"""`softarm serve` with both its ports taken names both in one line (issue 36: it named one,
and the second was found only once the first was fixed), before printing any URL."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_both_busy_ports_are_named_at_once(tmp_path):
    held = []
    for _ in range(2):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        s.listen()
        held.append(s)
    http, viser = (s.getsockname()[1] for s in held)
    try:
        out = subprocess.run(
            [sys.executable, "-m", "app.cli", "serve", "--port", str(http), "--viser-port",
             str(viser), "--db", str(tmp_path / "lab.db")], cwd=ROOT, capture_output=True,
            text=True, timeout=120, env={**os.environ, "SOFTARM_TOKEN": "ports-test-token-1"})
    finally:
        for s in held:
            s.close()
    assert out.returncode != 0
    err = out.stderr
    assert f"127.0.0.1:{http}" in err and f"127.0.0.1:{viser}" in err, err
    assert "--port" in err and "--viser-port" in err, err
    assert "dashboard" not in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err
