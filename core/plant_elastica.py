"""A second plant on PyElastica's Cosserat rod: mechanics nobody here wrote (docs/model.md,
"The Cosserat plant").

Same interface as ``core.plant.Plant`` (``step(dt, commanded_pa)``, ``theta``, ``omega``,
``points_m``, ``time_s``, ``regulator_pressures_pa``, ``grid``, ``reset``, ``settle``), so the
experiments drive either. What is PyElastica's: the rod (its own discretisation into n elements
with shear, stretch and bending; its Voronoi-point curvature), the clamp (``OneEndFixedBC``),
gravity (``GravityForces``), the damper (``AnalyticalLinearDamper``) and the explicit
position-Verlet time stepper. What is ours: the muscles' law as forcing, evaluated from the rod's
own curvature at every Voronoi point (contraction eps = d kappa on the concave side, force
F = pi r0^2 P [a (1 - eps)^2 - b] at offset d, an internal bending moment d F), and the
regulators' lag and slew (``core.plant.RegulatorState``).

World frame: PyElastica's x is our y (toward muscle 1), its y is our z (down, gravity), the arm
bends in that plane about PyElastica's z. Needs the optional extra ``.[elastica]``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from numba import njit

try:  # the optional extra: core.plants.make_plant says what to install when it is missing
    import elastica as ea
except ImportError as exc:  # pragma: no cover - exercised only where the extra is missing
    raise ImportError("the elastica plant needs PyElastica: pip install -e '.[elastica]'") from exc

from core.kinematics import Grid, make_grid
from core.models import _EPS_CAP, MuscleColumns
from core.params import RigParams
from core.plant import RegulatorState, perturbed_rig

__all__ = ["CosseratStepping", "ElasticaPlant", "settled_theta", "stable_time_step_s"]


def stable_time_step_s(rig: RigParams, n_elements: int, safety: float = 0.5) -> float:
    """The explicit stepper's step, s: the smallest of the axial wave's CFL limit
    ds / sqrt(E / rho), the bending wave's ds^2 / sqrt(B / (rho A)) and the elements' spin
    ds / sqrt(B / (rho I)) (I = A^2 / (4 pi), PyElastica's circular section), with B the
    bending stiffness plus the muscle law's own stiffness at the largest pressure
    (2 a d^2 pi r0^2 P, ~380 EJ at 30 kPa: what makes an explicit rod under this law need
    ~tens of us). The spin limit is the binding one; 30 kPa blew up at 2.6x it."""
    rod = rig.rod
    ds = rod.length_m / n_elements
    stretch = rig.plant.stretch_stiffness_scale
    axial = ds / math.sqrt(stretch * rod.youngs_modulus_pa / rod.density_kg_m3)
    muscle = max(2.0 * m.coefficient_a * m.offset_m**2 * m.area_m2 * m.force_scale * top
                 for m, top in zip(rig.muscles, rig.max_pressures_pa, strict=True))
    bend = rod.bending_stiffness_n_m2 + muscle
    bending = ds**2 / math.sqrt(bend / (rod.density_kg_m3 * rod.area_m2))
    rho_i = rod.density_kg_m3 * rod.area_m2**2 / (4.0 * math.pi)
    spin = ds / math.sqrt(bend / rho_i)
    # An element spinning against the shear stiffness: omega^2 = G A / (rho I) whatever ds
    # (Verlet is stable for omega h < 2); binding only for shear scales far above 100.
    shear_ga = rig.plant.shear_stiffness_scale * rod.youngs_modulus_pa / 3.0 * rod.area_m2
    shear = 2.0 / math.sqrt(shear_ga / rho_i)
    return safety * min(axial, bending, spin, shear)


@njit(cache=True)
def _add_muscle_torques(torque_d1: np.ndarray, kappa: np.ndarray, p_eff: np.ndarray,
                        moment_per_pa: np.ndarray, side: np.ndarray, offset: np.ndarray,
                        a: np.ndarray, b: np.ndarray, eps_limit: np.ndarray,
                        slack: bool) -> None:
    """The muscles' moment at each Voronoi point k, M_k = sum_i m_ik P_i [a_i (1 - eps)^2 - b_i]
    with eps = d_i max(side_i kappa_k, 0) (core.models.muscle_shape_factor's law, continued past
    eps_max up to its cap, or held at 0 when ``slack``), added to the d1 torques of the element
    before (-M) and after (+M) it. Compiled: in numpy this was a quarter of the plant's step
    (bench/bench_elastica.py)."""
    for k in range(kappa.shape[0]):
        moment = 0.0
        for i in range(p_eff.shape[0]):
            if p_eff[i] == 0.0:
                continue
            eps = min(max(side[i] * kappa[k], 0.0) * offset[i], eps_limit[i])
            factor = a[i] * (1.0 - eps) ** 2 - b[i]
            if slack and factor < 0.0:
                factor = 0.0
            moment += moment_per_pa[i, k] * factor * p_eff[i]
        torque_d1[k + 1] += moment
        torque_d1[k] -= moment


def assemble_simulation(rod: Any, rig: RigParams, ds: float, time_step_s: float,
                        gravity: np.ndarray, forcing: type, plant: Any) -> Any:
    """``rod`` in a finalised simulator, as both Cosserat plants build it (this one and
    core/plant_elastica3d.py): the rig's [plant] scales on its shear and stretch, the clamp at
    its first node, gravity, the muscles (``forcing``, given ``plant``) and the chain's air
    drag."""
    # PyElastica's shear matrix is diag(G A, G A, E A) in the material frame (d1, d2, d3 =
    # the tangent): the first two shear, the third stretch; the rig's [plant] scales them.
    rod.shear_matrix[0, 0, :] *= rig.plant.shear_stiffness_scale
    rod.shear_matrix[1, 1, :] *= rig.plant.shear_stiffness_scale
    rod.shear_matrix[2, 2, :] *= rig.plant.stretch_stiffness_scale
    sim = _Simulator()
    sim.append(rod)
    sim.constrain(rod).using(ea.OneEndFixedBC, constrained_position_idx=(0,),
                             constrained_director_idx=(0,))
    sim.add_forcing_to(rod).using(ea.GravityForces, acc_gravity=gravity)
    sim.add_forcing_to(rod).using(forcing, plant=plant)
    # The chain's air drag c per length: c ds per node on the translation, and on each
    # element's spin the drag moment of a segment, c ds^3 / 12 (joint damping has no
    # counterpart in PyElastica's dampers and is left out).
    c_air = rig.plant.air_damping_n_s_m2
    sim.dampen(rod).using(ea.AnalyticalLinearDamper,
                          translational_damping_constant=c_air * ds,
                          rotational_damping_constant=c_air * ds**3 / 12.0,
                          time_step=np.float64(time_step_s))
    sim.finalize()
    return sim


class _Simulator(ea.BaseSystemCollection, ea.Constraints, ea.Forcing, ea.Damping):
    """PyElastica's system collection with the modules this plant uses."""


class _MuscleMoments(ea.NoForces):
    """The muscles as an internal bending moment M(s) = sum_i side_i d_i F_i(eps_i(kappa(s)))
    at each Voronoi point, from the rod's own curvature. A moment field acts on element k as
    the difference of M across its two faces (M beyond the tip is zero; element 0 is held by
    the clamp). The muscles' axial pull (compression F of the backbone) is not applied, as in
    the chain and the paper's model (docs/model.md says why)."""

    def __init__(self, plant: ElasticaPlant) -> None:
        super().__init__()
        self.plant = plant

    def apply_torques(self, system, time: np.float64 = np.float64(0.0)) -> None:
        plant = self.plant
        # kappa[0] (material d1 component) is the in-plane curvature; with d1 = -z it is our
        # kappa = d theta / ds (checked by tests/core/test_elastica_plant.py's sign test).
        # Element k (k >= 1): + M at its proximal Voronoi point (k-1), - M at its distal one;
        # our +theta torque is a torque about -z = +d1 in the material frame.
        c = plant._law
        _add_muscle_torques(system.external_torques[0], system.kappa[0], plant._p_eff,
                            plant._moment_per_pa, c[0], c[1], c[2], c[3], c[4],
                            plant.slack_muscles)


class CosseratStepping:
    """What both Cosserat plants (this one and core/plant_elastica3d.py) do the same way once
    built: their grid, their regulators' pressures, and the stepping (``_stepper``, ``_sim``,
    ``_rod``, ``_muscles``, ``regulators`` and ``time_step_s`` are the plant's)."""

    @property
    def grid(self) -> Grid:
        return self._grid

    @property
    def regulator_pressures_pa(self) -> np.ndarray:
        return self.regulators.pressures_pa.copy()

    def step(self, dt: float, commanded_pressures_pa) -> None:
        """Advance by ``dt`` seconds: ceil(dt / time_step_s) PyElastica steps, the regulators
        integrated exactly (core.plant.lag_with_slew) and each step's muscles driven by the
        pressure at its middle, when position Verlet evaluates the forces."""
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        n_sub = max(1, math.ceil(dt / self.time_step_s - 1e-9))
        h = dt / n_sub
        regs = self.regulators
        mids = (np.arange(n_sub) + 0.5) * h
        p_eff = self._muscles.effective_pressures(regs.profile(mids, commanded_pressures_pa))
        stepper, sim, t = self._stepper, self._sim, self._time
        h64 = np.float64(h)
        for j in range(n_sub):
            self._p_eff = p_eff[j]
            t = stepper.step(sim, t, h64)
        regs.step(dt, commanded_pressures_pa)
        self._time = t
        self.time_s = float(t)
        if not np.all(np.isfinite(self._rod.position_collection)):
            raise FloatingPointError("the Cosserat rod blew up (non-finite positions)")

    def settle(self, commanded_pressures_pa, duration_s: float = 10.0, dt: float = 0.02) -> None:
        for _ in range(int(round(duration_s / dt))):
            self.step(dt, commanded_pressures_pa)


class ElasticaPlant(CosseratStepping):
    """The simulated arm as a PyElastica Cosserat rod of ``n_elements`` elements.

    ``theta`` (n,) is each element's tangent angle from the downward vertical (positive toward
    muscle 1), at the rest arc lengths of the element centres (``grid``); ``omega`` (n,) its
    rate. Deterministic, like ``core.plant.Plant``.
    """

    def __init__(self, rig: RigParams, n_elements: int | None = None, *,
                 time_step_s: float | None = None, slack_muscles: bool = False,
                 centred_clamp: bool = True) -> None:
        self.rig = rig
        # The clamp at element 0's centre (default), or at its proximal end (PyElastica's
        # usual set-up, before issue 21's second round): see ``_rod_layout``.
        self.centred_clamp = bool(centred_clamp)
        # False (default, as the chain plant): the law continues below zero past eps_max, the
        # chambers resisting over-contraction; True: the controller's clipped law (slack).
        self.slack_muscles = bool(slack_muscles)
        self.true_rig = perturbed_rig(rig)
        self.n_elements = int(n_elements or rig.grid.n_nodes)
        if self.n_elements < 4:
            raise ValueError(f"n_elements must be at least 4, got {self.n_elements}")
        self.time_step_s = float(time_step_s or stable_time_step_s(self.true_rig,
                                                                  self.n_elements))
        if not (math.isfinite(self.time_step_s) and self.time_step_s > 0):
            raise ValueError(f"time_step_s must be positive, got {self.time_step_s!r}")
        self._grid = make_grid(self.true_rig, self.n_elements)
        self.regulators = RegulatorState(rig)
        self._muscles = MuscleColumns(self.true_rig.muscles, self.true_rig.rod.length_m)
        self._ds_rod, self._s_first = self._rod_layout()
        # Arc length (from the clamp) of each element's centre and of each Voronoi point.
        self._s_elements = self._s_first + (np.arange(self.n_elements) + 0.5) * self._ds_rod
        s_voronoi = self._s_first + np.arange(1, self.n_elements) * self._ds_rod
        self._moment_per_pa = np.ascontiguousarray(self._muscles.moment_per_pa(s_voronoi))
        mc = self._muscles
        # The law's constants per muscle, flat for the compiled forcing: side, d, a, b and the
        # contraction cap (eps_max when slack; the plant's continuation cap otherwise).
        cap = mc.eps_max if self.slack_muscles else np.full_like(mc.eps_max, _EPS_CAP)
        self._law = tuple(np.ascontiguousarray(col[:, 0])
                          for col in (mc.side, mc.offset, mc.a, mc.b, cap))
        self._p_eff = np.zeros(len(rig.muscles))
        self._build()

    def _rod_layout(self) -> tuple[float, float]:
        """(element length, arc length of the rod's first node), m.

        ``OneEndFixedBC`` holds element 0's position and director, so that element is rigid
        and the rod first bends at node 1. Started at the clamp (the usual set-up), the arm's
        first ds is rigid, a first-order error at the joint that carries the largest moment:
        at 30 elements the settled tip stood 8 mm off the exact statics at 20 kPa and the gap
        shrank only as ds (docs/model.md, "The Cosserat plant"). Centred, element 0 straddles
        the clamp (its centre is the clamp, where the tangent is held: the continuum's
        boundary condition at the point where it holds), its upper half a clamped stub of
        rod, and node 1 is ds/2 below the clamp, the first cell's midpoint; the n elements
        then span [-ds/2, L], ds = L / (n - 1/2)."""
        length = self.true_rig.rod.length_m
        n = self.n_elements
        if self.centred_clamp:
            ds = length / (n - 0.5)
            return ds, -0.5 * ds
        return length / n, 0.0

    def _build(self) -> None:
        rig = self.true_rig
        rod_p = rig.rod
        n = self.n_elements
        ds = self._ds_rod
        clamp = rod_p.clamp_angle_rad
        direction = np.array([math.sin(clamp), math.cos(clamp), 0.0])
        # The area is Table 1's; PyElastica's circular section then has J = A^2 / (4 pi), not
        # Table 1's J, so the bending stiffness is set to E J below, the mass and the axial and
        # shear stiffness (E A, G A) staying the rod's.
        radius = math.sqrt(rod_p.area_m2 / math.pi)
        rod = ea.CosseratRod.straight_rod(
            n, start=self._s_first * direction, direction=direction,
            normal=np.array([0.0, 0.0, -1.0]), base_length=n * ds, base_radius=radius,
            density=rod_p.density_kg_m3,
            youngs_modulus=rod_p.youngs_modulus_pa,
            shear_modulus=rod_p.youngs_modulus_pa / 3.0,  # incompressible silicone, nu = 0.5
        )
        ej = rod_p.bending_stiffness_n_m2
        rod.bend_matrix[0, 0, :] = ej
        rod.bend_matrix[1, 1, :] = ej
        sim = assemble_simulation(rod, rig, ds, self.time_step_s,
                                  np.array([0.0, rod_p.gravity_m_s2, 0.0]), _MuscleMoments, self)
        self._sim, self._rod = sim, rod
        self._stepper = ea.PositionVerlet()
        self._time = np.float64(0.0)
        self.time_s = 0.0

    # -- the Plant interface ---------------------------------------------------------------

    @property
    def theta(self) -> np.ndarray:
        t = self._rod.tangents
        # Unwrapped along s from the clamp's angle: a tip past pi is theta > pi, as the chain
        # and the controller see it, not a 2 pi jump (arctan2 alone wraps into (-pi, pi]).
        raw = np.arctan2(t[0], t[1])
        clamp = self.true_rig.rod.clamp_angle_rad
        first = raw[0] + 2.0 * math.pi * round((clamp - raw[0]) / (2.0 * math.pi))
        return self._on_grid(np.unwrap(np.concatenate(([first], raw[1:]))))

    @property
    def omega(self) -> np.ndarray:
        # The element's spin about d1 = -z is d theta / dt (material frame, like the torques).
        return self._on_grid(self._rod.omega_collection[0].copy())

    def _on_grid(self, values: np.ndarray) -> np.ndarray:
        """Element values at the grid's segment centres (the same points when the clamp is
        at the rod's end; linear interpolation, O(ds^2), when it is centred)."""
        if not self.centred_clamp:
            return values
        return np.interp(self._grid.s_nodes, self._s_elements, values)

    @property
    def points_m(self) -> np.ndarray:
        """Node positions (n+1, 2), columns (y, z) in m, row 0 the clamp."""
        pts = self._rod.position_collection[:2].T.copy()
        if self.centred_clamp:
            pts[0] = 0.0  # the clamp (element 0's centre), not the stub's upper end
        return pts

    @property
    def curvature_per_m(self) -> np.ndarray:
        """The rod's in-plane curvature at its n-1 Voronoi points, 1/m."""
        return self._rod.kappa[0].copy()

    def reset(self, pressures_pa=None) -> None:
        """Back to the hanging rod at rest (a fresh PyElastica system)."""
        self._build()
        self.regulators.pressures_pa = (np.zeros(self.regulators.n) if pressures_pa is None
                                        else np.asarray(pressures_pa, float).copy())


def settled_theta(rig: RigParams, pressures_pa, *, settle_s: float = 3.0,
                  drag_factor: float = 3.0, centred_clamp: bool = True
                  ) -> tuple[np.ndarray, Grid]:
    """The Cosserat rod's own equilibrium at fixed pressures: theta (n,) and its grid, after
    ``settle_s`` simulated seconds from rest with the air drag raised ``drag_factor`` times
    (the equilibrium does not depend on the damping; near-critical drag settles it sooner).
    ``centred_clamp``: the rod's clamp, as ``ElasticaPlant``'s (False: PyElastica's end
    clamp, the ``elastica-endclamp`` plant)."""
    damped = rig.replace(plant=dataclasses.replace(
        rig.plant, air_damping_n_s_m2=rig.plant.air_damping_n_s_m2 * drag_factor))
    plant = ElasticaPlant(damped, centred_clamp=centred_clamp)
    plant.settle(pressures_pa, duration_s=settle_s, dt=1 / 30)
    return plant.theta, plant.grid
