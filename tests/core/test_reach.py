"""core.reach: the nearest static shape to a marker-angle target, the second opinion behind
the server's "target unreachable" warning (app.server.services.service.target_reach)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.controller import QPController
from core.loop import error_norm, target_from_markers
from core.params import load_rig
from core.reach import nearest_static_shape
from core.statics import StaticsSolver

RIGS = Path(__file__).resolve().parents[2] / "rigs"


@pytest.fixture(scope="module")
def arm4():
    rig = load_rig(RIGS / "sim_2section.toml")
    return rig, StaticsSolver(rig)


@pytest.mark.parametrize("kpa", [(0, 15, 15, 0), (20, 0, 0, 20), (5, 0, 0, 25)])
def test_an_s_given_as_marker_angles_is_found_at_the_pressures_that_made_it(arm4, kpa):
    """The QP's residual cannot tell these S shapes from unreachable ones (35..88 as marker
    angles, against 36..212 for hand-made unreachable targets); the search from the QP's
    answer finds the pressures that made the shape."""
    rig, statics = arm4
    theta = statics.solve(np.array(kpa) * 1e3).theta_markers_rad
    target = target_from_markers(statics.model.grid, theta)
    qp = QPController(rig, rig.controller).solve(target.theta_grid_rad, target.theta_grid_rad)
    assert qp.realizability_residual > 10  # the slack law's view: far from holdable
    near = nearest_static_shape(statics, theta, [qp.pressures_pa])
    assert near.error_rad < 0.01
    np.testing.assert_allclose(np.array(near.pressures_pa) / 1e3, kpa, atol=0.5)
    # The shape reported is the statics' own at the pressures reported.
    np.testing.assert_allclose(near.theta_markers_rad,
                               statics.solve(near.pressures_pa).theta_markers_rad, atol=1e-9)
    assert near.error_rad == pytest.approx(error_norm(near.theta_markers_rad, target), abs=1e-9)


def test_an_s_on_the_two_muscle_arm_stays_out_of_reach():
    """No two-muscle shape bends two ways (docs/results.md §7: the best is 1.76 rad off on a
    1 kPa grid); the search must not find one, and stays within the pressure limits."""
    rig = load_rig(RIGS / "sim.toml")
    statics = StaticsSolver(rig)
    m = rig.grid.marker_s_m
    s_shape = 1.2 * np.sin(2 * np.pi * np.asarray(m) / m[-1])
    near = nearest_static_shape(statics, s_shape)
    assert near.error_rad > 1.0
    assert all(0 <= p <= pmax for p, pmax in zip(near.pressures_pa, rig.max_pressures_pa,
                                                 strict=True))


def test_a_two_muscle_shape_is_found_without_a_start():
    """With no start given (the QP unsolved), the single-muscle starts find a one-sided bend;
    the pair is not unique in general (equal antagonists hang straight like zero), this one
    is: one muscle at 12 kPa."""
    rig = load_rig(RIGS / "sim.toml")
    statics = StaticsSolver(rig)
    bent = statics.solve((0.0, 12e3)).theta_markers_rad
    near = nearest_static_shape(statics, bent)
    assert near.error_rad < 1e-3
    np.testing.assert_allclose(np.array(near.pressures_pa) / 1e3, [0, 12], atol=0.2)
