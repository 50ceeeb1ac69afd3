"""The Cosserat plant on PyElastica (core/plant_elastica.py): same interface as the chain, signs,
the hanging rod, and its settled shape near the statics. Short rods (10 elements) keep these to
seconds; docs/model.md has the 30/50/100-element comparison (docs/elastica_checks.py)."""

from __future__ import annotations

import dataclasses
import json
import sys

import numpy as np
import pytest

from core.plants import PLANTS, make_plant


def test_a_missing_pyelastica_is_a_clear_error(rig, monkeypatch):
    monkeypatch.setitem(sys.modules, "elastica", None)  # import elastica now raises
    monkeypatch.delitem(sys.modules, "core.plant_elastica", raising=False)
    with pytest.raises(ValueError, match=r"pip install -e '\.\[elastica\]'"):
        make_plant("elastica", rig)
    with pytest.raises(ValueError, match="plant must be one of"):
        make_plant("cosserat", rig)
    assert PLANTS == ("chain", "elastica")


elastica = pytest.importorskip("elastica", reason="PyElastica is the optional extra .[elastica]")


@pytest.fixture(scope="module")
def short_rig(rig):
    return rig.replace(grid=dataclasses.replace(rig.grid, n_nodes=10))


def test_same_interface_as_the_chain(short_rig):
    plant = make_plant("elastica", short_rig)
    chain = make_plant("chain", short_rig)
    for p in (plant, chain):
        p.step(1 / 30, (5e3, 0.0))
        assert p.theta.shape == (10,) and p.omega.shape == (10,)
        assert p.points_m.shape == (11, 2)
        assert p.grid.n == 10
        assert p.time_s == pytest.approx(1 / 30)
        lagged = 5e3 * (1.0 - np.exp(-1 / 30 / short_rig.regulator.time_constant_s))
        assert p.regulator_pressures_pa[0] == pytest.approx(lagged, rel=1e-9)
    with pytest.raises(ValueError):
        plant.step(0.0, (0.0, 0.0))


def test_hangs_straight_down_at_zero_pressure(short_rig):
    plant = make_plant("elastica", short_rig)
    plant.settle((0.0, 0.0), duration_s=0.3, dt=1 / 30)
    tip = plant.points_m[-1]
    assert abs(tip[0]) < 1e-9
    # Its own weight stretches the rod (E A = 15 N, weight 0.53 N): a few mm, not cm.
    assert 0.3 < tip[1] < 0.31
    assert np.max(np.abs(plant.theta)) < 1e-9


@pytest.mark.parametrize("pressures, sign", [((5e3, 0.0), 1.0), ((0.0, 5e3), -1.0)])
def test_muscle_one_bends_toward_plus_theta(short_rig, pressures, sign):
    plant = make_plant("elastica", short_rig)
    plant.settle(pressures, duration_s=0.5, dt=1 / 30)
    assert sign * plant.points_m[-1][0] > 0.05
    assert sign * plant.theta[-1] > 1.0
    assert np.all(sign * plant.curvature_per_m > 0)


@pytest.mark.slow
def test_settles_near_the_statics(short_rig, statics):
    """10 elements against the statics: within 3.5 cm at 10 kPa (measured 2.7 cm; a wrong sign
    or a factor 2 in the muscle moment is off by far more; the 30-100 element figures are in
    docs/model.md). More drag only to settle sooner: the equilibrium is the same."""
    damped = short_rig.replace(plant=dataclasses.replace(short_rig.plant,
                                                         air_damping_n_s_m2=5.0))
    plant = make_plant("elastica", damped)
    plant.settle((10e3, 0.0), duration_s=2.0, dt=1 / 30)
    gap = np.linalg.norm(plant.points_m[-1] - statics.solve((10e3, 0.0)).tip_m)
    assert gap < 0.035


def test_cli_runs_an_experiment_on_the_cosserat_plant(tmp_path):
    """Lock-step on PyElastica: a 0.3 s replication trial says which plant made it and what
    it cost in wall seconds per simulated second."""
    from app.cli import main

    rc = main(["experiment", "replication", "--plant", "elastica", "--pressures-kpa", "5",
               "--duration-s", "0.3", "--workers", "1", "--out", str(tmp_path)])
    assert rc == 0
    data = json.loads((tmp_path / "replication.json").read_text())
    assert data["plant"] == "elastica" and data["model_correction"] is False
    cost = json.loads((tmp_path / "replication.cost.json").read_text())
    assert cost["plant"] == "elastica" and cost["wall_s_per_sim_s"] > 0
    assert set(data["trials"][0]) >= {"settled_pressure_kpa", "converged", "final_error"}
