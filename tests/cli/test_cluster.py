"""Experiments on Dask (app/cli/cluster.py, app/cli/sweep.py, app/cli/experiment.py): the same
results in this process and on worker processes, failures and Ctrl-C that lose nothing that
finished, and ``--sweep`` axes validated and grouped. Clusters here are small: threads where the
point is the Dask path itself, real processes only for the bit-for-bit check."""

from __future__ import annotations

import dataclasses
import json

import pytest

from app.cli import experiment as cli_experiment
from app.cli import main
from app.cli.cluster import Execution, run_tasks
from core.experiments import TrialSpec, plant_target, run_trial

THREADS = Execution(workers=2, threads=True)


def _square_unless_two(x: int) -> int:
    if x == 2:
        raise ValueError("two is refused")
    return x * x


@pytest.mark.parametrize("execution", [Execution(workers=1), THREADS], ids=["here", "dask"])
def test_results_keep_task_order_and_a_failure_loses_no_other(execution):
    seen = []
    out = run_tasks(_square_unless_two, list(range(6)), execution,
                    progress=lambda d, n: seen.append((d, n)), label=lambda x: f"task {x}",
                    announce=lambda line: None)
    assert out.results == [0, 1, None, 9, 16, 25]
    assert [(f.index, f.label) for f in out.failures] == [(2, "task 2")]
    assert "ValueError: two is refused" in out.failures[0].error
    assert "_square_unless_two" in out.failures[0].traceback
    assert seen[-1] == (6, 6) and not out.interrupted


def _slow(x: int) -> int:
    import time

    time.sleep(0.05)
    return x


@pytest.mark.parametrize("execution", [Execution(workers=1), THREADS], ids=["here", "dask"])
def test_ctrl_c_cancels_what_is_pending_and_keeps_what_finished(execution):
    def progress(done, _total):
        if done == 3:
            raise KeyboardInterrupt

    out = run_tasks(_slow, list(range(40)), execution, progress=progress,
                    announce=lambda line: None)
    assert out.interrupted
    finished = [r for r in out.results if r is not None]
    assert 3 <= len(finished) < 40
    assert all(out.results[r] == r for r in finished)


def test_execution_refuses_bad_options():
    with pytest.raises(ValueError, match="--workers"):
        Execution(workers=0)
    with pytest.raises(ValueError, match="--scheduler"):
        Execution(scheduler="localhost:8786")


def test_an_unreachable_scheduler_is_a_clear_error():
    from tests.helpers.server_harness import free_port

    gone = Execution(scheduler=f"tcp://127.0.0.1:{free_port()}", connect_timeout_s=1.0)
    with pytest.raises(ValueError, match="no Dask scheduler answered"):
        run_tasks(_slow, [1], gone, announce=lambda line: None)


SMALL = ["--trials", "2", "--duration-s", "1.5", "--pressures-kpa", "10"]


def _json(path):
    return json.loads(path.read_text())


def _without_wall_clock(value):
    """The JSON less fields named ``wall_*`` (how long the run took: the one thing that may
    differ between a serial and a parallel run); everything else must match exactly."""
    if isinstance(value, dict):
        return {k: _without_wall_clock(v) for k, v in value.items()
                if not k.startswith("wall_")}
    if isinstance(value, list):
        return [_without_wall_clock(v) for v in value]
    return value


@pytest.mark.slow
def test_serial_and_two_worker_processes_write_the_same_files_bit_for_bit(tmp_path):
    argv = ["experiment", "convergence", *SMALL, "--sweep", "rod.youngs_modulus_pa=80e3,100e3"]
    assert main([*argv, "--workers", "1", "--out", str(tmp_path / "serial")]) == 0
    assert main([*argv, "--workers", "2", "--out", str(tmp_path / "dask")]) == 0
    assert (tmp_path / "serial" / "convergence.md").read_bytes() == \
        (tmp_path / "dask" / "convergence.md").read_bytes()
    # Floats compare exactly here (json round-trips them bit for bit).
    serial, dask = (_without_wall_clock(_json(tmp_path / d / "convergence.json"))
                    for d in ("serial", "dask"))
    assert serial == dask
    data = _json(tmp_path / "dask" / "convergence.json")
    assert len(data["sweep"]) == 2 and all(len(p["trials"]) == 2 for p in data["sweep"])


def test_a_running_scheduler_gives_the_same_results(tmp_path):
    from distributed import LocalCluster

    argv = ["experiment", "replication", "--pressures-kpa", "10", "20", "--duration-s", "1.5"]
    assert main([*argv, "--workers", "1", "--out", str(tmp_path / "serial")]) == 0
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp://",
                      dashboard_address=":0") as cluster:
        assert main([*argv, "--scheduler", cluster.scheduler_address,
                     "--out", str(tmp_path / "remote")]) == 0
    assert _json(tmp_path / "serial" / "replication.json") == \
        _json(tmp_path / "remote" / "replication.json")


def test_a_failed_trial_is_reported_with_its_seed_and_the_others_are_written(
        tmp_path, monkeypatch, capsys):
    real = cli_experiment.run_task

    def flaky(task):
        if task.spec.seed == 1:
            raise RuntimeError("solver blew up")
        return real(task)

    monkeypatch.setattr(cli_experiment, "run_task", flaky)
    rc = main(["experiment", "convergence", *SMALL, "--workers", "1", "--out", str(tmp_path)])
    assert rc == cli_experiment.EXIT_TRIALS_FAILED
    data = _json(tmp_path / "convergence.json")
    assert [t["seed"] for t in data["trials"]] == [0]
    (failed,) = data["failed"]
    assert failed["seed"] == 1 and "solver blew up" in failed["error"]
    assert failed["label"] == "convergence P=10 kPa" and failed["spec"]["duration_s"] == 1.5
    err = capsys.readouterr().err
    assert "trial failed: convergence P=10 kPa (seed 1): RuntimeError: solver blew up" in err


def test_ctrl_c_writes_the_trials_that_finished(tmp_path, monkeypatch):
    real = cli_experiment.run_task

    def interrupted_at_the_third(task):
        if task.spec.seed == 2:
            raise KeyboardInterrupt
        return real(task)

    monkeypatch.setattr(cli_experiment, "run_task", interrupted_at_the_third)
    rc = main(["experiment", "convergence", "--trials", "4", "--duration-s", "1.5",
               "--pressures-kpa", "10", "--workers", "1", "--out", str(tmp_path)])
    assert rc == cli_experiment.EXIT_INTERRUPTED
    data = _json(tmp_path / "convergence.json")
    assert [t["seed"] for t in data["trials"]] == [0, 1]
    assert data["interrupted"] == {"finished": 2, "planned": 4}
    assert "| 10 | " in (tmp_path / "convergence.md").read_text()


def test_a_sweep_groups_the_table_by_its_axes_and_each_point_is_its_rig(tmp_path, rig, capsys):
    rc = main(["experiment", "convergence", "--trials", "1", "--duration-s", "1.5",
               "--pressures-kpa", "10", "--workers", "1", "--out", str(tmp_path),
               "--sweep", "controller.gain_lower_bound=1e4,1e6",
               "--sweep", "trial.noise_rad=0,0.02"])
    assert rc == 0
    data = _json(tmp_path / "convergence.json")
    assert data["axes"] == ["controller.gain_lower_bound", "trial.noise_rad"]
    assert [p["point"] for p in data["sweep"]] == [
        {"controller.gain_lower_bound": 1e4, "trial.noise_rad": 0.0},
        {"controller.gain_lower_bound": 1e4, "trial.noise_rad": 0.02},
        {"controller.gain_lower_bound": 1e6, "trial.noise_rad": 0.0},
        {"controller.gain_lower_bound": 1e6, "trial.noise_rad": 0.02}]
    # A point's trial is exactly the trial of the rig and spec that point names.
    swept = rig.replace(controller=dataclasses.replace(rig.controller, gain_lower_bound=1e6))
    spec = TrialSpec(duration_s=1.5, noise_rad=0.02)
    direct = run_trial(swept, plant_target(swept, (10e3, 0.0)), spec).summary()
    assert data["sweep"][3]["trials"] == [json.loads(json.dumps(direct))]
    assert data["sweep"][0]["trials"] != data["sweep"][3]["trials"]
    table = (tmp_path / "convergence.md").read_text().splitlines()
    assert table[0].startswith("| controller.gain_lower_bound | trial.noise_rad | P (kPa) |")
    assert table[2].startswith("| 10000 | 0 | 10 |") and len(table) == 6
    assert not (tmp_path / "convergence.png").exists()


@pytest.mark.parametrize("argv, says", [
    (["convergence", "--sweep", "rod.youngs_modulus_pa"], "expected SECTION.FIELD="),
    (["convergence", "--sweep", "rods.youngs_modulus_pa=1"], "unknown section 'rods'"),
    (["convergence", "--sweep", "rod.youngs=1,2"], "unknown field"),
    (["convergence", "--sweep", "rod.youngs_modulus_pa=1e5,abc"], "'abc' is not a number"),
    (["convergence", "--sweep", "rod.youngs_modulus_pa=-5"], "youngs_modulus_pa"),
    (["convergence", "--sweep", "rod.youngs_modulus_pa=1e5,1e5"], "given twice"),
    (["convergence", "--sweep", "grid.n_nodes=20.5"], "not a whole number"),
    (["convergence", "--sweep", "grid.marker_s_m=0.1"], "cannot be swept"),
    (["convergence", "--sweep", "trial.state=truth,camera"], "state"),
    (["convergence", "--sweep", "trial.seed=1,2"], "--seed and --trials"),
    (["gain-sweep", "--sweep", "controller.gain_lower_bound=1e4"], "--lower-bounds"),
    (["convergence", "--sweep", "rod.youngs_modulus_pa=1e5", "--sweep",
      "rod.youngs_modulus_pa=2e5"], "swept twice"),
    (["convergence", "--workers", "0"], "--workers must be at least 1"),
    (["convergence", "--scheduler", "localhost:8786"], "--scheduler must be"),
])
def test_bad_sweeps_and_execution_options_are_one_line_errors(argv, says, tmp_path, capsys):
    assert main(["experiment", *argv, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0], err


def test_edge_unit_axes_convert_like_a_rig_file(tmp_path):
    rc = main(["experiment", "replication", "--pressures-kpa", "5", "--duration-s", "1",
               "--workers", "1", "--out", str(tmp_path),
               "--sweep", "controller.max_pressure_kpa=20,25"])
    assert rc == 0
    data = _json(tmp_path / "replication.json")
    assert [p["point"] for p in data["sweep"]] == [{"controller.max_pressure_kpa": 20.0},
                                                   {"controller.max_pressure_kpa": 25.0}]
