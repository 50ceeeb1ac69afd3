"""`softarm experiment convergence|tracking` on a 3D rig (issue 38, app/cli/experiment3d.py):
the posture trials written with their targets' labels and converged flags, the cone's RMS per
seed, the same results on a Dask scheduler as in this process, bad input refused in one line
before anything is written, and the planar command as it was.

Kept cheap: rigs/sim_ring3.toml on a 10-node grid, the 3D chain twin (``--plant chain``; the
PyElastica rod is seconds per simulated second), one magnitude, seconds-long trials."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from app.cli import main

RIGS = Path(__file__).resolve().parents[2] / "rigs"
LABELS = ["on 1 @ 4 kPa", "between 1,2 @ 4 kPa", "on 2 @ 4 kPa", "between 2,3 @ 4 kPa"]


@pytest.fixture(scope="module")
def ring10(tmp_path_factory) -> str:
    """rigs/sim_ring3.toml (its [rod3d] backbone included) on a 10-node grid."""
    text = (RIGS / "sim_ring3.toml").read_text()
    assert "n_nodes = 30" in text
    path = tmp_path_factory.mktemp("rig") / "ring10.toml"
    path.write_text(text.replace("n_nodes = 30", "n_nodes = 10"))
    return str(path)


def _json(path: Path):
    return json.loads(path.read_text())


CONVERGENCE = ["experiment", "convergence", "--plant", "chain", "--magnitudes-kpa", "4",
               "--seeds", "3", "--sweep", "controller.gain_lower_bound=5e4"]


def test_3d_convergence_writes_its_trials_with_the_targets_labels_and_converged_flags(
        ring10, tmp_path, capsys):
    # 2 s: the bends toward a muscle converge (in 0.7-0.8 s on this twin), those between two
    # muscles do not yet (3 s): both flags are written.
    rc = main([*CONVERGENCE, "--rig", ring10, "--duration-s", "2", "--workers", "1",
               "--out", str(tmp_path)])
    assert rc == 0
    data = _json(tmp_path / "convergence.json")
    assert data["dimensions"] == 3 and data["plant"] == "chain" and "twin" in data["plant_note"]
    assert data["rod3d"]["torsion_factor"] == 200.0  # the rig file's [rod3d]
    (point,) = data["sweep"]
    assert point["controller_overrides"] == {"gain_lower_bound": 5e4}
    trials = point["trials"]
    assert [t["label"] for t in trials] == LABELS and all(t["seed"] == 3 for t in trials)
    assert [t["converged"] for t in trials] == [True, False, True, False]
    assert [t["target_kpa"] for t in trials] == [[4, 0, 0], [2, 2, 0], [0, 4, 0], [0, 2, 2]]
    assert point["per_seed"]["3"]["converged"] == 2
    assert set(point["per_seed"]["3"]["final_errors"]) == set(LABELS)
    assert point["per_target"]["on 1 @ 4 kPa"]["time_to_converge_s_mean"] < 1.5
    with open(tmp_path / "convergence.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["label"], r["converged"]) for r in rows] == [
        (lab, str(c)) for lab, c in zip(LABELS, [True, False, True, False], strict=True)]
    records = [json.loads(line) for line in
               (tmp_path / "convergence.trials.jsonl").read_text().splitlines()]
    assert len(records) == 4 and len(records[0]["error"]) == len(records[0]["t_s"]) > 10
    cost = _json(tmp_path / "convergence.cost.json")
    assert "load average" in cost["load_before"] and cost["simulated_s"] == 8.0
    out = capsys.readouterr().out
    assert "converged per seed: {3: 2} of 4" in out
    assert "| on 1 @ 4 kPa | True | 1/1 |" in (tmp_path / "convergence.md").read_text()


def test_3d_tracking_writes_the_rms_after_the_first_cycle_per_seed(ring10, tmp_path):
    rc = main(["experiment", "tracking", "--rig", ring10, "--plant", "chain",
               "--frequency-hz", "0.5", "--cycles", "2", "--phases", "6", "--seeds", "0", "1",
               "--workers", "1", "--out", str(tmp_path)])
    assert rc == 0
    data = _json(tmp_path / "tracking.json")
    assert data["experiment"] == "tracking" and data["dimensions"] == 3
    assert data["magnitude_kpa"] == 4.0 and data["lead_s"] == 0.15  # the regulators' lag
    assert data["cone"]["phases"] == 6 and data["cone"]["all_stable"]
    row = data["per_frequency"]["0.5"]
    assert row["trials"] == 2 and row["duration_s"] == 4.0
    rms = row["rms_per_seed"]
    assert set(rms) == {"0", "1"} and all(0 < v < 10 for v in rms.values())
    assert rms["0"] != rms["1"]  # each seed its own plant and noise
    trial = data["trials"]["0.5"][0]
    assert trial["rms_error_after_first_cycle"] == rms["0"]
    assert len(trial["cycle_rms_error"]) == 2 and "error" not in trial  # series: in .jsonl
    with open(tmp_path / "tracking.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["seed"] for r in rows] == ["0", "1"]
    assert float(rows[1]["rms_error_after_first_cycle"]) == rms["1"]
    assert "f = 0.5 Hz: RMS ‖e‖ after cycle 1 per seed" in (tmp_path / "tracking.md").read_text()


def _without_wall_clock(value):
    if isinstance(value, dict):
        return {k: _without_wall_clock(v) for k, v in value.items()
                if not k.startswith(("wall_", "build_wall"))}
    if isinstance(value, list):
        return [_without_wall_clock(v) for v in value]
    return value


def test_3d_trials_on_a_dask_scheduler_are_the_trials_run_here(ring10, tmp_path):
    from distributed import LocalCluster

    argv = [*CONVERGENCE, "--rig", ring10, "--duration-s", "1"]
    assert main([*argv, "--workers", "1", "--out", str(tmp_path / "here")]) == 0
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp://",
                      dashboard_address=":0") as cluster:
        assert main([*argv, "--scheduler", cluster.scheduler_address,
                     "--out", str(tmp_path / "dask")]) == 0
    here, dask = (_without_wall_clock(_json(tmp_path / d / "convergence.json"))
                  for d in ("here", "dask"))
    assert here == dask and len(here["sweep"][0]["trials"]) == 4


@pytest.mark.parametrize("argv, says", [
    (["convergence", "--plant", "elastica-endclamp"], "--plant elastica-endclamp: unknown on a "
                                                      "3D rig"),
    (["convergence", "--plant", "rubber"], "--plant rubber: unknown on a 3D rig"),
    (["convergence", "--magnitudes-kpa", "40"], "--magnitudes-kpa: 40 kPa is beyond the "
                                                "muscles' limit (30 kPa)"),
    (["convergence", "--magnitudes-kpa", "0"], "--magnitudes-kpa: 0 must be positive"),
    (["convergence", "--magnitudes-kpa", "4", "4"], "--magnitudes-kpa: a magnitude is given "
                                                    "twice"),
    (["convergence", "--seeds", "1", "1"], "--seeds: a seed is given twice"),
    (["convergence", "--duration-s", "0"], "--duration-s must be positive"),
    (["convergence", "--pressures-kpa", "10"], "--pressures-kpa: planar rigs only"),
    (["convergence", "--trials", "2"], "--trials: planar rigs only; this 3D rig's experiment "
                                       "convergence does not take it (use --seeds)"),
    (["convergence", "--seed", "0"], "--seed: planar rigs only"),
    (["convergence", "--state", "vision"], "--state vision: planar rigs only"),
    (["convergence", "--controller", "ilc"], "--controller: planar rigs only"),
    (["convergence", "--sweep", "rod.youngs_modulus_pa=1e5"], "sweep the controller's "
                                                               "settings only"),
    (["convergence", "--sweep", "controller.rate_hz=10"], "this experiment sets it (--rate-hz)"),
    (["tracking", "--between-kpa", "10,0,0", "0,10,0"], "--between-kpa: planar rigs only"),
    (["tracking", "--oracle-feedforward"], "--oracle-feedforward: planar rigs only"),
    (["tracking", "--magnitude-kpa", "31"], "--magnitude-kpa: 31 kPa is beyond"),
    (["tracking", "--frequency-hz", "0"], "--frequency-hz: 0 must be positive"),
    (["tracking", "--phases", "2"], "--phases: 2 is too few"),
    (["tracking", "--frequency-hz", "0.5", "--cycles", "1"], "--cycles: 2 s at 0.5 Hz ends "
                                                              "within the first cycle"),
    (["tracking", "--lead-s", "-1"], "--lead-s: -1 must be non-negative"),
])
def test_bad_input_on_a_3d_rig_is_a_one_line_error(argv, says, ring10, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["experiment", *argv, "--rig", ring10, "--workers", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0], err
    assert not out.exists()  # refused before anything was solved or written


@pytest.mark.parametrize("argv, says", [
    (["convergence", "--seeds", "1", "2"], "--seeds: 3D rigs only (muscles around the "
                                           "backbone); a planar rig takes --seed and --trials"),
    (["convergence", "--magnitudes-kpa", "4"], "--magnitudes-kpa: 3D rigs only"),
    (["tracking", "--phases", "12"], "--phases: 3D rigs only"),
    (["convergence", "--plant", "rubber"], "--plant rubber: unknown plant (one of chain, "
                                           "elastica, elastica-endclamp)"),
])
def test_a_planar_rig_refuses_the_3d_options_in_one_line(argv, says, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["experiment", *argv, "--workers", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0], err
    assert not out.exists()


def test_the_planar_convergence_command_writes_what_it_wrote(tmp_path):
    # The planar defaults now filled in by the command (5 trials, 15 s, seed 0, the chain).
    assert main(["experiment", "convergence", "--pressures-kpa", "10", "--duration-s", "1",
                 "--trials", "2", "--workers", "1", "--out", str(tmp_path)]) == 0
    data = _json(tmp_path / "convergence.json")
    assert list(data) == ["experiment", "rate_hz", "state", "stop_error", "plant",
                          "model_correction", "per_pressure", "trials"]
    assert data["plant"] == "chain" and [t["seed"] for t in data["trials"]] == [0, 1]
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "convergence.cost.json", "convergence.json", "convergence.md", "convergence.png"]


def test_the_pyelastica_plant_takes_the_rig_files_backbone(ring10):
    pytest.importorskip("elastica", reason="PyElastica is the optional extra .[elastica]")
    from app.cli.experiment3d import default_plant3d
    from core.experiments3d import Trial3DSpec, trial_parts
    from core.muscle_ring import load_rig3d
    from core.rod3d import MuscleLayout3D, Rod3DParams

    assert default_plant3d() == "elastica"  # the judge, where installed
    rig = load_rig3d(ring10)
    layout = MuscleLayout3D.from_rig(rig)
    _, ctrl, plant, _ = trial_parts(rig, layout, Trial3DSpec(duration_s=1.0))
    assert plant.rod3d == rig.rod3d == ctrl.model.rod3d != Rod3DParams()
    _, _, chain, _ = trial_parts(rig, layout, Trial3DSpec(duration_s=1.0, plant="chain"))
    assert type(chain).__name__ == "Plant3D" and chain.model.rod3d == rig.rod3d
