"""The 3D posture trial's pieces (core/experiments3d.py) reduce to the planar ones: the error
metric, the estimate from the markers, and the targets' bend directions."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("elastica", reason="PyElastica is the optional extra .[elastica]")

from core.estimation import grid_from_markers  # noqa: E402
from core.experiments3d import (  # noqa: E402
    Trial3DSpec,
    direction_targets,
    error_norm3d,
    estimate_rotations,
    target_from_statics,
)
from core.kinematics import make_grid, theta_at  # noqa: E402
from core.loop import error_norm, target_from_markers  # noqa: E402
from core.rod3d import (  # noqa: E402
    MuscleLayout3D,
    frames_at,  # noqa: E402
    planar_rotations,
    planar_theta,
    ring_rig,
)
from core.statics import StaticsSolver  # noqa: E402


def test_on_a_planar_shape_the_error_and_the_estimate_are_the_planar_ones(rig, statics):
    grid = make_grid(rig)
    shape = statics.solve((10e3, 0.0)).theta
    goal = statics.solve((3e3, 2e3)).theta
    clamp = planar_rotations(rig.rod.clamp_angle_rad)
    marks = frames_at(grid, planar_rotations(shape), clamp)
    np.testing.assert_allclose(planar_theta(marks), theta_at(grid, shape), atol=1e-12)
    target = target_from_markers(grid, theta_at(grid, goal), "test")
    e3 = error_norm3d(marks, frames_at(grid, planar_rotations(goal), clamp))
    assert e3 == pytest.approx(error_norm(theta_at(grid, shape), target), abs=1e-12)
    est, _ = estimate_rotations(grid, planar_rotations(shape), clamp, None, 0.0)
    np.testing.assert_allclose(planar_theta(est),
                               grid_from_markers(grid, theta_at(grid, shape)), atol=1e-12)


def test_the_noise_turns_each_marker_by_about_its_size(rig, statics):
    grid = make_grid(rig)
    rot = planar_rotations(statics.solve((10e3, 0.0)).theta)
    clamp = planar_rotations(0.0)
    exact = frames_at(grid, rot, clamp)
    rng = np.random.default_rng(0)
    errs = [error_norm3d(estimate_rotations(grid, rot, clamp, rng, 0.01)[1], exact)
            for _ in range(200)]
    # ||e|| over 10 markers of a 3-axis N(0, 0.01^2) turn: ~ 0.01 sqrt(30) = 0.055.
    assert np.mean(errs) == pytest.approx(0.01 * math.sqrt(30), rel=0.1)


def test_the_targets_bend_toward_the_muscles_and_between_them(rig):
    ring, layout = ring_rig(rig, 3, 0.3)
    pairs = direction_targets(layout, [4e3])
    assert [lab for lab, _ in pairs] == ["on 1 @ 4 kPa", "between 1,2 @ 4 kPa", "on 2 @ 4 kPa",
                                         "between 2,3 @ 4 kPa"]
    np.testing.assert_allclose(pairs[1][1], [2e3, 2e3, 0.0])
    for (_, p), azimuth in zip(pairs, 0.3 + np.radians([0.0, 60.0, 120.0, 180.0]),
                               strict=True):
        tip = np.array(target_from_statics(ring, layout, p).tip_m)
        assert math.atan2(tip[1], tip[0]) == pytest.approx(
            math.remainder(azimuth, 2 * math.pi), abs=1e-6)
    with pytest.raises(ValueError, match=">= 3 muscles"):
        direction_targets(MuscleLayout3D((0.0, math.pi), (0.018, 0.018)), [1e3])
    with pytest.raises(ValueError, match="positive"):
        direction_targets(layout, [0.0])
    with pytest.raises(ValueError, match="duration_s"):
        Trial3DSpec(duration_s=0.0)


def test_a_planar_target_from_the_3d_statics_is_the_planar_statics(rig):
    t = target_from_statics(rig, MuscleLayout3D.from_rig(rig), (10e3, 0.0))
    planar = StaticsSolver(rig, slack_muscles=False).solve((10e3, 0.0)).theta
    np.testing.assert_allclose(planar_theta(t.rotations), planar, atol=1e-9)
