"""A 3D rig's targets (core/target3d.py) and the paper's 3D forms on the controller interface
(core/controllers/paper3d.py), checked against the planar controller and the 3D statics."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from core.controllers.api import ControllerContext, ControllerInput
from core.controllers.paper import PaperP
from core.controllers.paper3d import AngularVelocity3D, Paper3DP, Paper3DPD
from core.controllers.procedure import ControllerProcedure
from core.controllers.registry import choose
from core.estimation import StateEstimate, bend_angles
from core.loop import error_norm, error_norm_of, target_from_pressures
from core.muscle_ring import load_rig3d
from core.params import load_rig
from core.rod3d import (
    MuscleLayout3D,
    Statics3D,
    frames_at,
    planar_rotations,
    so3_exp,
    transport_frames,
)
from core.statics import StaticsSolver
from core.target3d import (
    Target3DError,
    bend_pressures,
    sections_of,
    target3d_from_pressures,
)

RIGS = Path(__file__).resolve().parents[2] / "rigs"


@pytest.fixture(scope="module")
def ring():
    return load_rig3d(RIGS / "sim_ring3.toml")


@pytest.fixture(scope="module")
def ring_statics(ring):
    return Statics3D(ring, MuscleLayout3D.from_rig(ring), slack_muscles=False)


def _input(rig, estimate, target, err):
    ctx = ControllerContext.of(rig, rig.controller)
    return ctx, ControllerInput(0.0, ctx.period_s, estimate, None, target, None, err, None,
                                np.zeros(rig.n_muscles), rig, ctx.limits)


def test_on_the_planar_rig_paper3d_commands_what_the_planar_paper_commands():
    rig = load_rig(RIGS / "sim.toml")
    statics = StaticsSolver(rig, slack_muscles=False)
    target = target_from_pressures(statics, [12e3, 0.0])
    shape = statics.solve([3e3, 1e3])
    est = StateEstimate(True, None, 10, 0.0, shape.theta_markers_rad, shape.theta)
    ctx, inp = _input(rig, est, target, error_norm(est.theta_markers_rad, target))
    planar = PaperP(None, ctx).compute(inp)
    three = Paper3DP(None, ctx).compute(inp)
    assert three.fault is None and planar.fault is None
    np.testing.assert_allclose(three.pressures_pa, planar.pressures_pa, atol=1e-3)
    assert float(np.max(three.pressures_pa)) > 1e3  # it commands something


def test_a_target_from_pressures_is_the_statics_shape_and_its_angles_are_its_bends(
        ring, ring_statics):
    p = np.array([10e3, 0.0, 0.0])
    t = target3d_from_pressures(ring_statics, p)
    shape = ring_statics.solve(p)
    assert t.three_d and t.source == "pressure"
    # Its frames are what the cameras see: the shape's tangents at the markers exactly, its
    # twist dropped (the clamp's frame transported along them: core/estimation3d.py).
    model = ring_statics.model
    true_markers = frames_at(model.grid, shape.rotations, model.clamp_rotation)
    np.testing.assert_allclose(t.rotations_markers[:, :, 2], true_markers[:, :, 2], atol=1e-12)
    np.testing.assert_allclose(t.rotations_markers,
                               transport_frames(model.clamp_rotation, true_markers[:, :, 2]))
    # On the grid, the shape's own tangents.
    cos = np.clip(np.sum(t.rotations_grid[:, :, 2] * shape.rotations[:, :, 2], axis=1), -1, 1)
    assert np.degrees(np.arccos(cos)).max() < 1.0
    np.testing.assert_allclose(t.tip_m, shape.tip_m, atol=1e-12)
    assert t.rotations_markers.shape == (10, 3, 3)
    tangent = ring_statics.model.clamp_rotation[:, 2]
    np.testing.assert_allclose(t.theta_markers_rad, bend_angles(t.rotations_markers, tangent))
    # The bend grows outward along a bent rod and is clearly non-zero at the tip.
    assert t.theta_markers_rad[-1] > 0.3 and np.all(np.diff(t.theta_markers_rad) > 0)


@pytest.mark.parametrize("p", [[6e3, 0.0, 0.0], [4e3, 4e3, 0.0]])
def test_at_its_3d_target_paper3d_commands_the_targets_pressures(ring, ring_statics, p):
    # Bends on a muscle and between two: shapes without twist, whose observable frames (the
    # target's, core/estimation3d.py) are the shape's own.
    p = np.array(p)
    t = target3d_from_pressures(ring_statics, p)
    est = StateEstimate(True, None, 10, 0.0, t.theta_markers_rad, t.theta_grid_rad,
                        rotations_markers=t.rotations_markers, rotations_grid=t.rotations_grid)
    assert error_norm_of(est, t) == pytest.approx(0.0, abs=1e-9)
    _ctx, inp = _input(ring, est, t, 0.0)
    out = Paper3DP(None, _ctx).compute(inp)
    assert out.fault is None
    # The controller's model keeps the slack law (zero force past eps_max); at these small
    # contractions it is the target's law, so e = 0 asks the target's own pressures.
    np.testing.assert_allclose(out.pressures_pa, p, atol=300.0)


def test_the_3d_error_is_the_rotation_angle_and_on_a_plane_the_planar_error(ring_statics):
    th = np.linspace(0.0, 0.6, 10)
    r = planar_rotations(th)
    r_star = planar_rotations(th * 0.5)
    from core.loop import Target

    est = StateEstimate(True, None, 10, 0.0, th, th, rotations_markers=r, rotations_grid=r)
    tgt = Target(th * 0.5, th * 0.5, "pressure", rotations_markers=r_star,
                 rotations_grid=r_star)
    assert error_norm_of(est, tgt) == pytest.approx(float(np.linalg.norm(th * 0.5)), rel=1e-9)
    planar_target = Target(th * 0.5, th * 0.5, "markers")
    with pytest.raises(ValueError, match="3D target needs a 3D estimate"):
        error_norm_of(est, planar_target)


def test_bends_per_section_split_between_neighbours_and_refuse_what_is_out_of_reach(ring):
    layout = MuscleLayout3D.from_rig(ring)
    assert len(sections_of(ring)) == 1
    on_1 = bend_pressures(ring, layout, [(math.radians(90.0), 10e3)])
    np.testing.assert_allclose(on_1, [10e3, 0.0, 0.0], atol=1e-9)
    between = bend_pressures(ring, layout, [(math.radians(150.0), 10e3)])
    assert between[0] > 0 and between[1] > 0 and between[2] == 0.0
    with pytest.raises(Target3DError, match="at most"):
        bend_pressures(ring, layout, [(math.radians(150.0), 40e3)])
    with pytest.raises(Target3DError, match="one bend per section"):
        bend_pressures(ring, layout, [(0.0, 1e3), (0.0, 1e3)])
    with pytest.raises(Target3DError, match="must be >= 0"):
        bend_pressures(ring, layout, [(0.0, -1.0)])
    planar = load_rig(RIGS / "sim.toml")
    with pytest.raises(Target3DError, match="out of reach"):
        bend_pressures(planar, MuscleLayout3D.from_rig(planar), [(0.0, 5e3)])


def test_the_3d_forms_are_built_in_and_run_under_the_procedures_rules(ring, ring_statics):
    t = target3d_from_pressures(ring_statics, [6e3, 0.0, 0.0])
    straight = ring_statics.straight()
    tangent = ring_statics.model.clamp_rotation[:, 2]
    markers = frames_at(ring_statics.model.grid, straight, ring_statics.model.clamp_rotation)
    est = StateEstimate(True, None, 10, 0.0, bend_angles(markers, tangent),
                        bend_angles(straight, tangent), rotations_markers=markers,
                        rotations_grid=straight)
    for name in ("paper3d", "paper3d_pd"):
        proc = ControllerProcedure(choose(name, None), ControllerContext.of(ring, ring.controller),
                                   t, timeout_s=5.0, hold_s=0.5)
        d = proc.step(est, 0.0)
        assert d.fault is None, d.fault
        assert d.output.error_norm == pytest.approx(error_norm_of(est, t))
        assert d.command_pa[0] > d.command_pa[1]  # it bends toward muscle 1
    planar_est = StateEstimate(True, None, 10, 0.0, np.zeros(10), np.zeros(30))
    proc = ControllerProcedure(choose("paper3d", None), ControllerContext.of(ring, ring.controller),
                               t, timeout_s=5.0, hold_s=0.5)
    d = proc.step(planar_est, 0.0)
    assert d.fault is not None and "3D target needs a 3D estimate" in d.fault
    assert np.all(d.command_pa <= 5e3)


def test_angular_velocity_from_frames_is_the_turn_rate():
    v = AngularVelocity3D(tau_s=1e-9)
    r0 = np.broadcast_to(np.eye(3), (4, 3, 3)).copy()
    w = np.array([0.0, 0.4, 0.1])
    v.update(r0, 0.0)
    got = v.update(r0 @ so3_exp(np.tile(w * 0.01, (4, 1))), 0.01)
    np.testing.assert_allclose(got, np.tile(w, (4, 1)), atol=1e-6)
    assert Paper3DPD.mode == "pd" and Paper3DP.mode == "p"
