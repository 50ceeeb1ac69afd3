"""The 3D chain twin (core/plant3d.py, issue 38): its equilibria are the 3D statics', on the
planar rig it is the planar plant, it hangs at rest, moves and damps under a pressure step at
the twin's and the loop's periods, its regulators lag, and it is deterministic.

The settling tests run on a stiffened backbone (J_2 = 100 J, J_t = 200 J, docs/model.md "The
rod in three dimensions": the only stiffening tried that keeps the one-muscle and two-neighbour
equilibria stable): on the rig's round backbone those equilibria are saddles (each test checks
that the statics' shape is stable before asking the plant to settle to it), which a dynamic
plant leaves, as the 3D PyElastica judge does. A stable twisted equilibrium of the round
backbone is checked as well."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.muscle_ring import load_rig3d
from core.params import load_rig
from core.plant import Plant, RegulatorState, perturbed_rig
from core.plant3d import Plant3D
from core.rod3d import Rod3DParams, Statics3D, ring_rig

ROOT = Path(__file__).resolve().parents[2]
STIFF = Rod3DParams(second_moment_ratio=100.0, torsion_factor=200.0)


@pytest.fixture(scope="module")
def planar_rig():
    return load_rig(ROOT / "rigs" / "sim.toml")


@pytest.fixture(scope="module")
def ring3():
    return load_rig3d(ROOT / "rigs" / "sim_ring3.toml")


def _rig(n_muscles, planar_rig, ring3):
    """(rig, layout): rigs/sim_ring3.toml for 3 muscles, ring_rig of the planar rig's muscle
    for 4 (the first at 0.3 rad, so none lies on an axis)."""
    if n_muscles == 3:
        return ring3, None
    return ring_rig(planar_rig, n_muscles, 0.3)


def test_joint_stiffness_is_the_residual_jacobian(ring3):
    """The structured Jacobian (block-diagonal elastic part, analytic weight) is rod3d's
    central-difference one, on a bent, twisted shape off equilibrium."""
    plant = Plant3D(ring3)
    p = np.array([10e3, 3e3, 1e3])
    shape = Statics3D(perturbed_rig(ring3), slack_muscles=False).solve([10e3, 3e3, 0.0])
    rng = np.random.default_rng(0)
    rot = plant.model.turn_joints(shape.rotations, 0.05 * rng.standard_normal((30, 3)))
    ours = plant.joint_stiffness(rot, p)
    ref = plant.model.residual_jacobian(rot, p)
    assert np.max(np.abs(ours - ref)) < 1e-7 * np.max(np.abs(ref))


@pytest.mark.parametrize("n_muscles", [3, 4])
@pytest.mark.parametrize("pressure", [10e3, 20e3])
@pytest.mark.parametrize("pair", [False, True], ids=["one", "two-neighbours"])
def test_settles_to_the_3d_statics(planar_rig, ring3, n_muscles, pressure, pair):
    """8 s from rest at the loop's 1/30 s: the tip within 0.1 mm of Statics3D.solve of the
    perturbed rig (measured at most 7e-6 m: four muscles, one at 20 kPa, whose slowest mode
    is the softest), still."""
    rig, layout = _rig(n_muscles, planar_rig, ring3)
    p = np.zeros(n_muscles)
    p[0] = pressure
    if pair:
        p[1] = pressure
    shape = Statics3D(perturbed_rig(rig), layout, rod3d=STIFF, slack_muscles=False).solve(p)
    assert shape.stable
    plant = Plant3D(rig, layout, rod3d=STIFF)
    plant.settle(p, duration_s=8.0, dt=1 / 30)
    assert np.linalg.norm(plant.tip_m - shape.tip_m) < 1e-4
    assert np.max(np.abs(plant.omega)) < 1e-2
    assert np.linalg.norm(shape.tip_m - [0.0, 0.0, 0.3]) > 0.05  # it really bent


def test_settles_to_a_twisted_equilibrium_of_the_round_backbone(ring3):
    """(30, 10, 0) kPa on three muscles is a stable equilibrium of the round backbone
    (J_t = 2 J, not the rig file's stiffened one), twisted by 34 /m: the plant settles to it
    (the twist's slow mode rings longest)."""
    p = np.array([30e3, 10e3, 0.0])
    round_backbone = ring3.replace(rod3d=Rod3DParams())
    shape = Statics3D(perturbed_rig(round_backbone), slack_muscles=False).solve(p)
    assert shape.stable and np.max(np.abs(shape.curvature[:, 2])) > 30.0
    plant = Plant3D(round_backbone)
    plant.settle(p, duration_s=10.0, dt=1 / 30)
    assert np.linalg.norm(plant.tip_m - shape.tip_m) < 1e-4


def test_on_the_planar_rig_it_stays_in_the_plane_and_is_the_planar_plant(planar_rig):
    """The planar rig (muscles at +-90 deg) and a planar start: the out-of-plane x stays at
    round-off through a swing and a change of command at the twin's and the loop's periods,
    it settles where the planar Plant settles, and at 2 ms (both near their dt -> 0 limit) it
    follows the planar Plant's swing (measured 2e-5 m over 1 s)."""
    for dt in (0.005, 1 / 30):
        plant = Plant3D(planar_rig, rod3d=STIFF)
        worst = 0.0
        for k in range(int(round(4.0 / dt))):
            plant.step(dt, (20e3, 0.0) if k * dt < 2.0 else (5e3, 15e3))
            worst = max(worst, float(np.max(np.abs(plant.points_m[:, 0]))))
        assert worst < 1e-15, dt
    flat, solid = Plant(planar_rig), Plant3D(planar_rig, rod3d=STIFF)
    flat.settle((10e3, 0.0), duration_s=6.0, dt=1 / 30)
    solid.settle((10e3, 0.0), duration_s=6.0, dt=1 / 30)
    assert np.linalg.norm(solid.tip_m[1:] - flat.points_m[-1]) < 1e-6
    flat, solid = Plant(planar_rig), Plant3D(planar_rig, rod3d=STIFF)
    worst = 0.0
    for _ in range(500):
        flat.step(0.002, (20e3, 0.0))
        solid.step(0.002, (20e3, 0.0))
        worst = max(worst, float(np.linalg.norm(solid.tip_m[1:] - flat.points_m[-1])))
    assert np.linalg.norm(flat.points_m[-1] - [0.0, 0.3]) > 0.1  # it swung
    assert worst < 1e-4


@pytest.mark.parametrize("dt", [0.005, 0.05])
def test_at_rest_at_zero_pressure_it_hangs(ring3, dt):
    plant = Plant3D(ring3)
    plant.settle(np.zeros(3), duration_s=2.0, dt=dt)
    assert np.linalg.norm(plant.tip_m - [0.0, 0.0, 0.3]) < 1e-12
    assert np.max(np.abs(plant.omega)) < 1e-10


@pytest.mark.parametrize("dt", [0.005, 0.05])
def test_a_pressure_step_moves_it_and_damps(ring3, dt):
    """0 -> (30, 10, 0) kPa from rest: the arm swings (tip 0.35 m from where it hung), stays
    finite, and once the regulators hold (after 2 s, the gap below 1e-2 Pa) its energy
    (kinetic + the model's) only falls; after 10 s it is still (kinetic energy < 1e-8 of its
    peak)."""
    plant = Plant3D(ring3)
    p = np.array([30e3, 10e3, 0.0])
    energies, kinetic, moved = [], [], 0.0
    for _ in range(int(round(10.0 / dt))):
        plant.step(dt, p)
        assert np.all(np.isfinite(plant.rotations)) and np.all(np.isfinite(plant.omega))
        energies.append((plant.time_s, plant.energy_j()))
        kinetic.append(plant.kinetic_energy_j())
        moved = max(moved, float(np.linalg.norm(plant.tip_m - [0.0, 0.0, 0.3])))
    assert moved > 0.2
    held = np.array([e for t, e in energies if t > 2.0])
    assert np.all(np.isfinite(held)) and np.max(np.diff(held)) < 1e-9
    assert kinetic[-1] < 1e-8 * max(kinetic)
    # The frames stay rotations.
    rot = plant.rotations
    assert np.max(np.abs(np.swapaxes(rot, -1, -2) @ rot - np.eye(3))) < 1e-12


def test_the_regulators_lag(ring3):
    plant = Plant3D(ring3)
    cmd = np.array([20e3, 0.0, 5e3])
    plant.step(0.005, cmd)
    p = plant.regulator_pressures_pa
    assert np.all(p <= cmd) and p[0] < cmd[0] and p[2] < cmd[2] and p[0] > 0.0
    ref = RegulatorState(ring3)
    assert np.allclose(p, ref.step(0.005, cmd), rtol=0, atol=1e-9)


def test_it_is_deterministic(planar_rig):
    rig, layout = ring_rig(planar_rig, 4, 0.3)
    a, b = Plant3D(rig, layout), Plant3D(rig, layout)
    for k in range(40):
        cmd = (15e3, 5e3 * (k > 20), 0.0, 2e3)
        a.step(0.033, cmd)
        b.step(0.033, cmd)
    assert np.array_equal(a.rotations, b.rotations) and np.array_equal(a.omega, b.omega)
    assert a.time_s == b.time_s


def test_reset_and_bad_dt(ring3):
    plant = Plant3D(ring3)
    plant.settle([10e3, 0.0, 0.0], duration_s=0.2, dt=0.005)
    assert plant.time_s > 0 and np.linalg.norm(plant.omega) > 0
    shape = Statics3D(perturbed_rig(ring3), slack_muscles=False).solve([30e3, 10e3, 0.0])
    plant.reset(shape.rotations, pressures_pa=[30e3, 10e3, 0.0])
    assert plant.time_s == 0.0 and np.all(plant.omega == 0.0)
    plant.step(0.005, [30e3, 10e3, 0.0])  # an equilibrium: it stays
    assert np.linalg.norm(plant.tip_m - shape.tip_m) < 1e-9
    assert plant.points_m.shape == (31, 3) and plant.rotations.shape == (30, 3, 3)
    with pytest.raises(ValueError):
        plant.step(0.0, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        plant.reset(np.eye(3))


def test_a_jittering_period_keeps_newtons_factors_and_the_plane(planar_rig):
    """The twin's period jitters by a few per cent: Newton's factors serve an h' within 25 %
    of theirs (fewer than one rebuild in two steps; one a step before), and the planar rig's
    out-of-plane x stays at round-off with them."""
    plant = Plant3D(planar_rig, rod3d=STIFF)
    dts = 0.005 * (1.0 + 0.1 * np.sin(1.7 * np.arange(600)))
    worst = 0.0
    for dt in dts:
        plant.step(float(dt), (20e3, 0.0) if plant.time_s < 1.5 else (5e3, 15e3))
        worst = max(worst, float(np.max(np.abs(plant.points_m[:, 0]))))
    assert worst < 1e-15
    assert plant.jacobians < 0.5 * len(dts)
