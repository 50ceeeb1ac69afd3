"""The digital twin: its equilibria are the statics', its regulators lag and slew."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.plant import Plant, RegulatorState


@pytest.mark.parametrize("pressures", [(10e3, 0.0), (0.0, 30e3), (8e3, 20e3)])
def test_settled_plant_matches_statics_within_1_mm(rig, statics, pressures):
    plant = Plant(rig)
    plant.settle(pressures, duration_s=8.0, dt=1 / 30)
    tip = plant.points_m[-1]
    assert np.linalg.norm(tip - statics.solve(pressures).tip_m) < 1e-3
    assert np.max(np.abs(plant.omega)) < 1e-2


def test_plant_is_deterministic(rig):
    a, b = Plant(rig), Plant(rig)
    for p in (a, b):
        p.settle((15e3, 2e3), duration_s=1.0, dt=1 / 30)
    np.testing.assert_array_equal(a.theta, b.theta)


def test_step_from_rest_stays_finite_and_reaches_the_proper_equilibrium(rig, statics):
    """A sudden 30 kPa command: the slew limit ramps it; the arm swings (the base whips back
    for a moment) but never coils, and it settles on the statics' branch."""
    plant = Plant(rig)
    for _ in range(240):
        plant.step(1 / 30, (30e3, 0.0))
        assert np.all(np.isfinite(plant.theta))
        assert np.max(np.abs(plant.model.curvature(plant.theta))) < 60.0
        assert np.max(np.abs(plant.theta)) < 4.0  # a loop would need a turn past 2 pi
    assert np.linalg.norm(plant.points_m[-1] - statics.solve((30e3, 0.0)).tip_m) < 1e-3


def test_regulator_lag_and_slew(rig):
    reg = RegulatorState(rig)
    p = reg.step(0.01, (30e3, 0.0))
    assert p[0] == pytest.approx(rig.regulator.slew_rate_pa_s * 0.01)  # slew-limited
    for _ in range(300):
        p = reg.step(0.01, (5e3, 0.0))
    assert p[0] == pytest.approx(5e3, rel=1e-6)
    assert reg.step(0.01, (1e9, float("nan")))[0] <= rig.regulator.max_pressure_pa


def test_perturbed_plant_differs_from_the_model(rig, statics):
    soft = rig.replace(plant=dataclasses.replace(rig.plant, youngs_modulus_scale=1.3,
                                                 muscle_force_scale=0.8))
    plant = Plant(soft)
    plant.settle((5e3, 0.0), duration_s=6.0, dt=1 / 30)
    assert np.linalg.norm(plant.points_m[-1] - statics.solve((5e3, 0.0)).tip_m) > 2e-3


def test_bad_dt_is_refused(rig):
    with pytest.raises(ValueError):
        Plant(rig).step(float("nan"), (0.0, 0.0))
