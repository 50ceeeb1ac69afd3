"""The rod in 3D (core/rod3d.py): a closed form, the planar statics as its special case,
symmetry about the vertical, the hanging rod, and the layout's reach."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from core.models import RodModel, muscle_force
from core.params import DEFAULT_RIG_PATH, load_rig
from core.rod3d import (
    MuscleLayout3D,
    Rod3DModel,
    Rod3DParams,
    Statics3D,
    planar_rotations,
    planar_theta,
    ring_rig,
    rot_z,
    so3_exp,
    so3_log,
)
from core.statics import StaticsSolver


def test_exp_and_log_are_inverse_and_exact_about_one_axis():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(50, 3))
    w *= rng.uniform(1e-9, 3.0, size=(50, 1)) / np.linalg.norm(w, axis=1, keepdims=True)
    np.testing.assert_allclose(so3_log(so3_exp(w)), w, rtol=1e-9, atol=1e-15)
    # A turn about x, as every planar joint is, comes back as exactly that turn.
    a = np.array([1e-7, 0.01, 0.3, -0.1])
    u = so3_log(planar_rotations(np.zeros(4)).swapaxes(-1, -2) @ planar_rotations(a))
    np.testing.assert_allclose(u[:, 0], -a, rtol=1e-15, atol=0)
    assert np.all(u[:, 1:] == 0.0)


@pytest.mark.parametrize("phi_deg", [0.0, 37.0, 90.0, 200.0, -135.0])
def test_a_uniform_moment_bends_a_weightless_rod_into_an_arc_in_the_muscles_plane(rig, phi_deg):
    """g = 0 and one muscle over the whole rod: the same moment at every joint, so the
    curvature is uniform, kappa* n_phi with EJ kappa* = d F(d kappa*), and the rod is the arc
    of radius 1/kappa* in the vertical plane through the muscle, bending toward it."""
    rod = dataclasses.replace(rig.rod, gravity_m_s2=0.0)
    one = rig.replace(rod=rod, muscles=(rig.muscles[0],))
    phi = math.radians(phi_deg)
    layout = MuscleLayout3D.from_rig(one, [phi])
    p = 20.0  # Pa: keeps the arc under half a turn, as the planar test
    shape = Statics3D(one, layout).solve([p])
    kappa = shape.curvature
    n_phi = np.array([-math.sin(phi), math.cos(phi), 0.0])
    k = float(np.mean(kappa @ n_phi))
    np.testing.assert_allclose(kappa, np.outer(np.full(len(kappa), k), n_phi), atol=1e-9 * k)
    m = one.muscles[0]
    moment = m.offset_m * muscle_force(p, np.array(m.offset_m * k), radius_m=m.radius_m,
                                       a=m.coefficient_a, b=m.coefficient_b,
                                       eps_max=m.max_contraction)
    assert k == pytest.approx(float(moment) / rod.bending_stiffness_n_m2, rel=1e-9)
    assert 0.5 < k * rod.length_m < math.pi
    toward = np.array([math.cos(phi), math.sin(phi), 0.0])
    s = np.arange(shape.points_m.shape[0]) * (rod.length_m / one.grid.n_nodes)
    exact = (np.outer((1 - np.cos(k * s)) / k, toward)
             + np.outer(np.sin(k * s) / k, [0.0, 0.0, 1.0]))
    np.testing.assert_allclose(shape.points_m, exact, atol=2e-4)
    normal = np.cross(toward, [0.0, 0.0, 1.0])
    assert np.max(np.abs(shape.points_m @ normal)) < 1e-12


def test_the_residual_on_a_planar_shape_is_the_planar_residual(rig):
    rng = np.random.default_rng(1)
    planar, model3 = RodModel(rig), Rod3DModel(rig)
    for _ in range(5):
        theta = np.cumsum(rng.normal(scale=0.2, size=rig.grid.n_nodes))
        p = rng.uniform(0, 30e3, size=2)
        r3 = model3.residual(planar_rotations(theta), p)
        np.testing.assert_allclose(r3[:, 0], -planar.residual(theta, p), rtol=0, atol=1e-15)
        assert np.max(np.abs(r3[:, 1:])) < 1e-15


@pytest.mark.parametrize("pressures_kpa", [(10, 0), (20, 0), (30, 0), (0, 20), (20, 10)])
def test_muscles_at_plus_minus_90_deg_reproduce_the_planar_statics(rig, statics, pressures_kpa):
    p = np.array(pressures_kpa, float) * 1e3
    flat = statics.solve(p)
    shape = Statics3D(rig).solve(p)
    np.testing.assert_allclose(planar_theta(shape.rotations), flat.theta, rtol=0, atol=1e-12)
    np.testing.assert_allclose(shape.points_m[:, 1:], flat.points_m, rtol=0, atol=1e-12)
    assert np.max(np.abs(shape.points_m[:, 0])) < 1e-14
    assert np.max(np.abs(shape.curvature[:, 1:])) < 1e-10


def test_the_controllers_slack_law_reduces_too(rig):
    p = np.array([25e3, 5e3])
    flat = StaticsSolver(rig, slack_muscles=True).solve(p)
    shape = Statics3D(rig, slack_muscles=True).solve(p)
    np.testing.assert_allclose(planar_theta(shape.rotations), flat.theta, rtol=0, atol=1e-12)


@pytest.mark.parametrize("n_muscles", [3, 4])
def test_zero_pressure_hangs_straight_down(rig, n_muscles):
    ring, layout = ring_rig(rig, n_muscles, 0.4)
    shape = Statics3D(ring, layout).solve(np.zeros(n_muscles))
    np.testing.assert_allclose(shape.rotations, np.broadcast_to(np.eye(3), shape.rotations.shape),
                               atol=1e-15)
    np.testing.assert_allclose(shape.tip_m, [0.0, 0.0, rig.rod.length_m], atol=1e-15)


@pytest.mark.parametrize("n_muscles, pressures_kpa", [(3, (30, 10, 0)), (4, (20, 0, 5, 0))])
def test_rotating_the_layout_rotates_the_solution_about_the_vertical(rig, n_muscles,
                                                                    pressures_kpa):
    """Gravity is along z and the clamp straight down, so turning every muscle by psi about
    the backbone turns the equilibrium by psi about z: x -> R_z x, kappa -> R_z kappa (body
    axes 1, 2; the twist unchanged). (30, 10, 0) kPa on three muscles twists the rod, so this
    covers the torsion too."""
    ring, layout = ring_rig(rig, n_muscles, 0.2)
    p = np.array(pressures_kpa, float) * 1e3
    base = Statics3D(ring, layout).solve(p)
    psi = 0.7
    turned = Statics3D(ring, layout.rotated(psi)).solve(p)
    rz = rot_z(psi)
    np.testing.assert_allclose(turned.points_m, base.points_m @ rz.T, atol=1e-9)
    np.testing.assert_allclose(turned.curvature, base.curvature @ rz.T, atol=1e-6)
    if n_muscles == 3:
        assert np.max(np.abs(base.curvature[:, 2])) > 1.0  # it did twist


@pytest.mark.parametrize("n_muscles", [3, 4])
def test_two_neighbours_at_equal_pressure_bend_between_them_without_twist(rig, n_muscles):
    ring, layout = ring_rig(rig, n_muscles, 0.3)
    p = np.zeros(n_muscles)
    p[:2] = 15e3
    shape = Statics3D(ring, layout).solve(p)
    mid = 0.3 + math.pi / n_muscles
    normal = np.array([-math.sin(mid), math.cos(mid), 0.0])  # normal of the bisector plane
    assert np.max(np.abs(shape.points_m @ normal)) < 1e-12
    assert np.max(np.abs(shape.curvature[:, 2])) < 1e-9
    toward = np.array([math.cos(mid), math.sin(mid), 0.0])
    assert shape.points_m[5] @ toward > 0.0


def test_the_layout_says_which_bends_it_cannot_reach(rig):
    assert MuscleLayout3D.from_rig(rig).reach_note() is not None  # the planar pair: one plane
    for n in (3, 4):
        assert ring_rig(rig, n)[1].reach_note() is None
    three, _ = ring_rig(rig, 3)
    bunched = MuscleLayout3D.from_rig(three, [0.0, 1.0, 2.0])
    note = bunched.reach_note()
    assert note is not None and "115 and 0 deg" in note and "245" in note
    with pytest.raises(ValueError, match="one angle per muscle"):
        MuscleLayout3D.from_rig(rig, [0.0])


def test_the_residual_is_the_energys_gradient_in_the_joints_turns(rig):
    """So that Newton's matrix is the energy's Hessian and stability can be read off it."""
    ring, layout = ring_rig(rig, 3, 0.3)
    model = Rod3DModel(ring, layout, slack_muscles=False)
    rng = np.random.default_rng(3)
    n = ring.grid.n_nodes
    shape = model.turn_joints(np.broadcast_to(np.eye(3), (n, 3, 3)).copy(),
                              rng.normal(scale=0.05, size=(n, 3)))
    p = np.array([10e3, 3e3, 0.0])
    grad = model.residual(shape, p)
    h = 1e-6
    for i, a in [(0, 0), (3, 2), (11, 1), (29, 0), (17, 2)]:
        eta = np.zeros((n, 3))
        eta[i, a] = h
        fd = (model.energy(model.turn_joints(shape, eta), p)
              - model.energy(model.turn_joints(shape, -eta), p)) / (2 * h)
        assert fd == pytest.approx(grad[i, a], abs=1e-9)


def test_the_planar_curl_is_a_saddle_in_3d_unless_out_of_plane_is_stiff(rig):
    """The heavy rod's curled shape, held by the muscle in its plane, tips out of it
    (docs/model.md): unstable with a round silicone backbone, stable when bending out of
    the plane and twisting are 100-200 times stiffer."""
    soft = Statics3D(rig).solve([10e3, 0.0])
    assert not soft.stable and soft.min_stiffness_n_m < -0.1
    stiff = Statics3D(rig, rod3d=Rod3DParams(second_moment_ratio=100.0,
                                             torsion_factor=200.0)).solve([10e3, 0.0])
    assert stiff.stable
    # Either way it is the planar equilibrium (the symmetry keeps it in the plane).
    np.testing.assert_allclose(stiff.points_m, soft.points_m, atol=1e-12)
    assert Statics3D(rig).solve([0.0, 0.0]).stable  # hanging straight is stable


@pytest.mark.parametrize("pressures_kpa", [(10, 0, 0, 10), (0, 20, 5, 0)])
def test_the_two_section_rig_reduces_too(pressures_kpa):
    """Muscles on spans (half a muscle at a section's boundary joint): the planar S-shape."""
    two = load_rig(DEFAULT_RIG_PATH.parent / "sim_2section.toml")
    p = np.array(pressures_kpa, float) * 1e3
    flat = StaticsSolver(two).solve(p)
    shape = Statics3D(two).solve(p)
    np.testing.assert_allclose(planar_theta(shape.rotations), flat.theta, rtol=0, atol=1e-12)
    np.testing.assert_allclose(shape.points_m[:, 1:], flat.points_m, rtol=0, atol=1e-12)
