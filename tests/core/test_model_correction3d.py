"""The model correction in 3D (core/model_correction3d.py, core/controller3d.py): off, the 3D
controller commands what it did before it had one; on a plane it is the planar correction; on
a quasi-static 3D arm whose muscles are weaker than the model's by a known factor its b
converges to the known moment error and the P form's steady offset goes; the wind-up guard
faults when the error exceeds its fraction of the muscles' authority.

The "arm" here is core/rod3d.py's statics with the muscle force scaled (each period the
equilibrium at the commanded pressures, from the last one): seconds, not PyElastica."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.controller import WINDUP_STATUS
from core.controller3d import QPController3D
from core.experiments3d import error_norm3d
from core.model_correction import MomentCorrection, authority_n_m
from core.model_correction3d import MomentCorrection3D, authority_n_m_3d
from core.models import RodModel
from core.plant import perturbed_rig
from core.rod3d import (
    Rod3DModel,
    Rod3DParams,
    Statics3D,
    frames_at,
    left_jacobian_inverse,
    planar_rotations,
    ring_rig,
    so3_exp,
)

N_NODES = 10
BACKBONE = Rod3DParams(torsion_factor=200.0)  # issue 38's torsion100: every target stable
TARGET_PA = (4e3, 0.0, 0.0)


@pytest.fixture(scope="module")
def ring(rig):
    return ring_rig(rig, 3, 0.3)


def _config(ring_rig_, **changes):
    return dataclasses.replace(ring_rig_.controller, gain_lower_bound=3e4, **changes)


def _controller(ring, **changes):
    rig3, layout = ring
    return QPController3D(rig3, layout, _config(rig3, **changes), n_nodes=N_NODES,
                          rod3d=BACKBONE)


def _statics(rig3, layout, force_scale=1.0):
    arm = rig3.replace(plant=dataclasses.replace(rig3.plant, muscle_force_scale=force_scale))
    return Statics3D(perturbed_rig(arm), layout, n_nodes=N_NODES, rod3d=BACKBONE)


def _states(ring):
    """Four noisy shapes near a 1/2 kPa bend and one near the 4 kPa target, and the target."""
    rig3, layout = ring
    st = _statics(rig3, layout)
    target = st.solve(TARGET_PA).rotations
    start = st.solve((1e3, 2e3, 0.0)).rotations
    rng = np.random.default_rng(3)
    states = [start @ so3_exp(rng.normal(0.0, 0.02, (N_NODES, 3))) for _ in range(4)]
    states.append(target @ so3_exp(rng.normal(0.0, 0.01, (N_NODES, 3))))
    return target, states


# What QPController3D commanded at these states before the correction existed (commit
# 1bcb66d's core/controller3d.py, which dropped config.model_correction), to the printed digits.
_BEFORE_PA = [[3834.0818408649648, 2046.6253748026368, 1029.2469086164824],
              [3642.473362838504, 1932.0971369308868, 951.118291404052],
              [3041.7848151040344, 1308.5412455150124, 559.8153562611377],
              [3267.180560470629, 1720.060400717285, 775.5049139467255],
              [3895.751421080448, 0.00013271769081504563, 0.00013227102388378936]]


def test_off_the_commands_are_the_ones_before_the_correction(ring):
    target, states = _states(ring)
    off = _controller(ring, model_correction=False)
    assert off.correction is None
    got = [off.solve(s, target).pressures_pa for s in states]
    np.testing.assert_allclose(got, _BEFORE_PA, rtol=1e-9, atol=1e-6)


def test_on_but_never_still_it_commands_exactly_what_off_commands(ring):
    """The correction changes nothing but b: while it has not updated (the arm never still),
    the commands are the paper's programme's, bit for bit, period after period."""
    target, states = _states(ring)
    off = _controller(ring, model_correction=False)
    on = _controller(ring, model_correction=True, correction_still_rad=1e-12)
    for s in states * 4:
        a, b = off.solve(s, target), on.solve(s, target)
        np.testing.assert_array_equal(a.pressures_pa, b.pressures_pa)
        np.testing.assert_array_equal(a.gain, b.gain)
    assert on.correction.updates == 0


def test_on_a_plane_it_is_the_planar_correction(rig, statics):
    """The planar rig (the pair's layout) fed planar shapes: the same updates (the stillness
    test on phi is the planar one on theta), b's component 1 minus the planar b (3D-M1's sign)
    and the others zero, and the wind-up authority the planar one."""
    m2, m3 = RodModel(rig), Rod3DModel(rig)
    c2 = MomentCorrection(m2, time_constant_periods=4.5, smoothing_periods=5.0,
                          still_rad=0.02, lag_periods=4.5, window_periods=10)
    c3 = MomentCorrection3D(m3, time_constant_periods=4.5, smoothing_periods=5.0,
                            still_rad=0.02, lag_periods=4.5, window_periods=10)
    held = statics.solve((10e3, 2e3)).theta
    rng = np.random.default_rng(0)
    moved = []
    for k in range(60):
        # Settling onto the shape, then held with noise: some periods still, some not.
        theta = held + 0.3 * np.exp(-k / 6.0) + rng.normal(0.0, 0.01, held.shape)
        p = np.array([10e3, 2e3]) + rng.normal(0.0, 200.0, 2)
        a, b = c2.update(theta, p), c3.update(planar_rotations(theta), p)
        assert a == b
        moved.append(a)
    assert any(moved) and not all(moved)
    np.testing.assert_allclose(c3.bias_n_m[:, 0], -c2.bias_n_m, rtol=0, atol=1e-12)
    np.testing.assert_allclose(c3.bias_n_m[:, 1:], 0.0, atol=1e-12)
    p_max = np.array(rig.max_pressures_pa) - np.array([mu.dead_zone_pa for mu in rig.muscles])
    auth = authority_n_m_3d(m3, p_max)
    assert auth[0] == pytest.approx(authority_n_m(m2, p_max), rel=1e-12)
    assert auth[2] == 0.0


def _run(ring, force_scale, periods=150, **changes):
    """The closed loop on the quasi-static arm from the straight rod to the 4 kPa bend on
    muscle 1: (controller, final ||e|| over the markers, last result, arm shape, pressures)."""
    rig3, layout = ring
    ctrl = _controller(ring, **changes)
    target = _statics(rig3, layout).solve(TARGET_PA)
    arm = _statics(rig3, layout, force_scale)
    grid, clamp = ctrl.model.grid, ctrl.model.clamp_rotation
    target_markers = frames_at(grid, target.rotations, clamp)
    rot, p = arm.straight(), np.zeros(rig3.n_muscles)
    for _ in range(periods):
        res = ctrl.solve(rot, target.rotations)
        if not res.solved:
            break
        rot = arm.solve(res.pressures_pa, rot, p).rotations
        p = np.array(res.pressures_pa)
    err = error_norm3d(frames_at(grid, rot, clamp), target_markers)
    return ctrl, err, res, rot, p


def test_the_correction_learns_the_weak_muscles_error_and_the_offset_goes(ring):
    """Muscles 15 % weaker than the model (seeds 5 and 7 drew 11-13 %): without the correction
    the P form settles 0.48 from the target (above the stopping error); with it, b's bends
    converge to the known error, the model's muscle moment times (0.85 - 1) carried into the
    segment's frame, and the error goes below the stopping error."""
    stop = _config(ring[0]).stop_error
    _, err_off, res_off, _, _ = _run(ring, 0.85, model_correction=False)
    assert res_off.solved and err_off > 2.0 * stop
    ctrl, err_on, res_on, rot, p = _run(ring, 0.85, model_correction=True)
    assert res_on.solved and err_on < 0.1 * stop
    m = ctrl.model
    kappa = m.curvature(rot)
    jl = left_jacobian_inverse(kappa * m.grid.joint_lengths[:, None])
    moment = m.actuator_matrix(kappa) @ m.muscles.effective_pressures(p)
    known = (0.85 - 1.0) * np.einsum("iab,ib->ia", jl, moment)
    b = ctrl.correction.bias_n_m
    scale = np.max(np.abs(known[:, :2]))
    assert scale > 1e-3  # a moment error of the size of the offset's (N m)
    np.testing.assert_allclose(b[:, :2], known[:, :2], rtol=0, atol=0.02 * scale)
    assert np.all(b[:, 2] == 0.0)  # twist: estimated, not applied


def test_the_wind_up_guard_faults_past_its_fraction_of_the_authority(ring):
    """The same 15 % error peaks at 0.0054 N m, 1.5 % of the bends' authority (0.37 N m, as
    the planar arm's): it passes the rig's 0.25 (previous test) and faults at 0.01, with the
    safe pressures and the rule's status, before the arm is driven on that model."""
    ctrl, _, res, _, _ = _run(ring, 0.85, model_correction=True, correction_windup_ratio=0.01)
    assert not res.solved and res.status.startswith(WINDUP_STATUS)
    np.testing.assert_array_equal(res.pressures_pa, ctrl.safe_pressures())
    peak, limit = ctrl.correction.peak_n_m(), ctrl.correction_limit_n_m
    assert peak[0] > limit[0] or peak[1] > limit[1]
    assert np.all((0.3e-2 < limit[:2]) & (limit[:2] < 0.4e-2))  # 0.01 x about 0.37 N m
