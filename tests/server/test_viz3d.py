"""The viser view's 3D drawing (app/server/viz.py): a 3D rig's muscles along the rod, and the
rod frame to the world's, checked against the planar drawing on a planar shape."""

from __future__ import annotations

import math

import numpy as np

from app.server.viz import muscle_polyline, muscle_polyline3d, to_world, to_world3d


def test_on_a_straight_rod_a_muscle_sits_at_its_angle_and_offset():
    rod = np.column_stack([np.zeros(11), np.zeros(11), np.linspace(0.0, 0.3, 11)])
    phi = math.radians(210.0)
    line = muscle_polyline3d(rod, 0.3, 0.0, 0.3, phi, 0.018, 10)
    np.testing.assert_allclose(line[:, 0], 0.018 * math.cos(phi), atol=1e-12)
    np.testing.assert_allclose(line[:, 1], 0.018 * math.sin(phi), atol=1e-12)
    np.testing.assert_allclose(line[:, 2], np.linspace(0.0, 0.3, 11), atol=1e-12)


def test_on_a_planar_bend_the_3d_muscle_is_the_planar_one():
    th = np.linspace(0.0, 1.2, 30)
    ds = 0.01
    yz = np.vstack([np.zeros(2), np.cumsum(ds * np.column_stack([np.sin(th), np.cos(th)]),
                                           axis=0)])
    rod = np.column_stack([np.zeros(len(yz)), yz])
    planar = muscle_polyline(yz, 0.3, 0.05, 0.3, 0.018, 20)  # side +1: the +y muscle
    three = muscle_polyline3d(rod, 0.3, 0.05, 0.3, math.pi / 2, 0.018, 20)
    np.testing.assert_allclose(three[:, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(three[:, 1:], planar, atol=2e-4)
    np.testing.assert_allclose(to_world3d(rod), to_world(yz), atol=1e-12)
    # A proper rotation (no mirror image): det of the map's linear part is +1.
    m = to_world3d(np.eye(3)) - to_world3d(np.zeros((1, 3)))
    assert np.linalg.det(m) == 1.0
