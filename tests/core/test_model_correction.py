"""The offset-closing term (issue 34): the model correction, integral action on the moment
balance (core/model_correction.py), and its wind-up fault rule.

On a known plant — the controller's own model with a known moment error delta — the estimate
b converges to delta at its time constant, so the corrected l is zero at the held shape and the
P form's steady offset e = delta / (rho J k) goes away; on the chain with the muscles 25 % weak
the loop ends at the target where the paper's form stops short; on an arm too weak for its
model the correction is refused as a fault, never driven on."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.controller import WINDUP_STATUS, QPController
from core.experiments import TrialSpec, plant_target, run_trial
from core.loop import target_from_pressures
from core.model_correction import MomentCorrection, authority_n_m, still_periods
from core.models import RodModel


def test_on_a_known_model_error_the_estimate_converges_to_it(rig, statics):
    """The arm is the model plus a constant moment error delta: at a held shape the model's
    residual reads delta, and b follows the exact first-order low-pass of it (time constant
    15 periods), with no update while the shape moves."""
    model = RodModel(rig)
    shape = statics.solve((10e3, 0.0))
    delta = 0.01 * np.linspace(1.0, 0.0, model.grid.n)  # N m, largest at the clamp
    # Pressures at which the model's residual at this shape is delta: R is affine in P, so
    # shift P from the equilibrium's along the actuator column (muscle 1 alone here).
    b_col = model.actuator_matrix(model.curvature(shape.theta))[:, 0]
    # R(theta, P) = R(theta, P0) - B (P - P0): choose P with -B dP = delta in least squares.
    dp = -float(b_col @ delta) / float(b_col @ b_col)
    applied = np.array([10e3 + dp, 0.0])
    held = model.residual(shape.theta, applied)
    corr = MomentCorrection(model, time_constant_periods=15.0, lag_periods=1e-9)
    for _ in range(10):  # the stillness window fills first: no update yet
        assert not corr.update(shape.theta, applied)
    assert corr.peak_n_m() == 0.0
    g = 1.0 - np.exp(-1.0 / 15.0)
    for k in range(1, 61):
        assert corr.update(shape.theta, applied)
        np.testing.assert_allclose(corr.bias_n_m, held * (1.0 - (1.0 - g) ** k), atol=1e-12)
    # A moving arm does not update the estimate (its residual would carry inertia).
    before = corr.bias_n_m.copy()
    moved = [corr.update(shape.theta + 0.2 * (k + 1), applied) for k in range(5)]
    assert not any(moved)
    np.testing.assert_array_equal(corr.bias_n_m, before)


def test_the_stillness_test_is_a_time_not_a_count_of_periods(rig, statics):
    """At the 30 Hz it was chosen at, the test is the one it was (5-period smoothing, a
    10-period window); at the paper's 2 Hz a held arm updates the estimate from its second
    period on (counted in periods, the window was 5 s there and Fig. 6 at 2 Hz stopped short:
    docs/results.md "Issue 34")."""
    assert still_periods(30.0) == (pytest.approx(5.0), 10)
    assert still_periods(2.0) == (1.0, 1)
    slow = dataclasses.replace(rig.controller, rate_hz=2.0)
    ctl = QPController(rig, slow)
    shape = statics.solve((10e3, 0.0))
    applied = np.array([11e3, 0.0])  # not its equilibrium's: the model's residual is not 0
    moved = [ctl.correction.update(shape.theta, applied) for _ in range(3)]
    assert moved == [False, True, True]
    assert ctl.correction.peak_n_m() > 0.0
    fast = QPController(rig).correction
    assert [fast.update(shape.theta, applied) for _ in range(11)] == [False] * 10 + [True]
    # The estimate's low-pass: 0.15 s (4.5 periods) at 30 Hz, at least 2 periods at 2 Hz
    # (0.3 of a period averaged no noise there: a Fig. 6 trial wound up).
    assert fast._gain == pytest.approx(1.0 - np.exp(-1.0 / 4.5))
    assert ctl.correction._gain == pytest.approx(1.0 - np.exp(-1.0 / 2.0))


def test_the_correction_is_on_by_default_and_closes_the_offset_of_a_weak_arm(rig):
    """Chain plant, muscles 25 % weaker than the model, 20 kPa (the weak arm's shape), exact
    sensing: the paper's P form (correction off) stops short by the offset the theory
    predicts; the default controller (correction on, issue 34) ends at the target."""
    assert rig.controller.model_correction is True
    assert QPController(rig).correction is not None
    weak = rig.replace(plant=dataclasses.replace(rig.plant, muscle_force_scale=0.75))
    target = plant_target(weak, (20e3, 0.0))
    spec = TrialSpec(duration_s=8.0, noise_rad=0.0, perturbation=0.0)
    paper = run_trial(weak, target, spec,
                      dataclasses.replace(rig.controller, model_correction=False))
    corrected = run_trial(weak, target, spec)
    assert paper.final_error > 0.15
    assert corrected.converged and corrected.final_error < 0.02
    # The steady state is the target's pressure (20 kPa), not the offset's.
    assert abs(corrected.command_pa[-30:, 0].mean() - 20e3) < 0.5e3
    assert not corrected.faults


def test_the_authority_is_one_muscle_at_p_max_uncontracted(rig):
    """0.018 m x pi (0.015 m)^2 x 30 kPa x (a - b = 1): 0.382 N m on the paper's arm."""
    model = RodModel(rig)
    expected = 0.018 * np.pi * 0.015**2 * 30e3 * 1.0
    assert authority_n_m(model, np.array([30e3, 30e3])) == pytest.approx(expected, rel=1e-9)


def test_a_wound_up_correction_is_a_fault_with_the_safe_pressure(rig, statics):
    """An arm with a fifth of the model's muscle force asked for the model's 20 kPa shape: the
    pressure saturates, the correction grows past its limit, and the control step faults
    (named as the correction's, not the solver's) with the safe pressure, every period after."""
    weak = rig.replace(plant=dataclasses.replace(rig.plant, muscle_force_scale=0.2))
    target = target_from_pressures(statics, (20e3, 0.0))
    result = run_trial(weak, target, TrialSpec(duration_s=6.0, noise_rad=0.0,
                                               perturbation=0.0))
    assert result.faults, "the wind-up rule did not fire"
    assert all(f.startswith(WINDUP_STATUS) for f in result.faults)
    # The controller itself: once wound up, each solve is refused with the safe pressure.
    ctrl = QPController(rig)
    ctrl.correction.bias_n_m[:] = 1.01 * ctrl.correction_limit_n_m
    shape = statics.solve((20e3, 0.0)).theta
    out = ctrl.solve(shape, shape)
    assert not out.solved and out.status.startswith(WINDUP_STATUS)
    np.testing.assert_array_equal(out.pressures_pa, ctrl.safe_pressures())
    # The ±25 % force corners stay well inside the limit: the rule is not the loop's normal.
    strong = rig.replace(plant=dataclasses.replace(rig.plant, muscle_force_scale=1.25))
    ok = run_trial(strong, plant_target(strong, (30e3, 0.0)),
                   TrialSpec(duration_s=6.0, noise_rad=0.0, perturbation=0.0))
    assert not ok.faults and ok.converged


def test_the_wind_up_limit_is_validated(rig):
    from core.params import RigError

    for name in ("correction_windup_ratio", "correction_time_constant_s",
                 "correction_still_rad"):
        with pytest.raises(RigError, match=name):
            dataclasses.replace(rig.controller, **{name: 0.0})
    with pytest.raises(RigError, match="clamp_term"):
        dataclasses.replace(rig.controller, clamp_term="no")


def test_a_lock_step_trial_tells_the_controller_its_rate(rig):
    """`softarm experiment --rate-hz 2` ran a controller configured for 30 Hz: its time
    constants, counted in periods of its own rate, were 15x too long. The trial's rate is the
    controller's now, and at 30 Hz nothing changes."""
    from core.experiments import _lock_step

    slow = _lock_step(rig, TrialSpec(rate_hz=2.0, duration_s=1.0), None)
    assert slow[0].config.rate_hz == 2.0 and slow[2] == 0.5
    assert slow[0].correction._still._window == 1
    fast = _lock_step(rig, TrialSpec(duration_s=1.0), None)
    assert fast[0].config == rig.controller
