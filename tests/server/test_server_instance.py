"""One server per rig: a second server on the same database refuses with one line naming the
first (and leaves the first's running trial alone), busy ports are found before anything is
printed, and a bad database file is one line naming the file and what is wrong."""

from __future__ import annotations

import os
import socket

import pytest

from app.cli import main
from app.server.lab import Lab
from app.server.records.db import open_database
from app.server.settings import Settings
from app.server.supervision.instance import StartupError
from tests.helpers.server_harness import LiveServer


def _serve(capsys, *args: str) -> tuple[int, list[str]]:
    rc = main(["serve", "--no-viser", "--state", "truth", *args])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    return rc, err


def test_a_second_server_on_the_same_database_refuses_and_leaves_the_first_alone(
        tmp_path, capsys):
    with LiveServer(tmp_path) as first:
        tid = first.start_trial(target={"from_pressure_kpa": [6, 0]}, timeout_s=60)
        rc, err = _serve(capsys, "--db", str(first.settings.db), "--port", "0")
        assert rc == 2 and len(err) == 1, err
        assert f"pid {os.getpid()}" in err[0] and "port" in err[0], err[0]
        assert "token" not in err[0]
        # In-process too (an embedding or a test): the lab refuses before touching records.
        second = Lab(Settings(db=first.settings.db, token="another-token-1", viser=False,
                              state_source="truth"))
        with pytest.raises(StartupError, match="another softarm server"):
            second.start(None)
        assert first.trial(tid)["status"] == "running"
        assert first.lab.runner.running_trial_id == tid
        first.http.post(f"/api/trials/{tid}/stop")


def test_a_busy_port_is_one_line_before_any_url_or_token(tmp_path, capsys):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        rc, err = _serve(capsys, "--db", str(tmp_path / "a.db"), "--port", str(port))
        assert rc == 2 and len(err) == 1 and f"127.0.0.1:{port}" in err[0], err
        assert "token" not in err[0] and "dashboard" not in err[0]
        # The same for viser's port: found busy before anything starts.
        rc2 = main(["serve", "--state", "truth", "--db", str(tmp_path / "c.db"), "--port", "0",
                    "--viser-port", str(port)])
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert rc2 == 2 and len(err) == 1 and "--viser-port" in err[0], err


def _truncated(path):
    engine = open_database(f"sqlite:///{path}")
    with engine.begin() as c:
        from sqlalchemy import text

        c.execute(text("create table filler (x text)"))
        for _ in range(200):
            c.execute(text("insert into filler values (:x)"), {"x": "y" * 1000})
    engine.dispose()
    size = path.stat().st_size
    with path.open("r+b") as f:
        f.truncate(size // 2)


BAD = {
    "random bytes": (lambda p: p.write_bytes(os.urandom(4096)), "not a SQLite database"),
    "truncated": (_truncated, "truncated"),
    "read-only": (lambda p: (open_database(f"sqlite:///{p}").dispose(), os.chmod(p, 0o444)),
                  "read-only"),
    "a directory": (lambda p: p.mkdir(), "is a directory"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_database_file_is_one_line_naming_it(tmp_path, capsys, case):
    make, words = BAD[case]
    path = tmp_path / "lab.db"
    make(path)
    rc, err = _serve(capsys, "--db", str(path), "--port", "0")
    assert rc == 2 and len(err) == 1, err
    assert str(path) in err[0] and words in err[0], err[0]
