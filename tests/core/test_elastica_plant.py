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
    assert PLANTS == ("chain", "elastica", "elastica-endclamp")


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
    assert data["plant"] == "elastica" and data["model_correction"] is True  # the default
    cost = json.loads((tmp_path / "replication.cost.json").read_text())
    assert cost["plant"] == "elastica" and cost["wall_s_per_sim_s"] > 0
    assert set(data["trials"][0]) >= {"settled_pressure_kpa", "converged", "final_error"}


def test_theta_is_unwrapped_along_s_across_pi(short_rig):
    """A rod whose tangent turns past pi (a 20 kPa tip does for periods at a time): theta is
    continuous along s, as the controller's model has it, not wrapped by 2 pi at the tip."""
    plant = make_plant("elastica", short_rig)
    profile = np.linspace(0.1, 4.0, plant.n_elements)  # rad, past pi beyond element 7
    t = plant._rod.tangents
    t[0], t[1], t[2] = np.sin(profile), np.cos(profile), 0.0
    # Read at the grid's segment centres (element 0 straddles the clamp: its centre is s = 0).
    expected = np.interp(plant.grid.s_nodes, plant._s_elements, profile)
    np.testing.assert_allclose(plant.theta, expected, atol=1e-12)
    assert np.max(np.abs(np.diff(plant.theta))) < 0.5


def test_the_muscles_see_the_regulator_at_the_plants_own_steps(short_rig):
    """Each PyElastica step is driven by the regulator's pressure at its middle (the closed
    form of lag with slew), not one pressure held over the whole control period."""
    from core.plant import lag_with_slew

    plant = make_plant("elastica", short_rig)
    seen = []

    class Spy:
        def __init__(self, inner):
            self.inner = inner

        def step(self, sim, t, h):
            seen.append((float(t) + 0.5 * float(h), float(plant._p_eff[0])))
            return self.inner.step(sim, t, h)

    plant._stepper = Spy(plant._stepper)
    dt = 1 / 30
    for _ in range(3):
        plant.step(dt, (30e3, 0.0))
    times = np.array([s for s, _ in seen])
    got = np.array([p for _, p in seen])
    reg = short_rig.regulator
    want = lag_with_slew(np.zeros(2), np.array([30e3, 0.0]), reg.time_constant_s,
                         reg.slew_rate_pa_s, times)[:, 0]
    assert len(seen) > 30
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-6)
    assert plant.regulator_pressures_pa[0] == pytest.approx(reg.slew_rate_pa_s * 3 * dt)


def test_the_target_is_the_trial_plants_settled_shape_when_the_plant_is_scaled(short_rig):
    """plant_target(..., "elastica") on a rig whose [plant] scales are not 1 is the shape the
    trial's plant (make_plant on the same rig, no seed perturbation) settles at: the scales
    applied once. Applied twice (force x 0.5625, E x 0.49) the 10 kPa target was 0.39 rad
    (markers' norm, 30 elements) from it."""
    from core.experiments import perturb_rig, plant_target
    from core.kinematics import theta_at

    scaled = short_rig.replace(plant=dataclasses.replace(
        short_rig.plant, muscle_force_scale=0.75, youngs_modulus_scale=0.7))
    target = plant_target(scaled, (10e3, 0.0), "elastica")
    # The trial's plant, with more drag only to settle sooner (the equilibrium is the same).
    trial_rig = perturb_rig(scaled, 0, 0.0)
    damped = trial_rig.replace(plant=dataclasses.replace(
        trial_rig.plant, air_damping_n_s_m2=trial_rig.plant.air_damping_n_s_m2 * 3.0))
    plant = make_plant("elastica", damped)
    plant.settle((10e3, 0.0), duration_s=4.0, dt=1 / 30)
    gap = np.linalg.norm(theta_at(plant.grid, plant.theta) - target.theta_markers_rad)
    assert gap < 0.02


def test_the_clamp_holds_the_tangent_at_the_clamp_not_over_the_first_element(short_rig):
    """With shear and stretch stiff (the default: the paper's Kirchhoff rod) the Cosserat rod's
    settled tip is the exact statics' (400 segments, the continuum limit) to within a fraction
    of a millimetre at 10 elements. Clamped at its proximal end instead, PyElastica holds the
    whole first element rigid and the tip misses by ~ds (24 mm here; 8 mm at 30 elements):
    that first-order error, not the model, was most of the 0.12 rad gap at 20 kPa."""
    from core.plant_elastica import ElasticaPlant
    from core.statics import StaticsSolver

    rig = short_rig.replace(plant=dataclasses.replace(
        short_rig.plant, air_damping_n_s_m2=short_rig.plant.air_damping_n_s_m2 * 3.0))
    exact = StaticsSolver(rig, n_nodes=400).solve((20e3, 0.0)).tip_m
    gaps = {}
    for centred in (True, False):
        plant = ElasticaPlant(rig, centred_clamp=centred)
        plant.settle((20e3, 0.0), duration_s=3.0, dt=1 / 30)
        gaps[centred] = float(np.linalg.norm(plant.points_m[-1] - exact))
    assert gaps[True] < 1.5e-3, gaps
    assert gaps[False] > 10 * gaps[True], gaps
