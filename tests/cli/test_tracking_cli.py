"""`softarm experiment tracking` (issue 26): bad trajectories are one-line errors that change
nothing; a short run writes its table, JSON and figure."""

from __future__ import annotations

import json

import pytest

from app.cli import main


@pytest.mark.parametrize("argv, says", [
    (["--frequency-hz", "0"], "--frequency-hz: 0 must be positive"),
    (["--frequency-hz", "-0.1"], "--frequency-hz"),
    (["--frequency-hz", "5"], "slew limit"),  # pi * 5 Hz * 10 kPa = 157 kPa/s > 100 kPa/s
    (["--between-kpa", "10,0"], "--between-kpa: a periodic trajectory needs two shapes"),
    (["--between-kpa", "10,0", "10,0"], "--between-kpa: every pressure vector is the same"),
    (["--between-kpa", "10,0", "40,0"], "--between-kpa"),
    (["--between-kpa", "10,0", "0,10,0"], "--between-kpa"),
    (["--cycles", "0"], "--cycles"),
])
def test_a_bad_trajectory_is_a_one_line_error(argv, says, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["experiment", "tracking", *argv, "--workers", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and says in err, err
    assert not out.exists()  # refused before anything was written


def test_a_short_tracking_run_writes_its_results(tmp_path, capsys):
    rc = main(["experiment", "tracking", "--frequency-hz", "0.5", "--cycles", "1.5",
               "--mode", "pd", "--workers", "1", "--out", str(tmp_path)])
    assert rc == 0
    data = json.loads((tmp_path / "tracking.json").read_text())
    assert data["experiment"] == "tracking" and data["mode"] == "pd"
    assert data["between_kpa"] == [[10.0, 0.0], [0.0, 10.0]]
    row = data["per_frequency"]["0.5"]
    assert row["trials"] == 1 and row["rms_mean"] is not None and row["lag_mean"] is not None
    assert (tmp_path / "tracking.png").stat().st_size > 10_000
    assert "| 0.5 | 1 |" in capsys.readouterr().out


def test_a_tracking_task_survives_pickling_with_the_same_result(rig):
    # What a Dask worker receives: the task through pickle, the trajectory's table with it.
    import pickle

    import numpy as np

    from app.cli.trial_tasks import TrackingTask, run_tracking_task
    from core.experiments import TrackingOptions, TrialSpec, plant_trajectory

    traj = plant_trajectory(rig, (10e3, 0.0), (0.0, 10e3), 0.5, 1.0)
    task = TrackingTask((0, 0.5), "tracking f=0.5 Hz", rig, traj, TrialSpec(seed=3), None,
                        TrackingOptions(lead_s=0.1))
    here, there = run_tracking_task(task), run_tracking_task(pickle.loads(pickle.dumps(task)))
    np.testing.assert_array_equal(here.error, there.error)
    np.testing.assert_array_equal(here.command_pa, there.command_pa)
    assert task.describe()["trajectory"]["frequency_hz"] == 0.5


def test_a_named_controller_runs_the_tracking_experiment(tmp_path, capsys):
    """Issue 37: --controller ilc with a --set on a tracking run: its name and parameters in
    the JSON, each cycle's RMS, and what it learned in learned/ (a seed for the next run)."""
    rc = main(["experiment", "tracking", "--frequency-hz", "0.5", "--cycles", "3",
               "--controller", "ilc", "--set", "gain=0.8", "--workers", "1",
               "--out", str(tmp_path)])
    assert rc == 0
    data = json.loads((tmp_path / "tracking.json").read_text())
    assert data["controller"]["name"] == "ilc" and data["controller"]["params"]["gain"] == 0.8
    row = data["per_frequency"]["0.5"]
    assert len(row["cycle_rms_mean"]) == 3 and row["fallbacks"] == 0
    trial = data["trials"]["0.5"][0]
    assert trial["controller_end"]["cycles"] == 3 and trial["controller_end"]["fallback"] is None
    learned = json.loads((tmp_path / "learned" / "f0.5_seed0.json").read_text())
    assert learned["kind"] == "softarm-ilc" and learned["cycle_s"] == 2.0
    assert "| 0.5 | 1 |" in capsys.readouterr().out


@pytest.mark.parametrize("argv, says", [
    (["--controller", "ilc", "--set", "gain=fast"], "--set: ilc: gain: needs a number"),
    (["--controller", "ilc", "--set", "gain=-1"], "--set: ilc: gain: must be > 0"),
    (["--controller", "ilc", "--set", "speed=1"], "--set: ilc: speed: not a parameter"),
    (["--controller", "ilc", "--set", "gain"], "--set gain: needs KEY=VALUE"),
    (["--controller", "no-such"], "--controller: no controller 'no-such'"),
    (["--controller", "ilc", "--lead-s", "0.1"], "--controller: --lead-s"),
])
def test_a_bad_controller_choice_on_tracking_is_a_one_line_error(argv, says, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["experiment", "tracking", *argv, "--workers", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and says in err, err
    assert not out.exists()
