"""The digital-twin plant: the arm's dynamics with what the controller's model leaves out
(docs/model.md, "Plant").

A planar chain of n rigid segments (the statics' grid) with
- translational and rotational inertia of every segment (rho A dominates rho J by ~1e4),
- the joint moments of ``RodModel.residual`` (bending stiffness, the muscle law, gravity), so its
  equilibria are exactly the statics' ones,
- viscous joint damping and air drag,
- each regulator's first-order pressure lag and slew limit (the QB3s).

Equations of motion in the segment angles theta (n,):
    M(theta) theta'' = -D R(theta, P) - C theta' - ds^2 (W o sin(theta_k - theta_j)) theta'^2
with D the first difference (joint i's moment acts on segments i-1 and i). Stepped by backward
Euler with Newton iterations: the muscle law's stiffness would need ~40 us steps explicitly.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from core.kinematics import Grid, centreline
from core.models import RodModel
from core.params import RigParams

__all__ = ["Plant", "RegulatorState", "perturbed_rig"]


def perturbed_rig(rig: RigParams) -> RigParams:
    """The rig the plant really is: the rig file's plant.* scales applied (E, muscle force,
    clamp angle). The controller keeps the unperturbed model."""
    pp = rig.plant
    rod = dataclasses.replace(
        rig.rod,
        youngs_modulus_pa=rig.rod.youngs_modulus_pa * pp.youngs_modulus_scale,
        clamp_angle_rad=rig.rod.clamp_angle_rad + pp.clamp_angle_offset_rad,
    )
    muscles = tuple(
        dataclasses.replace(m, force_scale=m.force_scale * pp.muscle_force_scale)
        for m in rig.muscles
    )
    return rig.replace(rod=rod, muscles=muscles)


class RegulatorState:
    """Two QB3 regulators: first-order lag toward the setpoint, slew-rate limited."""

    def __init__(self, rig: RigParams) -> None:
        self.params = rig.regulator
        self.max_pa = np.minimum(np.array([m.max_pressure_pa for m in rig.muscles]),
                                 rig.regulator.max_pressure_pa)
        self.pressures_pa = np.zeros(2)

    def step(self, dt: float, commanded_pa) -> np.ndarray:
        decay = math.exp(-dt / self.params.time_constant_s)
        max_change = self.params.slew_rate_pa_s * dt
        out = np.empty(2)
        # Two channels in plain floats: numpy's per-call overhead dominated the plant's step.
        for i in range(2):
            cmd = float(commanded_pa[i])
            target = min(max(cmd, 0.0), self.max_pa[i]) if cmd == cmd else 0.0
            p = float(self.pressures_pa[i])
            lagged = target + (p - target) * decay
            out[i] = p + min(max(lagged - p, -max_change), max_change)
        self.pressures_pa = out
        return out


class Plant:
    """The simulated arm. ``step(dt, commanded_pressures_pa)`` advances it; ``theta`` and
    ``omega`` (n,) are its state, ``time_s`` its clock. Deterministic: it draws nothing random
    (noise belongs to the sensors: the board and the camera)."""

    def __init__(self, rig: RigParams, n_nodes: int | None = None) -> None:
        self.rig = rig
        self.true_rig = perturbed_rig(rig)
        # The plant keeps the muscle law beyond eps_max (core.models.muscle_shape_factor).
        self.model = RodModel(self.true_rig, n_nodes, slack_muscles=False)
        grid = self.model.grid
        n = grid.n
        self.regulators = RegulatorState(rig)
        self.theta = np.full(n, self.true_rig.rod.clamp_angle_rad)
        self.omega = np.zeros(n)
        self.time_s = 0.0
        m = self.model.segment_mass_kg
        idx = np.arange(n)
        # W_kj = sum_l m c_lk c_lj with c_lk = 1 (k < l), 1/2 (k = l): the segment centres
        # beyond both k and j, each segment's own centre half a segment past its joint.
        w = m * (n - 1 - np.maximum.outer(idx, idx) + 0.5)
        w[idx, idx] = m * (n - 1 - idx + 0.25)
        self._w = w * grid.ds**2
        rod = self.true_rig.rod
        inertia = m * grid.ds**2 / 12.0 + rod.density_kg_m3 * rod.second_moment_m4 * grid.ds
        self._inertia_diag = np.diag(np.full(n, inertia))
        # Segment k gets -tau_k + tau_{k+1} from the joint moments tau: the matrix I - E_+.
        self._dt = np.eye(n) - np.eye(n, k=1)
        self._c_joint = self.true_rig.plant.joint_damping_n_m_s * (self._dt @ self._dt.T)
        # Linear drag per unit length on every segment centre: C = (c ds / m) M_trans.
        self._air = self.true_rig.plant.air_damping_n_s_m2 * grid.ds / m
        self.substeps_halved = 0

    @property
    def grid(self) -> Grid:
        return self.model.grid

    @property
    def regulator_pressures_pa(self) -> np.ndarray:
        """The pressures in the muscles now (what the QB3 sensors measure, before noise)."""
        return self.regulators.pressures_pa.copy()

    @property
    def points_m(self) -> np.ndarray:
        return centreline(self.grid, self.theta)

    def reset(self, theta: np.ndarray | None = None, pressures_pa=None) -> None:
        n = self.grid.n
        self.theta = (np.full(n, self.true_rig.rod.clamp_angle_rad) if theta is None
                      else np.asarray(theta, float).copy())
        self.omega = np.zeros(n)
        self.regulators.pressures_pa = (np.zeros(2) if pressures_pa is None
                                        else np.asarray(pressures_pa, float).copy())
        self.time_s = 0.0

    def _forces(self, th: np.ndarray, om: np.ndarray, p: np.ndarray):
        diff = th[:, None] - th[None, :]
        m_trans = self._w * np.cos(diff)
        mass = m_trans + self._inertia_diag
        force = -(self._dt @ self.model.residual(th, p)) - (self._w * np.sin(diff)) @ (om * om)
        damping = self._c_joint + self._air * m_trans
        return mass, force - damping @ om, damping

    def _substep(self, h: float, depth: int = 0) -> None:
        """Backward Euler: solve M (w+ - w) = h F(theta + h w+, w+) for w+ by Newton, with the
        stiff joint moments' Jacobian and the damping in the iteration matrix. Where Newton does
        not converge (a kink of the muscle law crossed), the step is halved."""
        th0, om0 = self.theta, self.omega
        p = self.regulators.pressures_pa
        om = om0.copy()
        converged = False
        for _ in range(6):
            th = th0 + h * om
            mass, force, damping = self._forces(th, om, p)
            g = mass @ (om - om0) - h * force
            stiffness = -(self._dt @ self.model.residual_jacobian(th, p))
            delta = np.linalg.solve(mass + h * damping - h * h * stiffness, g)
            om = om - delta
            # Converged when the update moves theta by less than 1e-8 rad over the step.
            if np.max(np.abs(delta)) * h < 1e-8:
                converged = True
                break
        if not converged and depth < 4:
            self.substeps_halved += 1
            self._substep(h / 2, depth + 1)
            self._substep(h / 2, depth + 1)
            return
        self.omega = om
        self.theta = th0 + h * om

    def step(self, dt: float, commanded_pressures_pa) -> None:
        """Advance by ``dt`` seconds with the regulators driven toward the commanded pressures."""
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        n_sub = max(1, int(np.ceil(dt / self.rig.plant.max_step_s - 1e-9)))
        h = dt / n_sub
        for _ in range(n_sub):
            self.regulators.step(h, commanded_pressures_pa)
            self._substep(h)
            self.time_s += h

    def settle(self, commanded_pressures_pa, duration_s: float = 10.0, dt: float = 0.02) -> None:
        """Run with fixed commands for ``duration_s``."""
        for _ in range(int(round(duration_s / dt))):
            self.step(dt, commanded_pressures_pa)
