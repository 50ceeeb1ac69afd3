"""The 3D QP (core/controller3d.py): on the planar rig with a planar target it commands what
core/controller.py commands; on rings of muscles it holds a reachable target, matches the exact
oracle, and turns with the layout."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.controller import QPController
from core.controller3d import QPController3D, attitude_error, reduced_oracle3d
from core.params import ControllerParams
from core.rod3d import Statics3D, planar_rotations, ring_rig, rot_z


def _paper(rig, **changes):
    """The paper's programme (no model correction, no shape low-pass), which both
    controllers run, whatever the rig's defaults say."""
    return dataclasses.replace(rig.controller, model_correction=False,
                               model_shape_lowpass_s=0.0, **changes)


def _planar_states(statics, seed=0, count=6):
    rng = np.random.default_rng(seed)
    target = statics.solve((10e3, 0.0)).theta
    start = statics.solve((2e3, 6e3)).theta
    states = [start + rng.normal(scale=0.05, size=start.shape) for _ in range(count)]
    states.append(target + rng.normal(scale=0.01, size=target.shape))  # near the target
    return target, states


def test_attitude_error_on_a_plane_is_minus_the_planar_e_theta():
    theta = np.array([0.0, 0.4, -1.0, 2.5])
    target = np.array([0.1, -0.3, 2.0, -2.5])
    e = attitude_error(planar_rotations(theta), planar_rotations(target))
    np.testing.assert_allclose(e[:, 0], -np.sin(theta - target), rtol=0, atol=1e-15)
    assert np.all(e[:, 1:] == 0.0)


def test_on_the_planar_rig_the_p_form_commands_what_the_planar_qp_commands(rig, statics):
    """Fresh controllers, the same sequence of periods (so the warm starts match too)."""
    target, states = _planar_states(statics)
    flat, solid = QPController(rig, _paper(rig)), QPController3D(rig, config=_paper(rig))
    for theta in states:
        a = flat.solve(theta, target)
        b = solid.solve(planar_rotations(theta), planar_rotations(target))
        assert a.solved and b.solved
        np.testing.assert_allclose(b.pressures_pa, a.pressures_pa, rtol=0, atol=1e-6)
        np.testing.assert_allclose(b.gain, a.gain, rtol=1e-9)
        assert b.realizability_residual == pytest.approx(a.realizability_residual, rel=1e-9)
    assert np.max(a.pressures_pa) > 1e3  # not a trivial zero command


def test_on_the_planar_rig_the_pd_form_commands_what_the_planar_qp_commands(rig, statics):
    cfg = _paper(rig, mode="pd", gain_lower_bound=1e4, regularization=1e-2)
    target, states = _planar_states(statics, seed=1)
    flat, solid = QPController(rig, cfg), QPController3D(rig, config=cfg)
    rng = np.random.default_rng(2)
    for theta in states:
        omega = rng.normal(scale=0.5, size=theta.shape)
        omega_t = rng.normal(scale=0.2, size=theta.shape)
        a = flat.solve(theta, target, omega, omega_target=omega_t)
        # A planar body angular velocity: R = R_x(-theta), so w = -theta_dot e_1.
        w3 = np.zeros((theta.size, 3))
        w3[:, 0] = -omega
        wt3 = np.zeros((theta.size, 3))
        wt3[:, 0] = -omega_t
        b = solid.solve(planar_rotations(theta), planar_rotations(target), w3,
                        omega_target=wt3)
        assert a.solved and b.solved
        np.testing.assert_allclose(b.pressures_pa, a.pressures_pa, rtol=0, atol=1e-6)
        np.testing.assert_allclose(b.gain, a.gain, rtol=1e-9)


@pytest.mark.parametrize("n_muscles, pressures_kpa", [(3, (5, 5, 0)), (3, (6, 2, 0)),
                                                       (4, (5, 5, 0, 0)), (4, (0, 8, 0, 3))])
def test_at_a_3d_target_the_residual_vanishes_and_pressures_equal_the_statics(
        rig, n_muscles, pressures_kpa):
    ring, layout = ring_rig(rig, n_muscles, 0.3)
    p = np.array(pressures_kpa, float) * 1e3
    # The arm's law (the plants'), as the planar test's target; where no muscle is
    # contracted past eps_max the controller's slack law has the same equilibrium.
    shape = Statics3D(ring, layout).solve(p)
    assert np.max(Statics3D(ring, layout).model.contraction(shape.curvature)) \
        <= ring.muscles[0].max_contraction
    target = shape.rotations
    res = QPController3D(ring, layout).solve(target, target)
    assert res.solved, res.status
    assert res.realizability_residual < 0.05
    np.testing.assert_allclose(res.pressures_pa, p, atol=150.0)


def test_osqp_matches_the_exact_oracle_on_a_3d_state(rig):
    ring, layout = ring_rig(rig, 3, 0.3)
    statics = Statics3D(ring, layout, slack_muscles=True)
    target = statics.solve([15e3, 5e3, 0.0]).rotations
    now = statics.solve([3e3, 0.0, 8e3]).rotations
    ctrl = QPController3D(ring, layout)
    res = ctrl.solve(now, target)
    assert res.solved
    p, _ = reduced_oracle3d(ctrl.problem(now, target))
    np.testing.assert_allclose(res.pressures_pa, p * ctrl.p_max_eff_pa, atol=2.0)
    assert res.pressures_pa[0] > 1e3


def test_the_commands_turn_with_the_layout(rig):
    """Turning the muscles, the shape and the target by psi about the vertical leaves the
    problem the same: the same pressures."""
    ring, layout = ring_rig(rig, 4, 0.3)
    statics = Statics3D(ring, layout, slack_muscles=True)
    target = statics.solve([0.0, 10e3, 4e3, 0.0]).rotations
    now = statics.solve([5e3, 0.0, 0.0, 2e3]).rotations
    a = QPController3D(ring, layout).solve(now, target)
    psi = 1.1
    rz = rot_z(psi)
    turn = lambda r: rz @ r @ rz.T  # noqa: E731
    b = QPController3D(ring, layout.rotated(psi)).solve(turn(now), turn(target))
    assert a.solved and b.solved
    np.testing.assert_allclose(b.pressures_pa, a.pressures_pa, atol=1e-3)


def test_bad_states_are_failed_solves_with_the_safe_pressure(rig):
    ctrl = QPController3D(rig)
    good = planar_rotations(np.zeros(rig.grid.n_nodes))
    bad = good.copy()
    bad[4, 0, 0] = np.nan
    for args in ((bad, good), (good[:-1], good)):
        res = ctrl.solve(*args)
        assert not res.solved
        np.testing.assert_array_equal(res.pressures_pa, ctrl.safe_pressures())
    pd = QPController3D(rig, config=ControllerParams(mode="pd"))
    res = pd.solve(good, good)
    assert not res.solved and "angular-velocity" in res.status


def test_what_is_beyond_the_paper_is_dropped_and_said(rig):
    """The model correction is carried to 3D (config.model_correction); the shape low-pass,
    asked for directly or as the correction's own, is not, and is said."""
    asked = dataclasses.replace(rig.controller, model_correction=True)
    ctrl = QPController3D(rig, config=asked)
    assert ctrl.config.model_correction and ctrl.correction is not None
    assert ctrl.dropped == ("correction_shape_lowpass_s",)
    lowpass = dataclasses.replace(asked, model_shape_lowpass_s=0.05)
    assert QPController3D(rig, config=lowpass).dropped == ("model_shape_lowpass_s",)
    assert QPController3D(rig, config=_paper(rig)).dropped == ()
    assert QPController3D(rig, config=_paper(rig)).correction is None
