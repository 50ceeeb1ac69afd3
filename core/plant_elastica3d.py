"""The independent judge in 3D: PyElastica's Cosserat rod with N muscles around the backbone
(issue 38; docs/model.md, "The Cosserat plant in 3D").

What is PyElastica's, as in the planar plant (core/plant_elastica.py): the rod (n elements,
shear, stretch, bending about both axes and twist; its Voronoi-point curvature vector), the
clamp (``OneEndFixedBC``, centred on element 0 as issue 21 found), gravity, the damper and the
position-Verlet stepper. What is ours: the muscles (core/rod3d.py's law, applied from the rod's
own curvature vector at every Voronoi point: muscle j at angle phi_j and radius d_j, its
contraction from kappa projected on its bend direction n_j with the lean of a twisted fibre,
its tension by the planar law, its couple F_j d_j (a_j n_j - b_j e_3) / lambda_j as an internal
torque) and the regulators (core.plant.RegulatorState).

Frames: the rod is built in the 3D model's world frame (core/rod3d.py: z down, gravity +z, y
toward the planar rig's muscle 1), the material frame d1 = x, d2 = y, d3 = the tangent at rest,
so PyElastica's director Q_k (rows d1, d2, d3) is R_k^T, body axes and curvature components are
rod3d's, and ``rotations`` (R_k = Q_k^T) on the model's grid are what core/controller3d.py
takes. Needs the optional extra ``.[elastica]``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numba import njit

try:  # the optional extra, as core/plant_elastica.py
    import elastica as ea
except ImportError as exc:  # pragma: no cover - exercised only where the extra is missing
    raise ImportError("the elastica plant needs PyElastica: pip install -e '.[elastica]'") from exc

from core.kinematics import make_grid
from core.models import _EPS_CAP, MuscleColumns
from core.params import RigParams
from core.plant import RegulatorState, perturbed_rig
from core.plant_elastica import CosseratStepping, assemble_simulation
from core.rod3d import (
    MuscleLayout3D,
    Rod3DParams,
    hat,
    planar_rotations,
    slerp_profile,
)

__all__ = ["ElasticaPlant3D", "stable_time_step_3d_s", "settled_rotations"]


def stable_time_step_3d_s(rig: RigParams, layout: MuscleLayout3D, n_elements: int,
                          safety: float = 0.5) -> float:
    """core.plant_elastica.stable_time_step_s's limits (axial wave, bending wave, element
    spin, shear spin) with the muscles' bending stiffness of the ring. A muscle stiffens the
    bend only while it is contracted (kappa . n_j > 0), so the stiffest set is the muscles
    within one open half-plane of bend directions, at their largest pressures:
    max over psi of lambda_max(sum_{j: cos(phi_j - psi) > 0} c_j n_j n_j^T), c_j =
    2 a d_j^2 pi r0^2 P_max,j. One muscle or the planar pair: c (the planar step); 3 at
    120 deg: 1.5 c (two neighbours, bent between them); 4 at 90 deg: c."""
    rod = rig.rod
    ds = rod.length_m / n_elements
    axial = ds / math.sqrt(rig.plant.stretch_stiffness_scale * rod.youngs_modulus_pa
                           / rod.density_kg_m3)
    dirs = layout.bend_directions
    c = np.array([2.0 * m.coefficient_a * d**2 * m.area_m2 * m.force_scale * top
                  for m, d, top in zip(rig.muscles, layout.offsets_m, rig.max_pressures_pa,
                                       strict=True)])
    angles = np.array(layout.angles_rad)
    muscle = 0.0
    for psi in np.linspace(0.0, 2.0 * math.pi, 721):
        on = np.cos(angles - psi) > 1e-9
        if on.any():
            k = np.einsum("j,ja,jb->ab", c[on], dirs[on], dirs[on])
            muscle = max(muscle, float(np.linalg.eigvalsh(k)[-1]))
    bend = rod.bending_stiffness_n_m2 + muscle
    bending = ds**2 / math.sqrt(bend / (rod.density_kg_m3 * rod.area_m2))
    rho_i = rod.density_kg_m3 * rod.area_m2**2 / (4.0 * math.pi)
    spin = ds / math.sqrt(bend / rho_i)
    shear_ga = rig.plant.shear_stiffness_scale * rod.youngs_modulus_pa / 3.0 * rod.area_m2
    shear = 2.0 / math.sqrt(shear_ga / rho_i)
    return safety * min(axial, bending, spin, shear)


@njit(cache=True)
def _rotate(u0: float, u1: float, u2: float, v: np.ndarray, out: np.ndarray) -> None:
    """out = exp(u^) v (Rodrigues)."""
    th = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    if th < 1e-9:
        a, b = 1.0, 0.5
    else:
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
    c0 = u1 * v[2] - u2 * v[1]
    c1 = u2 * v[0] - u0 * v[2]
    c2 = u0 * v[1] - u1 * v[0]
    out[0] = v[0] + a * c0 + b * (u1 * c2 - u2 * c1)
    out[1] = v[1] + a * c1 + b * (u2 * c0 - u0 * c2)
    out[2] = v[2] + a * c2 + b * (u0 * c1 - u1 * c0)


@njit(cache=True)
def _add_muscle_couples(torques: np.ndarray, kappa: np.ndarray, voronoi: np.ndarray,
                        p_eff: np.ndarray, force_per_pa: np.ndarray, dirs: np.ndarray,
                        offset: np.ndarray, a: np.ndarray, b: np.ndarray,
                        eps_limit: np.ndarray, slack: bool) -> None:
    """The muscles' couple at each Voronoi point k (between elements k and k+1), in the frame
    midway between the two (R_k exp(u/2), u = kappa_k l_k), as core/rod3d.py's
    ``actuator_matrix``: for muscle j, proj = kappa . n_j, a_j = 1 - d_j proj,
    b_j = d_j kappa_3, lambda_j = sqrt(a_j^2 + b_j^2), eps_j = min(max(1 - lambda_j, 0), cap),
    F_j = force_per_pa P_j [A (1 - eps)^2 - B] and M = sum_j F_j d_j (a_j n_j - b_j e_3) /
    lambda_j. M acts on the part beyond k: + M on element k+1 (carried into its frame,
    exp(-u/2) M) and - M on element k (exp(u/2) M), a pair of equal and opposite world
    couples, so the muscles add no net moment to the rod. Compiled, as the planar plant's."""
    m = np.zeros(3)
    tmp = np.zeros(3)
    for k in range(kappa.shape[1]):
        k0, k1, k2 = kappa[0, k], kappa[1, k], kappa[2, k]
        m[0] = 0.0
        m[1] = 0.0
        m[2] = 0.0
        active = False
        for j in range(p_eff.shape[0]):
            if p_eff[j] == 0.0:
                continue
            d = offset[j]
            x = d * (k0 * dirs[j, 0] + k1 * dirs[j, 1])
            aj = 1.0 - x
            bj = d * k2
            lam = math.sqrt(aj * aj + bj * bj)
            # 1 - lambda as (1 - lambda^2) / (1 + lambda): its digits when small.
            eps = min(max((2.0 * x - x * x - bj * bj) / (1.0 + lam), 0.0), eps_limit[j])
            factor = a[j] * (1.0 - eps) ** 2 - b[j]
            if slack and factor < 0.0:
                factor = 0.0
            f = force_per_pa[j, k] * factor * p_eff[j] * d / lam
            m[0] += f * aj * dirs[j, 0]
            m[1] += f * aj * dirs[j, 1]
            m[2] -= f * bj
            active = True
        if not active:
            continue
        h = 0.5 * voronoi[k]
        _rotate(-h * k0, -h * k1, -h * k2, m, tmp)
        torques[0, k + 1] += tmp[0]
        torques[1, k + 1] += tmp[1]
        torques[2, k + 1] += tmp[2]
        _rotate(h * k0, h * k1, h * k2, m, tmp)
        torques[0, k] -= tmp[0]
        torques[1, k] -= tmp[1]
        torques[2, k] -= tmp[2]


class _MuscleCouples(ea.NoForces):
    """The muscles as internal couples from the rod's own curvature (``_add_muscle_couples``).
    Their axial pull on the backbone is not applied, as in the planar plant and the model."""

    def __init__(self, plant: ElasticaPlant3D) -> None:
        super().__init__()
        self.plant = plant

    def apply_torques(self, system, time: np.float64 = np.float64(0.0)) -> None:
        pl = self.plant
        c = pl._law
        # PyElastica's kappa is -log(Q_{k+1} Q_k^T) / l in the material frame, which is
        # log(R_k^T R_{k+1}) / l: rod3d's kappa (tests/core/test_plant_elastica3d.py checks).
        _add_muscle_couples(system.external_torques, system.kappa,
                            system.rest_voronoi_lengths, pl._p_eff, pl._force_per_pa,
                            c[0], c[1], c[2], c[3], c[4], pl.slack_muscles)


class ElasticaPlant3D(CosseratStepping):
    """PyElastica's rod with the muscles of ``layout`` around it.

    ``rotations`` (n, 3, 3) body-to-world frames and ``omega`` (n, 3) body angular velocities
    at the centres of ``grid``'s segments (the model's grid: what core/controller3d.py takes),
    ``points_m`` (n+1, 3) the rod's nodes (x, y, z), row 0 the clamp. Deterministic.
    ``rod3d``: the twist and second bending stiffness, as core/rod3d.py's (G J_t, EJ_2)."""

    def __init__(self, rig: RigParams, layout: MuscleLayout3D | None = None,
                 n_elements: int | None = None, *, rod3d: Rod3DParams | None = None,
                 time_step_s: float | None = None, slack_muscles: bool = False) -> None:
        self.rig = rig
        self.layout = layout or MuscleLayout3D.from_rig(rig)
        if self.layout.n != rig.n_muscles:
            raise ValueError(f"layout has {self.layout.n} muscles, the rig {rig.n_muscles}")
        self.rod3d = rod3d or Rod3DParams()
        self.slack_muscles = bool(slack_muscles)
        self.true_rig = perturbed_rig(rig)
        self.n_elements = int(n_elements or rig.grid.n_nodes)
        if self.n_elements < 4:
            raise ValueError(f"n_elements must be at least 4, got {self.n_elements}")
        self.time_step_s = float(time_step_s or stable_time_step_3d_s(
            self.true_rig, self.layout, self.n_elements))
        if not (math.isfinite(self.time_step_s) and self.time_step_s > 0):
            raise ValueError(f"time_step_s must be positive, got {self.time_step_s!r}")
        self._grid = make_grid(self.true_rig, self.n_elements)
        self.regulators = RegulatorState(rig)
        self._muscles = mc = MuscleColumns(self.true_rig.muscles, self.true_rig.rod.length_m)
        # The centred clamp (core/plant_elastica.py, ``_rod_layout``): element 0 straddles the
        # clamp, the n elements span [-ds/2, L].
        length = self.true_rig.rod.length_m
        self._ds_rod = length / (self.n_elements - 0.5)
        self._s_first = -0.5 * self._ds_rod
        self._s_elements = self._s_first + (np.arange(self.n_elements) + 0.5) * self._ds_rod
        s_voronoi = self._s_first + np.arange(1, self.n_elements) * self._ds_rod
        # pi r0^2 x force scale on each muscle's span, N/Pa, (N, n-1); the offset d_j is the
        # layout's (a ring's muscles sit where the layout says, not at the rig's offset).
        self._force_per_pa = np.ascontiguousarray(mc.force_per_pa * mc.span(s_voronoi))
        cap = mc.eps_max if self.slack_muscles else np.full_like(mc.eps_max, _EPS_CAP)
        self._law = (np.ascontiguousarray(self.layout.bend_directions),
                     np.array(self.layout.offsets_m, float),
                     np.ascontiguousarray(mc.a[:, 0]), np.ascontiguousarray(mc.b[:, 0]),
                     np.ascontiguousarray(cap[:, 0]))
        self._p_eff = np.zeros(rig.n_muscles)
        # The clamp's frame, core/rod3d.py's (its planar clamp angle turns about x).
        self.clamp_rotation = planar_rotations(self.true_rig.rod.clamp_angle_rad)
        self._build()

    def _build(self) -> None:
        rig = self.true_rig
        rod_p = rig.rod
        n = self.n_elements
        ds = self._ds_rod
        r_c = self.clamp_rotation
        direction = r_c[:, 2].copy()
        radius = math.sqrt(rod_p.area_m2 / math.pi)
        shear_modulus = rod_p.youngs_modulus_pa / (2.0 * (1.0 + self.rod3d.poisson_ratio))
        rod = ea.CosseratRod.straight_rod(
            n, start=self._s_first * direction, direction=direction,
            normal=r_c[:, 0].copy(), base_length=n * ds, base_radius=radius,
            density=rod_p.density_kg_m3, youngs_modulus=rod_p.youngs_modulus_pa,
            shear_modulus=shear_modulus)
        # As the planar plant: Table 1's E J (not the circle's), here about both axes (the
        # second scaled by rod3d's ratio), and core/rod3d.py's G J_t about the tangent.
        ej = rod_p.bending_stiffness_n_m2
        rod.bend_matrix[0, 0, :] = ej
        rod.bend_matrix[1, 1, :] = ej * self.rod3d.second_moment_ratio
        rod.bend_matrix[2, 2, :] = (shear_modulus * self.rod3d.torsion_factor
                                    * rod_p.second_moment_m4)
        sim = assemble_simulation(rod, rig, ds, self.time_step_s,
                                  np.array([0.0, 0.0, rod_p.gravity_m_s2]), _MuscleCouples, self)
        self._sim, self._rod = sim, rod
        self._stepper = ea.PositionVerlet()
        self._time = np.float64(0.0)
        self.time_s = 0.0

    # -- the shape -------------------------------------------------------------------------

    @property
    def director_rotations(self) -> np.ndarray:
        """(n, 3, 3) each element's director frame as a rotation, R = Q^T."""
        return np.transpose(self._rod.director_collection, (2, 1, 0)).copy()

    @property
    def element_rotations(self) -> np.ndarray:
        """(n, 3, 3) each element's frame with its third axis on the centreline's tangent
        (x_{k+1} - x_k), at arc lengths ``element_s_m``: the director frame turned by the
        smallest rotation that takes d3 onto the tangent. The shear angle between the two
        is the Cosserat rod's and the Kirchhoff model has none; the planar plant's theta is
        the tangent's (0.0026 rad from d3's at 10 kPa with shear x 100), and so is what a
        camera sees. On a planar shape this is R_x(-theta) with the planar plant's theta."""
        r = self.director_rotations
        d3 = r[:, :, 2]
        t = self._rod.tangents.T
        v = np.cross(d3, t)
        c = np.sum(d3 * t, axis=-1)
        k = hat(v)
        turn = np.eye(3) + k + (k @ k) / (1.0 + c)[:, None, None]
        return turn @ r

    @property
    def element_s_m(self) -> np.ndarray:
        return self._s_elements.copy()

    @property
    def rotations(self) -> np.ndarray:
        """(n, 3, 3) the frames at the grid's segment centres, by geodesic interpolation
        between the elements' (O(ds^2), as the planar plant's theta)."""
        return slerp_profile(self._s_elements, self.element_rotations, self._grid.s_nodes)

    @property
    def omega(self) -> np.ndarray:
        """(n, 3) body angular velocity at the grid's centres: the elements' (material
        frame), interpolated linearly (neighbouring frames differ by ~0.1 rad)."""
        w = self._rod.omega_collection
        return np.stack([np.interp(self._grid.s_nodes, self._s_elements, w[a])
                         for a in range(3)], axis=-1)

    @property
    def points_m(self) -> np.ndarray:
        """(n+1, 3) node positions (x, y, z), m, row 0 the clamp (element 0's centre)."""
        pts = self._rod.position_collection.T.copy()
        pts[0] = 0.0
        return pts

    @property
    def curvature_per_m(self) -> np.ndarray:
        """(n-1, 3) the rod's curvature vector at its Voronoi points (body frame), 1/m."""
        return self._rod.kappa.T.copy()

    # -- time ------------------------------------------------------------------------------
    def reset(self, pressures_pa=None) -> None:
        """Back to the hanging rod at rest (a fresh PyElastica system)."""
        if pressures_pa is not None and np.shape(pressures_pa) != (self.regulators.n,):
            raise ValueError(f"need {self.regulators.n} regulator pressures, got "
                             f"{pressures_pa!r}")
        self._build()
        self.regulators.pressures_pa = (np.zeros(self.regulators.n) if pressures_pa is None
                                        else np.asarray(pressures_pa, float).copy())

    def step(self, dt: float, commanded_pressures_pa) -> None:
        """Advance by ``dt`` seconds, as ElasticaPlant.step, after checking the command has
        one pressure per regulator."""
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        cmd = np.asarray(commanded_pressures_pa, float)
        if cmd.shape != (self.regulators.n,):
            raise ValueError(f"need {self.regulators.n} commanded pressures, got "
                             f"{commanded_pressures_pa!r}")
        super().step(dt, cmd)


def settled_rotations(rig: RigParams, layout: MuscleLayout3D, pressures_pa, *,
                      settle_s: float = 3.0, drag_factor: float = 3.0,
                      rod3d: Rod3DParams | None = None) -> ElasticaPlant3D:
    """The rod after ``settle_s`` simulated seconds at fixed pressures from rest, the air drag
    raised ``drag_factor`` times (the equilibrium does not depend on it), as
    core.plant_elastica.settled_theta; returns the plant (its rotations, points)."""
    damped = rig.replace(plant=dataclasses.replace(
        rig.plant, air_damping_n_s_m2=rig.plant.air_damping_n_s_m2 * drag_factor))
    plant = ElasticaPlant3D(damped, layout, rod3d=rod3d)
    plant.settle(pressures_pa, duration_s=settle_s, dt=1 / 30)
    return plant
