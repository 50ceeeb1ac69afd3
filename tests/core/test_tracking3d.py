"""The cone of issue 38 (core/tracking3d.py): the trajectory's tip circles at a constant bend,
its interpolation passes through the precomputed shapes with the right rate, and a short
lock-step tracking run on the 3D PyElastica rod (10 elements) follows it far better than a
controller holding the first target."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

pytest.importorskip("elastica", reason="PyElastica is the optional extra .[elastica]")

from core.controller3d import QPController3D  # noqa: E402
from core.experiments3d import Trial3DSpec  # noqa: E402
from core.plant import perturbed_rig  # noqa: E402
from core.rod3d import (  # noqa: E402
    Rod3DModel,
    Rod3DParams,
    Statics3D,
    ring_rig,
    so3_exp,
    so3_log,
)
from core.tracking3d import (  # noqa: E402
    bend_angle,
    bracket_weights,
    cone_trajectory,
    run_tracking3d,
    tip_azimuth,
)

BACKBONE = Rod3DParams(torsion_factor=200.0)  # torsion100: every shape a stable equilibrium
F_HZ, K = 0.25, 12


@pytest.fixture(scope="module")
def ring10(rig):
    ring, layout = ring_rig(rig, 3, 0.3)
    return ring.replace(grid=dataclasses.replace(ring.grid, n_nodes=10)), layout


@pytest.fixture(scope="module")
def cone(ring10):
    ring, layout = ring10
    # Sub-steps of 15 deg (the default 10): the test's time.
    return cone_trajectory(ring, layout, 4e3, F_HZ, K, rod3d=BACKBONE,
                           max_step_rad=math.radians(15.0))


def test_the_bracket_weights_point_the_linear_moment_at_psi(ring10):
    _, layout = ring10
    phi = np.array(layout.angles_rad)
    n = np.stack([np.cos(phi), np.sin(phi)], axis=-1)  # toward each muscle
    for psi in np.linspace(0.0, 2 * math.pi, 25):
        w = bracket_weights(layout, psi)
        assert np.all(w >= -1e-12) and np.count_nonzero(w > 1e-12) <= 2
        np.testing.assert_allclose(w @ n, [math.cos(psi), math.sin(psi)], atol=1e-12)


def test_the_cone_turns_once_per_cycle_at_a_constant_bend(ring10, cone):
    # The precomputed phases: the tip at its azimuth, the bend the reference's, stable.
    assert all(cone.stable)
    for tip, psi in zip(cone.tips_m, cone.phases_rad, strict=True):
        assert math.remainder(tip_azimuth(tip) - psi, 2 * math.pi) == pytest.approx(0, abs=1e-3)
    np.testing.assert_allclose(cone.bends_rad, cone.reference_bend_rad, rtol=1e-3)
    # Sampled in time, interpolation included: the tip's azimuth turns 2 pi per cycle, always
    # forward, at a bend near the reference's (the model's own centreline and joints).
    model = Rod3DModel(perturbed_rig(ring10[0]), ring10[1], rod3d=BACKBONE)
    ts = np.linspace(0.0, 1.0 / F_HZ, 4 * K + 1)
    shapes = [cone.at(t).rotations for t in ts]
    turn = np.unwrap([tip_azimuth(model.centreline(r)[-1]) for r in shapes])
    assert turn[-1] - turn[0] == pytest.approx(2 * math.pi, abs=1e-6)
    assert np.all(np.diff(turn) > 0)
    # (Between phases 30 deg apart the geodesic blend bends up to 4.3 % less: measured.)
    np.testing.assert_allclose([bend_angle(model, r) for r in shapes], cone.reference_bend_rad,
                               rtol=0.06)
    assert math.degrees(cone.reference_bend_rad) > 45.0  # a real bend, not the straight rod


def test_the_interpolation_passes_through_the_phases_at_the_targets_rate(cone):
    dt_phase = 1.0 / (K * F_HZ)
    for k in (0, 1, 5, K - 1):
        at = cone.at(k * dt_phase)
        np.testing.assert_allclose(at.rotations, cone.rotations[k], atol=1e-12)
        np.testing.assert_allclose(at.markers, cone.markers[k], atol=1e-12)
        np.testing.assert_allclose(at.pressures_pa, cone.pressures_pa[k], atol=1e-9)
    # Periodic, and halfway between two phases halfway along their geodesic.
    np.testing.assert_allclose(cone.at(1.0 / F_HZ + 0.3).rotations, cone.at(0.3).rotations,
                               atol=1e-9)
    mid = cone.at(2.5 * dt_phase).rotations
    d2 = np.linalg.norm(so3_log(np.swapaxes(cone.rotations[2], -1, -2) @ mid), axis=-1)
    d3 = np.linalg.norm(so3_log(np.swapaxes(mid, -1, -2) @ cone.rotations[3]), axis=-1)
    np.testing.assert_allclose(d2, d3, atol=1e-9)
    assert np.max(d2) > 1e-3
    # The body rate: R(t + h) = R(t) exp(h omega) within an interval.
    t, h = 2.3 * dt_phase, 1e-3
    now = cone.at(t)
    np.testing.assert_allclose(cone.at(t + h).rotations,
                               now.rotations @ so3_exp(h * now.omega), atol=1e-9)


def test_a_short_lockstep_run_follows_the_moving_cone(ring10, cone):
    ring, layout = ring10
    spec = Trial3DSpec(duration_s=5.0, seed=0, controller=(("gain_lower_bound", 3e4),))
    moving = run_tracking3d(ring, layout, cone, spec, rod3d=BACKBONE, lead_s=0.15)
    held = run_tracking3d(ring, layout, cone, spec, rod3d=BACKBONE, hold_first=True)
    for out in (moving, held):
        assert np.all(np.isfinite(out["error"])) and np.all(np.isfinite(out["true_error"]))
        assert out["qp_failures"] == 0
    # In 4-5 s (after the first cycle) the target has turned past 360 deg: holding the first
    # shape is off by ~4 rad there, following it by well under half of that (measured at 6 s:
    # 0.75 vs 4.1).
    assert held["rms_error_after_first_cycle"] > 2.0
    assert moving["rms_error_after_first_cycle"] < 0.5 * held["rms_error_after_first_cycle"]
    assert moving["rms_true_error_after_first_cycle"] < 1.5
    with pytest.raises(ValueError, match="lead_s"):
        run_tracking3d(ring, layout, cone, spec, rod3d=BACKBONE, lead_s=-0.1)


def test_the_3d_feedforward_is_off_at_weight_zero_and_pulls_to_its_pressures(ring10):
    ring, layout = ring10
    cfg = dataclasses.replace(ring.controller, gain_lower_bound=3e4, model_correction=False)
    statics = Statics3D(perturbed_rig(ring), layout, rod3d=BACKBONE)
    shape = statics.solve(np.array([4e3, 0.0, 0.0])).rotations
    goal = statics.solve(np.array([2e3, 2e3, 0.0])).rotations
    ff = np.array([1e3, 3e3, 5e3])

    def command(**kw):
        return QPController3D(ring, layout, cfg, rod3d=BACKBONE).solve(shape, goal,
                                                                        **kw).pressures_pa

    plain = command()
    np.testing.assert_array_equal(command(feedforward_pa=ff, feedforward_weight=0.0), plain)
    np.testing.assert_allclose(command(feedforward_pa=ff, feedforward_weight=1e4), ff, atol=5.0)
    one = command(feedforward_pa=ff, feedforward_weight=1.0)
    assert np.linalg.norm(one - ff) < np.linalg.norm(plain - ff)


def test_the_corrected_feedforward_moves_its_pressures_by_what_realises_the_correction(ring10):
    """Beyond the paper (the cone's miss on weak arms): with the model correction's moment b,
    the feedforward's pressures become the corrected model's, p_ff + dp with Bs dp = -dc in
    the L2 fit's weighted least squares (dc = b / (rho J) / k_bar); with b = 0, or without
    the flag, they are the nominal ones."""
    ring, layout = ring10
    cfg = dataclasses.replace(ring.controller, gain_lower_bound=3e4, model_correction=True)
    statics = Statics3D(ring, layout, rod3d=BACKBONE)
    shape = statics.solve(np.array([4e3, 0.0, 0.0])).rotations
    ff = np.array([3e3, 1e3, 0.5e3])
    ctrl = QPController3D(ring, layout, cfg, rod3d=BACKBONE)
    assert ctrl.correction is not None

    def p_ff(corrected):
        return ctrl.problem(shape, shape, feedforward_pa=ff, feedforward_weight=10.0,
                            feedforward_corrected=corrected).p_ff

    np.testing.assert_array_equal(p_ff(True), p_ff(False))  # b = 0 yet
    # A weak arm's moment error: the muscles' bend about body axis 1 is short by a tenth.
    bias = np.zeros((ctrl.n, 3))
    bias[:, 0] = 0.1 * ctrl.model.actuator_matrix(np.zeros((ctrl.n, 3)))[:, 0, :] @ ff
    ctrl.correction.bias_n_m = bias
    plain, moved = p_ff(False), p_ff(True)
    prob = ctrl.problem(shape, shape)
    dc = bias / ctrl.model.rho_j / cfg.gain_lower_bound

    def fit(p):  # the weighted misfit of Bs (p - plain) against -dc
        r = np.einsum("iaj,j->ia", prob.bs, p - plain) + dc
        return float(np.sum(ctrl.w[:, None] * r * r))

    assert not np.allclose(moved, plain)
    assert fit(moved) < 0.5 * fit(plain), (fit(moved), fit(plain))
