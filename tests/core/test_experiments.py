"""The experiments' closed loop and CLI on short runs (the full runs live in docs/results.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli import main
from core.experiments import TrialSpec, perturb_rig, plant_target, run_trial


def test_trial_converges_and_reports_honestly(rig):
    target = plant_target(rig, (10e3, 0.0))
    res = run_trial(rig, target, TrialSpec(duration_s=6.0, seed=1))
    assert res.converged
    assert 0 < res.time_to_converge_s < 6.0
    assert res.final_error < rig.controller.stop_error
    assert res.error[0] > 1.0
    # The loop ends at the pressures that made the target (the commands are clamped to the
    # range by construction, so a range check could not fail; this can).
    np.testing.assert_allclose(res.command_pa[-1], [10e3, 0.0], atol=1e3)
    assert res.summary()["target_pressure_kpa"] == [10.0, 0.0]


def test_a_too_short_trial_is_not_called_converged(rig):
    res = run_trial(rig, plant_target(rig, (10e3, 0.0)), TrialSpec(duration_s=0.3))
    assert not res.converged and res.time_to_converge_s is None


def test_seeds_perturb_the_plant_reproducibly(rig):
    a, b = perturb_rig(rig, 3, 0.05), perturb_rig(rig, 3, 0.05)
    assert a.plant == b.plant
    assert a.plant.youngs_modulus_scale != perturb_rig(rig, 4, 0.05).plant.youngs_modulus_scale


def test_measurement_delay_is_applied(rig):
    target = plant_target(rig, (10e3, 0.0))
    fast = run_trial(rig, target, TrialSpec(duration_s=1.0, noise_rad=0.0, perturbation=0.0))
    late = run_trial(rig, target, TrialSpec(duration_s=1.0, noise_rad=0.0, perturbation=0.0,
                                            delay_s=0.2))
    assert not np.allclose(fast.command_pa, late.command_pa)


def test_cli_convergence_writes_png_and_json(tmp_path, capsys):
    rc = main(["experiment", "convergence", "--pressures-kpa", "10", "--trials", "1",
               "--duration-s", "4", "--workers", "1", "--out", str(tmp_path)])
    assert rc == 0
    data = json.loads((tmp_path / "convergence.json").read_text())
    assert data["trials"][0]["target_pressure_kpa"] == [10.0, 0.0]
    assert (tmp_path / "convergence.png").stat().st_size > 10_000
    assert "| 10 |" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [
    ["experiment", "convergence", "--pressures-kpa", "-5"],
    ["experiment", "convergence", "--pressures-kpa", "40"],
    ["experiment", "convergence", "--trials", "0"],
    ["experiment", "gain-sweep", "--lower-bounds", "-1"],
    ["experiment", "replication", "--rate-hz", "0"],
])
def test_cli_bad_arguments_exit_non_zero_with_one_line(argv, capsys, tmp_path):
    assert main([*argv, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0]


def test_shape_cli_json(capsys):
    assert main(["shape", "--p1-kpa", "20", "--p2-kpa", "0", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert set(data) >= {"tip_y_m", "tip_z_m", "theta_markers_rad", "s_markers_m"}
    assert len(data["theta_markers_rad"]) == 10 and data["tip_y_m"] > 0.15


@pytest.mark.parametrize("argv", [["--p1-kpa", "-1", "--p2-kpa", "0"],
                                  ["--p1-kpa", "31", "--p2-kpa", "0"],
                                  ["--p1-kpa", "1", "--p2-kpa", "0", "--rig", "/nonexistent"]])
def test_shape_cli_refuses_bad_arguments(argv, capsys):
    assert main(["shape", *argv]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
