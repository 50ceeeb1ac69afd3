"""A plant that is not the controller's model (issue 34): the end-clamped Cosserat rod is
selectable by name, every result prints its static mismatch against the model, and the
tracking feedforward is the model's inverse statics, never the plant's generating pressures."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from core.experiments import plant_target, plant_trajectory, static_mismatch
from core.inverse_statics import InverseStatics
from core.plants import ELASTICA_PLANTS, PLANTS, is_elastica, make_plant


def test_the_plants_by_name():
    assert PLANTS == ("chain", "elastica", "elastica-endclamp")
    assert set(ELASTICA_PLANTS) == {"elastica", "elastica-endclamp"}
    assert is_elastica("elastica-endclamp") and not is_elastica("chain")


def test_static_mismatch_is_zero_on_the_chain_and_grows_with_a_plant_offset(rig):
    """The chain's statics are the model's (mismatch 0); a [plant] offset of the muscle force
    makes the arm's shape at the same pressures another one, and the mismatch says how far."""
    assert static_mismatch(rig, plant_target(rig, (20e3, 0.0))) < 1e-9
    weak = rig.replace(plant=dataclasses.replace(rig.plant, muscle_force_scale=0.75))
    off = static_mismatch(weak, plant_target(weak, (20e3, 0.0)))
    weaker = rig.replace(plant=dataclasses.replace(rig.plant, muscle_force_scale=0.5))
    assert 0.05 < off < static_mismatch(weaker, plant_target(weaker, (20e3, 0.0)))


def test_the_cli_prints_and_records_the_mismatch(tmp_path, capsys):
    from app.cli import main

    rc = main(["experiment", "convergence", "--pressures-kpa", "10", "--trials", "1",
               "--duration-s", "0.3", "--workers", "1", "--sweep",
               "plant.muscle_force_scale=0.75", "--out", str(tmp_path)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "static mismatch of the chain plant against the controller's model" in printed
    data = json.loads((tmp_path / "convergence.json").read_text())
    recorded = data["sweep"][0]["per_pressure"]["10"]["static_mismatch"]
    assert recorded > 0.01 and f"{recorded:.4f}" in printed
    assert "static mismatch |" in (tmp_path / "convergence.md").read_text()


def test_inverse_statics_gives_back_the_pressures_of_the_models_own_shapes(rig, statics):
    inv = InverseStatics(rig)
    for p in ((5e3, 0.0), (20e3, 0.0), (0.0, 30e3), (3e3, 7e3)):
        np.testing.assert_allclose(inv.pressures(statics.solve(p).theta), p, atol=1.0)


def test_the_tracking_feedforward_is_the_models_not_the_generating_pressures(rig, statics):
    """On an arm whose muscles are 25 % weak the trajectory's shapes are the weak arm's; the
    feedforward is what the model says holds them (less than the generating pressure, since
    the model's muscle is the stronger), unless the oracle is asked for."""
    weak = rig.replace(plant=dataclasses.replace(rig.plant, muscle_force_scale=0.75))
    ends = ((10e3, 0.0), (0.0, 10e3))
    model = plant_trajectory(weak, *ends, 0.2, 5.0, table_points=9)
    oracle = plant_trajectory(weak, *ends, 0.2, 5.0, table_points=9, oracle_feedforward=True)
    assert model.spec()["feedforward"] == "model"
    assert oracle.at(0.0).pressures_pa == pytest.approx(ends[0])
    p0 = model.at(0.0).pressures_pa
    assert 6e3 < p0[0] < 9.5e3 and p0[1] < 1.0  # the model's, for the weak arm's shape
    np.testing.assert_allclose(p0, InverseStatics(weak).pressures(model.at(0.0).theta_grid_rad),
                               atol=1.0)


pytest.importorskip("elastica", reason="PyElastica is the optional extra .[elastica]")


def test_the_end_clamped_rod_holds_its_first_element_rigid(rig):
    """``elastica-endclamp`` is PyElastica's ordinary clamp at the rod's end: element 0 does
    not bend, so at 10 elements its settled tip stands ~ds off the centred rod's (cm, not mm)."""
    from core.plant_elastica import ElasticaPlant

    short = rig.replace(grid=dataclasses.replace(rig.grid, n_nodes=10),
                        plant=dataclasses.replace(rig.plant, air_damping_n_s_m2=5.0))
    end = make_plant("elastica-endclamp", short)
    centred = make_plant("elastica", short)
    assert isinstance(end, ElasticaPlant) and not end.centred_clamp and centred.centred_clamp
    for plant in (end, centred):
        plant.settle((10e3, 0.0), duration_s=1.0, dt=1 / 30)
    assert np.linalg.norm(end.points_m[-1] - centred.points_m[-1]) > 0.01
