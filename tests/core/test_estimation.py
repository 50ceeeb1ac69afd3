"""Pratt circle fit and the contraction estimate (section IV-A); marker -> grid interpolation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.estimation import (
    StateEstimate,
    contraction_from_points,
    grid_from_markers,
    pratt_circle_fit,
    signed_curvature_from_points,
)
from core.kinematics import make_grid, positions_at
from core.params import RigParams


@settings(max_examples=40, deadline=None)
@given(
    cx=st.floats(-5, 5), cy=st.floats(-5, 5), r=st.floats(0.05, 20),
    start=st.floats(-math.pi, math.pi), span=st.floats(0.3, 2 * math.pi),
)
def test_pratt_recovers_exact_circles(cx, cy, r, start, span):
    u = start + np.linspace(0, span, 12)
    pts = np.column_stack([cx + r * np.cos(u), cy + r * np.sin(u)])
    centre, radius = pratt_circle_fit(pts)
    assert radius == pytest.approx(r, rel=1e-6)
    np.testing.assert_allclose(centre, [cx, cy], atol=1e-6 * max(1.0, r))


def test_pratt_noisy_arc_is_close():
    rng = np.random.default_rng(3)
    r = 0.1
    u = np.linspace(0, 1.5, 10)
    pts = np.column_stack([r * np.cos(u), r * np.sin(u)]) + rng.normal(0, 2e-4, (10, 2))
    _, radius = pratt_circle_fit(pts)
    assert radius == pytest.approx(r, rel=0.03)


def test_pratt_collinear_gives_infinite_radius():
    pts = np.column_stack([np.zeros(5), np.linspace(0, 1, 5)])
    _, radius = pratt_circle_fit(pts)
    assert math.isinf(radius)


@pytest.mark.parametrize("bad", [np.zeros((2, 2)), np.zeros((5, 3)), np.full((4, 2), np.nan)])
def test_pratt_refuses_bad_input(bad):
    with pytest.raises(ValueError):
        pratt_circle_fit(bad)


@pytest.mark.parametrize("kappa", [-8.0, -2.0, 3.0, 9.0])
def test_contraction_of_a_constant_curvature_rod(kappa):
    rig = RigParams()
    grid = make_grid(rig, 200)
    theta = kappa * grid.s_nodes  # theta' = kappa: a circular arc from the clamp
    pts = positions_at(grid, theta)
    assert signed_curvature_from_points(pts) == pytest.approx(kappa, rel=0.01)
    m1, m2 = rig.muscles
    eps1, eps2 = contraction_from_points(pts, m1), contraction_from_points(pts, m2)
    concave, convex = (eps1, eps2) if kappa > 0 else (eps2, eps1)
    assert concave == pytest.approx(abs(kappa) * m1.offset_m, rel=0.01)
    assert convex == 0.0


def test_grid_from_markers_is_anchored_at_the_clamp():
    grid = make_grid(RigParams())
    th = grid_from_markers(grid, np.full(grid.marker_s_m.shape, 0.3))
    assert th[0] == pytest.approx(0.3 * grid.s_nodes[0] / grid.marker_s_m[0])
    assert th[-1] == pytest.approx(0.3)


def test_invalid_estimate_carries_no_shape():
    e = StateEstimate.invalid("too few markers: 3 of 10", 3, 1.0)
    assert not e.valid and e.theta_markers_rad is None and e.theta_grid_rad is None
    assert e.reason.startswith("too few")
