"""Kinematics on the grid: property tests and simple shapes."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from core.kinematics import centreline, contraction, joint_curvature, make_grid, theta_at

angles = arrays(np.float64, 30, elements=st.floats(-3.0, 3.0, allow_nan=False))


@settings(max_examples=60, deadline=None)
@given(angles)
def test_centreline_has_unit_speed(rig, theta):
    grid = make_grid(rig)
    pts = centreline(grid, theta)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    np.testing.assert_allclose(seg, grid.ds, rtol=1e-12)
    np.testing.assert_allclose(pts[0], [0.0, 0.0])


@settings(max_examples=60, deadline=None)
@given(angles)
def test_curvature_integrates_back_to_theta(rig, theta):
    grid = make_grid(rig)
    kappa = joint_curvature(grid, theta)
    rebuilt = grid.clamp_angle_rad + np.cumsum(kappa * grid.joint_lengths)
    np.testing.assert_allclose(rebuilt, theta, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(angles)
def test_mirror_symmetry_of_the_centreline(rig, theta):
    grid = make_grid(rig)
    a, b = centreline(grid, theta), centreline(grid, -theta)
    np.testing.assert_allclose(a[:, 0], -b[:, 0], atol=1e-12)
    np.testing.assert_allclose(a[:, 1], b[:, 1], atol=1e-12)


def test_straight_rod_hangs_down(rig):
    grid = make_grid(rig)
    pts = centreline(grid, np.zeros(grid.n))
    np.testing.assert_allclose(pts[-1], [0.0, rig.rod.length_m], atol=1e-12)
    np.testing.assert_allclose(theta_at(grid, np.zeros(grid.n)), 0.0)


def test_contraction_is_on_the_concave_side_only(rig):
    m1, m2 = rig.muscles
    kappa = np.array([-2.0, 0.0, 5.0])
    np.testing.assert_allclose(contraction(kappa, m1), [0.0, 0.0, 5.0 * m1.offset_m])
    np.testing.assert_allclose(contraction(kappa, m2), [2.0 * m2.offset_m, 0.0, 0.0])


def test_theta_at_markers_of_a_linear_profile(rig):
    grid = make_grid(rig)
    theta = 2.0 * grid.s_nodes  # theta(s) = 2 s, clamp at 0
    np.testing.assert_allclose(theta_at(grid, theta), 2.0 * grid.marker_s_m, atol=1e-12)
