"""Statics against closed forms, symmetry, monotonicity, and the 5 x 5 pressure grid."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from core.models import RodModel, muscle_force
from core.params import RigParams
from core.statics import StaticsSolver


def test_zero_pressure_hangs_straight_down(statics, rig):
    shape = statics.solve((0.0, 0.0))
    np.testing.assert_allclose(shape.theta, 0.0, atol=1e-12)
    np.testing.assert_allclose(shape.tip_m, [0.0, rig.rod.length_m], atol=1e-12)


def test_pure_end_moment_without_gravity_gives_an_arc(rig):
    """g = 0: the muscle moment is the same at every joint, a pure end moment M; the shape is
    a circular arc of curvature M / EJ, with M evaluated at the arc's own contraction."""
    rod = dataclasses.replace(rig.rod, gravity_m_s2=0.0)
    weightless = rig.replace(rod=rod)
    shape = StaticsSolver(weightless).solve((20.0, 0.0))  # 20 Pa keeps the arc under a turn
    model = RodModel(weightless)
    kappa = model.curvature(shape.theta)
    assert np.ptp(kappa) < 1e-9 * abs(kappa.mean())
    k = float(kappa.mean())
    m1 = rig.muscles[0]
    moment = m1.offset_m * muscle_force(20.0, np.array(m1.offset_m * k), radius_m=m1.radius_m,
                                        a=m1.coefficient_a, b=m1.coefficient_b,
                                        eps_max=m1.max_contraction)
    assert k == pytest.approx(float(moment) / rod.bending_stiffness_n_m2, rel=1e-9)
    # Every joint on the circle of radius 1/k through the clamp, centred at (1/k, 0).
    s = np.arange(shape.points_m.shape[0]) * model.grid.ds
    exact = np.stack([(1 - np.cos(k * s)) / k, np.sin(k * s) / k], -1)
    np.testing.assert_allclose(shape.points_m, exact, atol=2e-4)
    assert 0.5 < k * rig.rod.length_m < math.pi


def test_small_deflection_cantilever_matches_euler_bernoulli(rig):
    """Clamped horizontally and stiffened 1e4 times: tip deflection w L^4 / (8 EJ)."""
    rod = dataclasses.replace(rig.rod, clamp_angle_rad=math.pi / 2,
                              youngs_modulus_pa=rig.rod.youngs_modulus_pa * 1e4)
    stiff = rig.replace(rod=rod)
    shape = StaticsSolver(stiff, n_nodes=60).solve((0.0, 0.0))
    expected = rod.weight_per_length_n_m * rod.length_m**4 / (8 * rod.bending_stiffness_n_m2)
    assert shape.tip_m[1] == pytest.approx(expected, rel=0.02)


def test_mirror_symmetry(statics):
    a = statics.solve((12e3, 0.0))
    b = statics.solve((0.0, 12e3))
    np.testing.assert_allclose(a.theta, -b.theta, atol=1e-9)


def test_bend_grows_with_pressure_and_saturates(statics):
    tips = [statics.solve((p, 0.0)).theta_markers_rad[-1] for p in (1e3, 2e3, 5e3, 10e3, 30e3)]
    assert np.all(np.diff(tips) > 0)
    # The team's independent solver: 1.19, 1.56, 2.13, 2.51, 2.87 rad
    # (docs/architecture.md, model notes).
    np.testing.assert_allclose(tips, [1.19, 1.56, 2.13, 2.51, 2.87], atol=0.02)
    # Contraction saturates: 10 -> 30 kPa moves the tip far less than 0 -> 10 kPa.
    assert tips[-1] - tips[-2] < 0.5 * tips[-2]


def test_equal_pressures_cancel(statics):
    shape = statics.solve((15e3, 15e3))
    np.testing.assert_allclose(shape.theta, 0.0, atol=1e-9)


def test_converges_on_the_5x5_pressure_grid(statics):
    for p1 in np.linspace(0, 30e3, 5):
        for p2 in np.linspace(0, 30e3, 5):
            shape = statics.solve((p1, p2))
            assert shape.residual_n_m < 1e-9
            assert np.all(np.isfinite(shape.theta))


@pytest.mark.parametrize("bad", [(-1.0, 0.0), (0.0, 31e3), (float("nan"), 0.0), (1.0,)])
def test_bad_pressures_are_refused(statics, bad):
    with pytest.raises(ValueError):
        statics.solve(bad)


def test_default_dataclass_rig_solves():
    assert StaticsSolver(RigParams()).solve((5e3, 0.0)).tip_m[0] > 0.1
