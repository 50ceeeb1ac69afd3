"""The 3D PyElastica plant (core/plant_elastica3d.py): the planar layout is the planar plant to
round-off, one muscle bends the rod in its own plane (a circular arc when weightless), the
planar curl is a saddle of the round rod as core/rod3d.py says, and stable twisted 3D shapes
agree with core/rod3d.py's statics (an independent solver). 10 elements keep each test short;
the 30-element figures are in docs/results.md ("The 3D PyElastica judge")."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

elastica = pytest.importorskip("elastica", reason="PyElastica is the optional extra .[elastica]")

from core.models import muscle_force  # noqa: E402
from core.plant_elastica import ElasticaPlant  # noqa: E402
from core.plant_elastica3d import ElasticaPlant3D, stable_time_step_3d_s  # noqa: E402
from core.rod3d import (  # noqa: E402
    MuscleLayout3D,
    Rod3DParams,
    Statics3D,
    frames_at,  # noqa: E402
    planar_rotations,
    planar_theta,
    ring_rig,
)

# Out-of-plane bending and twist stiffened (docs/model.md's stability table: the planar curls
# are stable then), so that a planar shape stays planar whatever the round-off.
STIFF = Rod3DParams(torsion_factor=400.0, second_moment_ratio=100.0)


def _short(rig, n=10, drag=3.0):
    """n elements, the air drag x ``drag`` (the equilibria do not depend on it)."""
    return rig.replace(grid=dataclasses.replace(rig.grid, n_nodes=n),
                       plant=dataclasses.replace(rig.plant, air_damping_n_s_m2=(
                           rig.plant.air_damping_n_s_m2 * drag)))


def test_bad_input_is_refused(rig):
    with pytest.raises(ValueError, match="layout has 3 muscles"):
        ElasticaPlant3D(rig, MuscleLayout3D((0.0, 2.0, 4.0), (0.018,) * 3))
    plant = ElasticaPlant3D(_short(rig))
    with pytest.raises(ValueError, match="2 commanded pressures"):
        plant.step(1 / 30, (1e3, 0.0, 0.0))
    with pytest.raises(ValueError, match="dt must be"):
        plant.step(0.0, (0.0, 0.0))
    with pytest.raises(ValueError, match="at least 4"):
        ElasticaPlant3D(rig, n_elements=3)
    with pytest.raises(ValueError, match="2 regulator pressures"):
        plant.reset((1e3,))
    with pytest.raises(ValueError, match="rotations"):
        frames_at(plant.grid, np.zeros((3, 3, 3)), np.eye(3))


def test_the_time_step_is_the_planar_one_for_the_planar_pair_and_smaller_on_three(rig):
    from core.plant_elastica import stable_time_step_s

    planar = stable_time_step_3d_s(rig, MuscleLayout3D.from_rig(rig), 30)
    assert planar == pytest.approx(stable_time_step_s(rig, 30), rel=1e-12)
    ring, layout = ring_rig(rig, 3)
    # Two neighbours of three, bent between them, stiffen 1.5 x: the spin limit ~ 1/sqrt.
    assert stable_time_step_3d_s(ring, layout, 30) < 0.9 * planar


@pytest.mark.parametrize("pressures", [(10e3, 0.0), (3e3, 8e3)])
def test_the_planar_layout_is_the_planar_plant(rig, pressures):
    """phi = +-90 deg: the same PyElastica rod in the yz plane instead of its xy plane, the
    same steps, the muscles' couples along body axis 1. Measured 1e-15 m and 1e-14 rad after
    1 s (round-off); 1e-9 leaves room for other compilers, and a wrong sign, frame or factor
    in the couples is off by centimetres."""
    r = _short(rig)
    flat, rod = ElasticaPlant(r), ElasticaPlant3D(r, rod3d=STIFF)
    flat.settle(pressures, 1.0, 1 / 30)
    rod.settle(pressures, 1.0, 1 / 30)
    assert abs(rod.points_m[-1][1]) > 0.05  # it did bend
    np.testing.assert_allclose(rod.points_m[:, 1:], flat.points_m, rtol=0, atol=1e-9)
    assert np.max(np.abs(rod.points_m[:, 0])) < 1e-12  # in its plane
    np.testing.assert_allclose(planar_theta(rod.rotations), flat.theta, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rod.rotations, planar_rotations(flat.theta), rtol=0, atol=1e-9)
    assert rod.omega.shape == (10, 3) and np.max(np.abs(rod.omega[:, 1:])) < 1e-12


@pytest.mark.parametrize("phi_deg", [37.0, 200.0])
def test_one_muscle_bends_the_rod_toward_it_in_its_plane(rig, phi_deg):
    """With gravity: the rod stays in the vertical plane through the muscle and its tip moves
    toward the muscle's side, (cos phi, sin phi) in the horizontal. Twist stiffened x 100
    (bending isotropic), on which the 4 kPa curl is stable (docs/model.md)."""
    r = _short(rig).replace(muscles=(rig.muscles[0],))
    phi = math.radians(phi_deg)
    plant = ElasticaPlant3D(r, MuscleLayout3D.from_rig(r, [phi]),
                            rod3d=Rod3DParams(torsion_factor=200.0))
    plant.settle([4e3], 1.0, 1 / 30)
    toward = np.array([math.cos(phi), math.sin(phi), 0.0])
    normal = np.cross(toward, [0.0, 0.0, 1.0])
    pts = plant.points_m
    assert pts[-1] @ toward > 0.1
    assert np.max(np.abs(pts @ normal)) < 1e-12


def test_a_weightless_rod_with_one_muscle_is_an_arc(rig):
    """g = 0, one muscle over the whole rod at phi = 37 deg, 200 Pa: the curvature is uniform,
    kappa* n_phi with EJ kappa* = d F(d kappa*) (6.96 /m), and the rod the arc of radius
    1/kappa* in the muscle's plane. Weightless, the rod settles slowly (its first mode is ~1
    rad/s), so 6 elements and 4 s with the drag at 0.3 x (near critical). Measured: kappa
    within 0.2 % of kappa*, its spread along the rod 0.3 %, and the nodes 2.6 mm off the arc,
    which is the clamped element's straight half (kappa* (ds/2)^2 / 2 = 2.6 mm at ds = 5.5
    cm). Asserted: 1 %, 2 %, that half plus 1 mm (a muscle at 0.9 x its force is 5 % off)."""
    rod_p = dataclasses.replace(rig.rod, gravity_m_s2=0.0)
    one = _short(rig, n=6, drag=0.3).replace(rod=rod_p, muscles=(rig.muscles[0],))
    m = one.muscles[0]
    p = 200.0
    from scipy.optimize import brentq

    def balance(k):
        force = muscle_force(p, np.array(m.offset_m * k), radius_m=m.radius_m,
                             a=m.coefficient_a, b=m.coefficient_b, eps_max=m.max_contraction)
        return m.offset_m * float(force) - rod_p.bending_stiffness_n_m2 * k

    k_star = brentq(balance, 1e-6, 0.99 / m.offset_m)
    phi = math.radians(37.0)
    plant = ElasticaPlant3D(one, MuscleLayout3D.from_rig(one, [phi]))
    plant.settle([p], 4.0, 1 / 30)
    n_phi = np.array([-math.sin(phi), math.cos(phi), 0.0])
    kappa = plant.curvature_per_m
    along = kappa @ n_phi
    assert np.mean(along) == pytest.approx(k_star, rel=0.01)
    assert np.ptp(along) < 0.02 * k_star
    assert np.max(np.abs(kappa - np.outer(along, n_phi))) < 1e-9 * k_star
    toward = np.array([math.cos(phi), math.sin(phi), 0.0])
    ds = plant._ds_rod
    s = np.concatenate([[0.0], (np.arange(1, 7) - 0.5) * ds])
    arc = (np.outer((1 - np.cos(k_star * s)) / k_star, toward)
           + np.outer(np.sin(k_star * s) / k_star, [0.0, 0.0, 1.0]))
    stub = k_star * (ds / 2) ** 2 / 2
    assert np.max(np.linalg.norm(plant.points_m - arc, axis=1)) < stub + 1e-3


def test_the_planar_curl_is_a_saddle_of_the_round_rod(rig):
    """core/rod3d.py: on a round silicone backbone (J_2 = J, G J_t = 0.67 EJ) the one-muscle
    curl is an unstable equilibrium in 3D. PyElastica's rod agrees: settled in its plane with
    out-of-plane bending and twist stiff, then given the round backbone's and a twist rate
    of 1e-3 rad/s, it leaves the plane by centimetres in 0.6 s (measured 3.1 cm at 10
    elements), while the stiff one stays in it (measured 2.5e-11 m)."""
    out = {}
    for name in ("round", "stiff"):
        plant = ElasticaPlant3D(_short(rig), rod3d=STIFF)
        plant.settle((10e3, 0.0), 0.6, 1 / 30)
        rod = plant._rod
        if name == "round":
            round_rod = ElasticaPlant3D(_short(rig))._rod
            rod.bend_matrix[:] = round_rod.bend_matrix
        rod.omega_collection[2, 1:] += 1e-3
        plant.settle((10e3, 0.0), 0.6, 1 / 30)
        out[name] = float(np.max(np.abs(plant.points_m[:, 0])))
    assert out["round"] > 5e-3
    assert out["stiff"] < 1e-4


@pytest.mark.parametrize("n_muscles, pressures", [(3, (30e3, 10e3, 0.0)),
                                                  (4, (30e3, 10e3, 0.0, 0.0))])
def test_a_stable_twisted_shape_is_the_3d_statics(rig, n_muscles, pressures):
    """An unequal pair twists the rod by ~35 /m and its equilibrium is stable (docs/model.md):
    PyElastica's rod settles near core/rod3d.py's statics, an independent discretisation of
    the same model. At 10 elements after 3 s, measured: tip 4.3 mm (3 muscles) and 2.8 mm (4)
    apart, the largest twist 30 vs 38 /m and 36 vs 34 /m (the two discretisations of a
    twisted rod at 10 elements; at 30, 0.30 and 0.27 mm: docs/results.md). Asserted 8 mm and
    30 %; the shape without the twist (both muscles' tip) is ~0.1 m away."""
    ring, layout = ring_rig(rig, n_muscles, 0.3)
    r = _short(ring)
    plant = ElasticaPlant3D(r, layout)
    plant.settle(pressures, 3.0, 1 / 30)
    shape = Statics3D(ring.replace(grid=r.grid), layout, slack_muscles=False).solve(
        np.array(pressures))
    assert shape.stable
    assert np.linalg.norm(plant.points_m[-1] - shape.tip_m) < 8e-3
    twist_plant = plant.curvature_per_m[:, 2]
    twist_model = shape.curvature[:, 2]
    assert np.max(np.abs(twist_plant)) > 10.0  # it is a twisted shape
    assert np.sign(np.mean(twist_plant)) == np.sign(np.mean(twist_model))
    assert np.max(np.abs(twist_plant)) == pytest.approx(np.max(np.abs(twist_model)), rel=0.3)
    # The frames the controller reads are on the model's grid and the clamp's at s = 0.
    assert plant.rotations.shape == (10, 3, 3)
    marks = frames_at(plant.grid, plant.rotations, plant.clamp_rotation)
    assert marks.shape == (len(r.grid.marker_s_m), 3, 3)
    np.testing.assert_allclose(marks @ np.swapaxes(marks, -1, -2),
                               np.broadcast_to(np.eye(3), marks.shape), atol=1e-12)
