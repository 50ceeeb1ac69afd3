"""A 3D rig (muscles around the backbone, issue 38) given to the commands that are still planar:
refused in one line, exit 2, before anything starts (``serve`` and ``twin`` take it:
tests/server/test_server3d.py; ``experiment convergence`` and ``experiment tracking`` run the 3D
experiments: tests/cli/test_experiment3d_cli.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.cli import main

RIGS = Path(__file__).resolve().parents[2] / "rigs"


@pytest.mark.parametrize("argv", [["shape"], ["experiment", "replication", "--out", "{tmp}"],
                                  ["experiment", "gain-sweep", "--out", "{tmp}"]])
def test_the_planar_commands_refuse_a_3d_rig_in_one_line(argv, tmp_path, capsys):
    argv = [a.format(tmp=tmp_path) for a in argv]
    assert main([*argv, "--rig", str(RIGS / "sim_ring3.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "a 3D rig" in err[0] and "planar rigs only" in err[0], err


def test_convergence_takes_a_3d_rig_and_refuses_its_planar_options_in_one_line(tmp_path,
                                                                                 capsys):
    out = tmp_path / "out"
    assert main(["experiment", "convergence", "--rig", str(RIGS / "sim_ring3.toml"),
                 "--pressures-kpa", "10", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--pressures-kpa: planar rigs only" in err[0], err
    assert not out.exists()
