"""The digital twin: its equilibria are the statics', its regulators lag and slew."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.plant import Plant, RegulatorState


def test_settled_plant_matches_statics_on_the_5x5_grid(rig, statics):
    """From rest, 12 s at the loop's 1/30 s period, every pair on the 5 x 5 grid over
    [0, 30] kPa^2 settles with its tip within 1e-6 m of the statics (docs/model.md, "Plant")."""
    worst = 0.0
    for p1 in np.linspace(0.0, 30e3, 5):
        for p2 in np.linspace(0.0, 30e3, 5):
            plant = Plant(rig)
            plant.settle((p1, p2), duration_s=12.0, dt=1 / 30)
            gap = np.linalg.norm(plant.points_m[-1] - statics.solve((p1, p2)).tip_m)
            worst = max(worst, gap)
            assert np.max(np.abs(plant.omega)) < 1e-4, (p1, p2)
    assert worst < 1e-6


def _settling_time(rig, dt: float, pressures, duration_s: float = 8.0) -> float:
    """When the tip last was more than 1 mm from where it ends (the issue's measure)."""
    plant = Plant(rig)
    tips, times = [], []
    for _ in range(int(round(duration_s / dt))):
        plant.step(dt, pressures)
        tips.append(plant.points_m[-1].copy())
        times.append(plant.time_s)
    gap = np.linalg.norm(np.array(tips) - tips[-1], axis=1)
    outside = np.flatnonzero(gap > 1e-3)
    return times[outside[-1] + 1] if outside.size else 0.0


@pytest.mark.parametrize("pressure", [10e3, 30e3])
def test_step_response_at_the_loop_period_matches_its_fine_step_limit(rig, pressure):
    """Time stepping is not physics: at 1/30 s the settling after a 0 -> P step is within 10 %
    of the same plant at 2 ms (backward Euler at 1/30 s settled in half the time)."""
    coarse = _settling_time(rig, 1 / 30, (pressure, 0.0))
    fine = _settling_time(rig, 1 / 500, (pressure, 0.0))
    assert fine > 1.0  # the swing really takes a second or more to die out
    assert abs(coarse - fine) < 0.1 * fine


def test_error_control_substeps_a_swing_and_not_a_hold(rig):
    plant = Plant(rig)
    counts = []
    for _ in range(90):
        plant.step(1 / 30, (30e3, 0.0))
        counts.append(plant.substeps)
    assert max(counts[:45]) == 2  # the first 1.5 s: a fast swing
    plant.settle((30e3, 0.0), duration_s=10.0, dt=1 / 30)
    assert plant.substeps == 1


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


def _lag_with_slew_by_hand(t: float, target: float, tau: float, slew: float) -> float:
    """From rest: the slew limit binds until the gap is slew * tau, then the lag decays it."""
    t_slew = max(target - slew * tau, 0.0) / slew
    if t < t_slew:
        return slew * t
    return target - min(target, slew * tau) * np.exp(-(t - t_slew) / tau)


@pytest.mark.parametrize("target_pa", [30e3, 10e3])
def test_regulator_at_substeps_matches_the_closed_form_of_lag_with_slew(rig, target_pa):
    """30 kPa from rest: slew-limited for 0.15 s (the gap above slew * tau = 15 kPa), then the
    lag; 10 kPa: lag alone. Stepped in uneven cuts, the pressure at every cut is the closed
    form's (a per-step clip of the lag's change was exact only away from the switch)."""
    reg = RegulatorState(rig)
    tau, slew = rig.regulator.time_constant_s, rig.regulator.slew_rate_pa_s
    t = 0.0
    for h in [1 / 30 / 7] * 21 + [0.011, 0.05, 0.002, 0.1] + [1 / 30 / 3] * 9:
        p = reg.step(h, (target_pa, 0.0))
        t += h
        assert p[0] == pytest.approx(_lag_with_slew_by_hand(t, target_pa, tau, slew), abs=1e-6)
        assert p[1] == 0.0
    # The switch from slew to lag lies inside the run for 30 kPa.
    assert t > 0.15
