"""A 3D rig (muscles around the backbone, issue 38) given to the commands that are still planar:
refused in one line, exit 2, before anything starts (``serve`` and ``twin`` take it:
tests/server/test_server3d.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.cli import main

RIGS = Path(__file__).resolve().parents[2] / "rigs"


@pytest.mark.parametrize("argv", [["shape"], ["experiment", "convergence", "--out", "{tmp}"]])
def test_the_planar_commands_refuse_a_3d_rig_in_one_line(argv, tmp_path, capsys):
    argv = [a.format(tmp=tmp_path) for a in argv]
    assert main([*argv, "--rig", str(RIGS / "sim_ring3.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "a 3D rig" in err[0] and "planar rigs only" in err[0], err
