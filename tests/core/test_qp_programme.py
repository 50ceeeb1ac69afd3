"""The QP as the paper states it (issue 21): its command at a held shape against the exact
reduced programme across the gain regularisation lambda, the clamp-point term of the L2
quadrature, and where the loop's fixed point lies when the plant's muscle is 10 % weaker
than the model's."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.controller import QPController, reduced_oracle
from core.plant import perturbed_rig
from core.statics import StaticsSolver

TARGET_PA = 20e3


def _controller(rig, lam: float) -> QPController:
    # The paper's programme: the model correction (on by default since issue 34) is tested in
    # tests/core/test_model_correction.py and below, where it is asked for.
    return QPController(rig, dataclasses.replace(rig.controller, regularization=lam,
                                                 model_correction=False))


def test_the_clamp_joint_has_zero_error_and_a_weight(rig, statics):
    """l and l* are both taken at the joints: at the clamp theta is the clamp's for the shape
    and the target, so e = 0 there and that joint's residual (the model's moment balance at
    the clamp) is one no gain can absorb."""
    ctrl = _controller(rig, rig.controller.regularization)
    theta = statics.solve((12e3, 0.0)).theta
    target = statics.solve((TARGET_PA, 0.0)).theta
    prob = ctrl.problem(theta, target)
    assert prob.e[0] == 0.0 and prob.w[0] > 0.0
    assert np.all(prob.e[1:] != 0.0)
    # Interior joints: the mean of the two segments' angles.
    want = np.sin(0.5 * (theta[:-1] + theta[1:]) - 0.5 * (target[:-1] + target[1:]))
    np.testing.assert_allclose(prob.e[1:], want, rtol=1e-12)


@pytest.mark.parametrize("lam", [1e-6, 1e-5, 1e-4, 1e-3, 1e-2])
def test_command_at_a_held_shape_is_the_exact_programmes_across_lambda(rig, statics, lam):
    """The rod held at 10..20 kPa, the target made at 20 kPa: OSQP's pressures are the exact
    reduced programme's (gains eliminated in closed form, clamp term included) within 50 Pa,
    whatever lambda (with k itself as the variable, OSQP missed by kPa at small lambda)."""
    ctrl = _controller(rig, lam)
    target = statics.solve((TARGET_PA, 0.0)).theta
    for held in (10e3, 14e3, 17e3, 20e3):
        theta = statics.solve((held, 0.0)).theta
        res = ctrl.solve(theta, target)
        assert res.solved, (lam, held, res.status)
        prob = ctrl.problem(theta, target)
        p_opt, _ = reduced_oracle(prob)
        np.testing.assert_allclose(res.pressures_pa, ctrl.command_pressures(p_opt * prob.p_max_pa),
                                   atol=50.0, err_msg=f"lambda {lam}, held at {held} Pa")


def _fixed_point(rig, lam: float, force_scale: float) -> tuple[np.ndarray, float]:
    """The loop's fixed point without noise: the pressure P whose plant equilibrium makes the
    QP command P again, by a damped iteration over the plant's statics (its equilibria are
    exactly these: tests/core/test_plant.py). Returns (P, ||e|| on the grid)."""
    plant_rig = rig.replace(plant=dataclasses.replace(rig.plant, muscle_force_scale=force_scale))
    plant = StaticsSolver(perturbed_rig(plant_rig), slack_muscles=False)
    target = plant.solve((TARGET_PA, 0.0)).theta  # the plant's own shape at 20 kPa
    ctrl = _controller(rig, lam)
    p, theta = np.array([TARGET_PA, 0.0]), None
    for _ in range(80):
        theta = plant.solve(tuple(p), theta0=theta).theta
        res = ctrl.solve(theta, target)
        assert res.solved, res.status
        step = 0.5 * (res.pressures_pa - p)
        p = p + step
        if np.max(np.abs(step)) < 1.0:
            break
    else:
        raise AssertionError("no fixed point")
    return p, float(np.linalg.norm(np.sin(theta - target)))


def test_fixed_point_with_a_weaker_muscle_moves_toward_the_target_as_lambda_falls(rig):
    """Plant muscle force x 0.9: the P form stops short (the offset model error / k, docs/
    model.md). lambda = 1e-2 holds the gains at k_bar near the target and stops at 16.6 kPa;
    a smaller one lets them grow and stops closer (measured 17.2 kPa at 1e-4, 18.3 at 1e-6)."""
    p_old, e_old = _fixed_point(rig, 1e-2, 0.9)
    p_new, e_new = _fixed_point(rig, 1e-4, 0.9)
    assert p_new[0] > p_old[0] + 0.5e3 and e_new < e_old
    assert abs(p_new[0] - TARGET_PA) < 3e3
    assert p_new[1] < 100.0


@pytest.mark.xfail(strict=True, reason="issue 21's aim, not reached: the P form's fixed point "
                   "is 1.7-3.4 kPa short with the muscle 10 % weak at every lambda >= 1e-6 "
                   "(docs/model.md, 'The QP')")
def test_fixed_point_with_a_weaker_muscle_within_1_kpa(rig):
    p, _ = _fixed_point(rig, rig.controller.regularization, 0.9)
    assert abs(p[0] - TARGET_PA) < 1e3


@pytest.mark.parametrize("force_scale", [0.9, 1.1])
def test_with_the_model_correction_the_fixed_point_is_within_1_kpa(rig, force_scale):
    """The nearest right thing to the aim above: the P form has no integral action, so its
    fixed point keeps an offset of model error / k_bar (16.8 kPa with the muscle 10 % weak; with
    it 10 % strong it runs to 30 kPa). The model correction (beyond the paper, docs/model.md)
    is that integral action: closed loop on the chain plant, noise-free, 15 s, the loop stops
    within 1 kPa of the 20 kPa that made the target either way (measured 19.89 kPa)."""
    from core.experiments import TrialSpec, plant_target, run_trial

    arm = rig.replace(plant=dataclasses.replace(rig.plant, muscle_force_scale=force_scale))
    target = plant_target(arm, (TARGET_PA, 0.0))
    spec = TrialSpec(duration_s=15.0, noise_rad=0.0, perturbation=0.0)
    paper = run_trial(arm, target, spec,
                      dataclasses.replace(rig.controller, model_correction=False))
    corrected = run_trial(arm, target, spec,
                          dataclasses.replace(rig.controller, model_correction=True))
    assert abs(paper.command_pa[-30:, 0].mean() - TARGET_PA) > 2e3  # the P form's offset
    assert abs(corrected.command_pa[-30:, 0].mean() - TARGET_PA) < 1e3
    assert corrected.command_pa[-30:, 1].mean() < 100.0
