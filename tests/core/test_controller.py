"""The realizability QP: bounds, optimality against the exact reduced oracle (KKT), the
at-target case, adversarial inputs, and a short closed loop on the digital twin."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.controller import QPController, problem_cost, reduced_oracle
from core.estimation import StateEstimate, truth_estimate
from core.loop import VelocityEstimator, control_step, target_from_pressures
from core.params import RigError
from core.plant import Plant


@pytest.fixture(scope="module")
def controller(rig):
    # The paper's programme (the oracle's): the model correction, on by default since issue
    # 34, keeps state across solves (its estimate, the shape low-pass) and has tests of its own.
    return QPController(rig, dataclasses.replace(rig.controller, model_correction=False))


def _random_states(statics, rng, count):
    shapes = [statics.solve((p1, p2)).theta for p1 in (0, 5e3, 15e3, 30e3)
              for p2 in (0, 5e3, 30e3)]
    for _ in range(count):
        a, b = shapes[rng.integers(len(shapes))], shapes[rng.integers(len(shapes))]
        lam = rng.uniform()
        yield a * lam + b * (1 - lam) + rng.normal(0, 0.02, a.shape), b


def test_solution_is_within_bounds_and_matches_the_oracle(controller, statics):
    rng = np.random.default_rng(3)
    cfg = controller.config
    for theta, target in _random_states(statics, rng, 60):
        res = controller.solve(theta, target)
        assert res.solved, res.status
        # The commands are clamped to [0, P_max] on the way out, so a range check here could
        # not fail; the bounds are the oracle's (bounded least squares), matched below.
        assert np.all(res.gain >= cfg.gain_lower_bound * (1 - 1e-9))
        assert np.all(res.gain <= cfg.gain_lower_bound * cfg.gain_upper_ratio * (1 + 1e-9))
        prob = controller.problem(theta, target)
        p_opt, k_opt = reduced_oracle(prob)
        np.testing.assert_allclose(res.pressures_pa, p_opt * prob.p_max_pa, atol=10.0)
        # No feasible point does better (first-order optimality, checked by cost).
        got = problem_cost(prob, res.pressures_pa / prob.p_max_pa, res.gain / prob.scale)
        assert got <= problem_cost(prob, p_opt, k_opt) * (1 + 1e-4) + 1e-9


def test_kkt_projected_gradient_vanishes(controller, statics):
    rng = np.random.default_rng(5)
    for theta, target in _random_states(statics, rng, 20):
        res = controller.solve(theta, target)
        prob = controller.problem(theta, target)
        x = np.concatenate([res.pressures_pa / prob.p_max_pa, res.gain / prob.scale])
        r = prob.c + prob.bs @ x[:2] + prob.e * x[2:]
        grad = np.concatenate([
            2 * prob.bs.T @ (prob.w * r) + 2 * prob.mu * x[:2],
            2 * prob.w * (prob.e * r + prob.lam * (x[2:] - 1)),
        ])
        lo = np.concatenate([[0, 0], np.ones(prob.e.size)])
        hi = np.concatenate([[1, 1], np.full(prob.e.size, prob.kappa_max)])
        projected = np.clip(x - grad, lo, hi) - x
        assert np.max(np.abs(projected)) < 1e-4


def test_at_the_target_the_residual_vanishes_and_pressures_equal_the_statics(rig, statics):
    for p in ((5e3, 0.0), (10e3, 0.0), (0.0, 20e3)):
        target = statics.solve(p).theta
        res = QPController(rig).solve(target, target)
        assert res.solved
        assert res.realizability_residual < 0.05  # of the l* of a 1 mrad error at k_bar
        np.testing.assert_allclose(res.pressures_pa, p, atol=150.0)


@pytest.mark.parametrize("poison", [np.nan, np.inf, -np.inf, 1e300])
def test_adversarial_states_never_command_outside_limits(controller, statics, poison):
    """A poisoned angle (non-finite, or 1e300: finite but a problem OSQP cannot take) is a
    failed solve with the safe pressures, not a command. (The commands are clamped on the way
    out, so a range check could not fail: the test is on what is commanded.)"""
    target = statics.solve((10e3, 0.0)).theta
    theta = target.copy()
    theta[7] = poison
    res = controller.solve(theta, target)
    assert not res.solved, res.status
    np.testing.assert_array_equal(res.pressures_pa, controller.safe_pressures())


def test_command_pressures_clamp_whatever_comes_in(controller):
    """The last line of defence the two tests above rely on: NaN, negative and above-maximum
    effective pressures come out in [0, P_max]."""
    out = controller.command_pressures(np.array([np.nan, -5e3]))
    np.testing.assert_array_equal(out, [0.0, 0.0])
    out = controller.command_pressures(np.array([1e9, 5e3]))
    assert out[0] == controller.p_max_command_pa[0] and 5e3 <= out[1] < 30e3


def test_huge_errors_are_solved_and_mirror_on_the_symmetric_arm(controller):
    """Angles far from the target on both sides: solved, and the two-muscle arm's symmetry
    holds (swapping state and target swaps the muscles), which a clamp cannot fake."""
    n = controller.n
    a = controller.solve(np.full(n, 3.0), np.full(n, -3.0))
    b = controller.solve(np.full(n, -3.0), np.full(n, 3.0))
    assert a.solved and b.solved
    np.testing.assert_allclose(a.pressures_pa[::-1], b.pressures_pa, atol=5.0)
    assert a.pressures_pa.max() > 1e3  # it does press


def test_wrong_shape_is_a_failed_solve_not_an_exception(controller):
    res = controller.solve(np.zeros(3), np.zeros(3))
    assert not res.solved and "shape" in res.status


def test_pd_form_needs_velocity_and_solves_with_it(rig, statics):
    cfg = dataclasses.replace(rig.controller, mode="pd")
    ctrl = QPController(rig, cfg)
    target = statics.solve((10e3, 0.0)).theta
    theta = statics.solve((3e3, 0.0)).theta
    assert not ctrl.solve(theta, target).solved
    res = ctrl.solve(theta, target, omega=np.full(theta.size, 0.1))
    assert res.solved and np.all(res.gain >= cfg.gain_lower_bound * (1 - 1e-9))


def test_invalid_estimate_is_a_fault_with_safe_pressure(controller, statics):
    target = target_from_pressures(statics, (10e3, 0.0))
    out = control_step(controller, StateEstimate.invalid("too few markers: 7 of 10", 7, 0.0),
                       target)
    assert out.fault == "too few markers: 7 of 10"
    np.testing.assert_array_equal(out.command_pa, controller.safe_pressures())


@pytest.mark.parametrize("mode", ["p", "pd"])
def test_closed_loop_converges_on_the_digital_twin(rig, statics, mode):
    # k_bar bounds the tuned gain: on e_theta in the P form, on e_w (damping) in the PD form,
    # where 1e5 over-damps this arm (docs/results.md); 1e4 is the PD form's working value. On
    # the plant stepped without numerical damping (BDF2), the PD form's fixed k_theta = 1e5
    # whips the arm; 3e4 converges (docs/model.md, "Plant").
    # The PD form keeps lambda = 1e-2: below ~1e-3 its free damping gains leave this 10 kPa
    # trial above 0.15 at 8 s (issue 21 chose the P form's default on the Cosserat plant).
    cfg = dataclasses.replace(rig.controller, mode=mode,
                              gain_lower_bound=1e5 if mode == "p" else 1e4,
                              k_theta=1e5 if mode == "p" else 3e4,
                              regularization=rig.controller.regularization if mode == "p"
                              else 1e-2)
    ctrl, plant = QPController(rig, cfg), Plant(rig)
    target = target_from_pressures(statics, (10e3, 0.0))
    rng, vel, dt = np.random.default_rng(0), VelocityEstimator(), 1 / 30
    errors = []
    for k in range(240):
        est = truth_estimate(plant.grid, plant.theta, k * dt, rng, 0.005)
        out = control_step(ctrl, est, target, vel.update(est.theta_grid_rad, k * dt))
        assert out.fault is None
        plant.step(dt, out.command_pa)
        errors.append(out.error_norm)
    assert errors[0] > 1.0
    assert max(errors[-60:]) < rig.controller.stop_error


def test_model_correction_removes_the_offset_of_a_weak_muscle(rig):
    """Beyond the paper: with the muscles 25 % weaker than the model, the paper's P form stops
    short (offset = model error / k_bar); the moment correction, estimated while the arm holds,
    takes the offset out. Chain plant, exact sensing, 10 kPa, 8 s."""
    from core.experiments import TrialSpec, plant_target, run_trial

    weak = rig.replace(plant=dataclasses.replace(rig.plant, muscle_force_scale=0.75))
    target = plant_target(weak, (10e3, 0.0))  # the shape the weak arm makes at 10 kPa
    spec = TrialSpec(duration_s=8.0, noise_rad=0.0, perturbation=0.0)
    paper = run_trial(weak, target, spec,
                      dataclasses.replace(rig.controller, model_correction=False))
    # The correction was tuned at lambda = 1e-2; at the paper-like default (1e-4) the
    # corrected l is ~0 at the held shape, the clamp term then anchors the pressure where it
    # is and this trial stops at 8 kPa (issue 21; docs/results.md, section 5).
    corrected = run_trial(weak, target, spec,
                          dataclasses.replace(rig.controller, model_correction=True,
                                              regularization=1e-2))
    assert paper.final_error > 0.15  # the offset the issue describes
    assert corrected.converged and corrected.final_error < 0.05
    # No sustained oscillation: over the last 2 s the error only falls.
    assert np.max(corrected.error[-60:]) <= corrected.error[-60] + 1e-3 < 0.08


def test_model_correction_is_on_by_default_and_validated(rig):
    assert rig.controller.model_correction is True
    assert QPController(rig).correction is not None
    off = dataclasses.replace(rig.controller, model_correction=False)
    assert QPController(rig, off).correction is None
    with pytest.raises(RigError):
        dataclasses.replace(rig.controller, model_correction="yes")


def test_model_correction_with_noise_and_a_wrong_model_holds_30_kpa(rig):
    """The goal's hardest corner on the chain: muscles 25 % weak, E 30 % low, 0.01 rad marker
    noise, 30 kPa target (the weak arm's shape), no calibration. The paper's form stops short;
    the corrected one converges and stays below 0.15 with no sustained oscillation."""
    from core.experiments import TrialSpec, plant_target, run_trial

    arm = rig.replace(plant=dataclasses.replace(rig.plant, muscle_force_scale=0.75,
                                                youngs_modulus_scale=0.7))
    target = plant_target(arm, (30e3, 0.0))
    spec = TrialSpec(duration_s=10.0, perturbation=0.0, seed=0)
    paper = run_trial(arm, target, spec,
                      dataclasses.replace(rig.controller, model_correction=False))
    corrected = run_trial(arm, target, spec,
                          dataclasses.replace(rig.controller, model_correction=True))
    assert not paper.converged
    assert corrected.converged and np.max(corrected.error[-90:]) < 0.1
