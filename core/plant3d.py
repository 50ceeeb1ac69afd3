"""The digital twin's plant in three dimensions: the planar chain plant (core/plant.py) with
rotations (issue 38; docs/model.md, "The 3D chain twin").

A chain of n rigid segments on ``Rod3DModel``'s grid, segment k's rotation R_k (body -> world,
rod3d's frames: z down, the clamp at the origin), its world angular velocity w_k (``omega``
is its body-frame R_k^T w_k), with
- the segments' translational inertia (mass m = rho A ds at each centre) and rotational inertia
  (body diag(m ds^2/12 + rho J_1 ds, m ds^2/12 + rho J_2 ds, rho (J_1 + J_2) ds)),
- the joint moments of ``Rod3DModel.residual`` of ``perturbed_rig(rig)`` with the plants'
  muscle law (``slack_muscles=False``): bending, twist, the muscles and the weight, so its
  equilibria are exactly ``Statics3D(perturbed_rig(rig), layout, slack_muscles=False)``'s,
- viscous joint damping (``plant.joint_damping_n_m_s`` on the relative angular velocity of the
  two segments at each joint, all three components) and linear air drag on every segment centre
  (``plant.air_damping_n_s_m2`` per length), as the planar plant,
- each regulator's lag and slew (``RegulatorState``, integrated exactly).

Equations of motion (d'Alembert over the segments' virtual turns dphi_k, world frame):

    M(R) w' = F(R, w),  M = ds^2 (W_kj hat(t_k)^T hat(t_j))_kj + blockdiag(R_k I_b R_k^T)
    F_k = -(R_k r_k - R_{k+1} r_{k+1}) - ds^2 t_k x sum_j W_kj w_j x (w_j x t_j)
          - w_k x I_k w_k - (C_joint w)_k - (c_air ds / m) (M_trans w)_k

with t_k = R_k e_3 the tangents, W_kj the planar plant's weights (the segment centres beyond
both k and j), r the residual at the joints (segment i's frame) and R_n r_n = 0 past the tip. On
a planar shape (R = R_x(-theta), w = -theta' e_1) it is the planar plant's equation term for
term: hat(t_k)^T hat(t_j) restricted to e_1 is cos(theta_k - theta_j), the centrifugal term
W sin(theta_k - theta_j) theta_j'^2.

Time stepping: variable-step BDF2 (backward Euler after a reset or a jump in the step
length), as the planar plant, on SO(3) in the chart R = exp(psi) R_n at the last state:
psi_{n-1} = log(R_{n-1} R_n^T), psi^ = -r^2 psi_{n-1} / (1 + 2r), and

    psi+ = psi^ + h' (w+ - psi^ x w+ / 2),  R+ = exp(psi+) R_n,
    M(R+) (w+ - w^) = h' F(R+, w+)

(psi' = J_l(psi)^{-1} w = w - psi x w / 2 + O(psi^2): second order). Newton on w+ with the
matrix M + h' (C_joint + c_air M_trans + the inertial, drag and centrifugal terms' dependence
on R and w) + h'^2 K, K the joint moments' stiffness carried to the segments' turns: rod3d's
residual Jacobian in the joints' turns, built here in well under a millisecond instead of the
~5 ms of ``Rod3DModel.residual_jacobian`` (central differences over all 6n turns) from its
structure: a turn of joint j changes the curvature of joint j alone, so the elastic and muscle
part is block-diagonal (3 x 3 blocks by central differences, all joints at once: 6 batched
evaluations), and the weight's part is analytic (``joint_stiffness``; a test checks it against
``residual_jacobian``). LAPACK dgetrf/dgetrs on the 3n x 3n system; the LU factors are kept
over steps (at most 20 ms of simulated time, for an h' within 25 % of theirs) while Newton
contracts by 0.3 or better, so a step of a held or slowly moving arm costs one residual and one
back-substitution.
Newton stops when the segments' turns are known to 1e-6 rad (the planar plant's criterion, the
last step's contraction rate standing in for the first update's); a step whose Newton does not
converge (a kink of the muscle law crossed) is halved, up to 4 times.

What it leaves out, and why:
- Newton's matrix leaves out the centrifugal term's and the rotational inertia's dependence on
  the shape and the gyroscopic term (second order in w, or ~1e-4 of the translational terms),
  and kept factors are up to 20 ms old: Newton is linear rather than quadratic in a fast swing
  (1.4-1.7 iterations a 5 ms step, bench/bench_plant3d.py); the equations keep every term, so
  this costs iterations, not accuracy.
- No error control of the sub-steps (the planar plant's): a period is cut into
  ceil(dt / plant.max_step_s) equal sub-steps (one at 5 ms and 33 ms, two at 50 ms). At 33 ms
  the first second of a 0 -> 20 kPa swing is 19 mm off the 5 ms run at the tip, as the planar
  plant at 1/30 s is 18 mm off its 1 ms run; the equilibria are exact at any dt.
- As the planar plant and the 3D statics: no shear or extension (Kirchhoff), one tension per
  joint, the muscles' own inertia and their axial pull on the backbone.
- The segments' axial spin inertia rho (J_1 + J_2) ds is the section's polar moment (its
  share of the dynamics is ~1e-4 of the translational); the torsion modes (from ~80 Hz on the
  round backbone) are far above the loop's and BDF2 damps them (L-stable).
- Nothing holds the planar rig's curls in their plane but symmetry: on the round backbone they
  are saddles (docs/model.md), and the plant leaves them from round-off, as the 3D PyElastica
  judge does.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg.lapack import dgetrf, dgetrs

from core.kinematics import Grid
from core.params import RigParams
from core.plant import RegulatorState, chain_w, perturbed_rig
from core.rod3d import (
    MuscleLayout3D,
    Rod3DModel,
    Rod3DParams,
    hat,
    left_jacobian_inverse,
    so3_exp,
    so3_log,
)

__all__ = ["Plant3D"]

# Newton stops when every segment's turn is known to this, rad (the planar plant's).
_NEWTON_TOL_RAD = 1e-6
_MAX_NEWTON = 10
# Variable-step BDF2 is zero-stable for step ratios below 1 + sqrt 2; beyond this ratio (or
# below its inverse) a step restarts with backward Euler.
_MAX_RATIO = 2.0
# Newton's LU factors are reused for at most this long (s of simulated time), and rebuilt
# when an update shrinks by less than _SLOW_RATE. Older factors let the planar rig's
# out-of-plane components, round-off that the max-norm of the updates cannot see, grow by
# up to 1e3 a step in a swing (measured: factors kept 20 steps at 2 ms, or 3 at 33 ms).
_MAX_AGE_S = 0.02
_SLOW_RATE = 0.3
# Kept factors serve an h' within this fraction of theirs (a loop whose period jitters by a
# few per cent would otherwise rebuild them every step; their contraction rate is checked).
_HE_SPREAD = 0.25
# The rate assumed for kept factors' first update at least (their last step's may have been
# a fresh Jacobian's quadratic tail, too good to carry over).
_RATE_FLOOR = 0.01
_FD_STEP = 1e-6  # rad, the elastic blocks' central differences (as residual_jacobian)


def _extrapolate(states: list[tuple[np.ndarray, float]], t: float) -> np.ndarray:
    """W at time t by the Lagrange polynomial through the (W, t) states."""
    out = np.zeros_like(states[0][0])
    for i, (w, ti) in enumerate(states):
        c = 1.0
        for j, (_, tj) in enumerate(states):
            if j != i:
                c *= (t - tj) / (ti - tj)
        out += c * w
    return out


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (3): np.cross's argument handling costs more than the
    product on (n, 3) arrays."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


class Plant3D:
    """The simulated arm in 3D. ``step(dt, commanded_pressures_pa)`` advances it;
    ``rotations`` (n, 3, 3) and ``omega`` (n, 3, body frame) are its state, ``time_s`` its
    clock. Deterministic: it draws nothing random."""

    def __init__(self, rig: RigParams, layout: MuscleLayout3D | None = None,
                 n_nodes: int | None = None, *, rod3d: Rod3DParams | None = None) -> None:
        self.rig = rig
        self.true_rig = perturbed_rig(rig)
        self.model = Rod3DModel(self.true_rig, layout, n_nodes, rod3d=rod3d,
                                slack_muscles=False)
        self.layout = self.model.layout
        grid = self.model.grid
        n = grid.n
        self.regulators = RegulatorState(rig)
        m = self.model.segment_mass_kg
        # The planar plant's W (core/plant.py), times ds^2.
        self._w = chain_w(m, n, grid.ds)
        rod = self.true_rig.rod
        j1 = rod.second_moment_m4
        j2 = j1 * self.model.rod3d.second_moment_ratio
        tr = m * grid.ds**2 / 12.0
        self._inertia_body = np.diag([tr + rod.density_kg_m3 * j1 * grid.ds,
                                      tr + rod.density_kg_m3 * j2 * grid.ds,
                                      rod.density_kg_m3 * (j1 + j2) * grid.ds])
        self._inertia_diag = np.diag(self._inertia_body).copy()
        self._c_joint = self.true_rig.plant.joint_damping_n_m_s
        self._air = self.true_rig.plant.air_damping_n_s_m2 * grid.ds / m
        self._gds = rod.gravity_m_s2 * grid.ds * self.model.mass_beyond  # (n,)
        self._ez_hat = hat(np.array([0.0, 0.0, 1.0]))
        # Joint damping on the relative rates W_i - W_{i-1}: c D^T D with D the first
        # difference (the clamp at rest), as a (3n, 3n) matrix.
        d = np.eye(n) - np.eye(n, k=-1)
        self._damp = np.kron(self._c_joint * (d.T @ d), np.eye(3))
        self.substeps_halved = 0
        self.newton_iterations = 0
        self.jacobians = 0
        self.reset()

    # -- state -----------------------------------------------------------------------------
    @property
    def grid(self) -> Grid:
        return self.model.grid

    @property
    def rotations(self) -> np.ndarray:
        return self._rot.copy()

    @property
    def omega(self) -> np.ndarray:
        """(n, 3) each segment's angular velocity in its body frame, rad/s."""
        return np.einsum("kba,kb->ka", self._rot, self._om)

    @property
    def omega_world(self) -> np.ndarray:
        return self._om.copy()

    @property
    def points_m(self) -> np.ndarray:
        return self.model.centreline(self._rot)

    @property
    def tip_m(self) -> np.ndarray:
        return self.points_m[-1]

    @property
    def regulator_pressures_pa(self) -> np.ndarray:
        return self.regulators.pressures_pa.copy()

    def kinetic_energy_j(self) -> float:
        """1/2 W^T M(R) W, J: the segments' translational and rotational kinetic energy."""
        om = self._om
        mv = self._mass_times(self._rot[:, :, 2], om) + self._inertia_times(self._rot, om)
        return 0.5 * float(np.sum(om * mv))

    def energy_j(self) -> float:
        """Kinetic plus the model's energy (bending, twist, muscles' work potential, weight)
        at the regulators' pressures now, J: with constant pressures it can only fall
        (damping, drag and BDF2's own dissipation)."""
        return self.kinetic_energy_j() + float(
            self.model.energy(self._rot, self.regulators.pressures_pa))

    def reset(self, rotations: np.ndarray | None = None, pressures_pa=None) -> None:
        n = self.grid.n
        if rotations is None:
            rot = np.broadcast_to(self.model.clamp_rotation, (n, 3, 3)).copy()
        else:
            rot = np.array(rotations, dtype=float)
            if rot.shape != (n, 3, 3) or not np.all(np.isfinite(rot)):
                raise ValueError(f"rotations must be ({n}, 3, 3) finite, got {rot.shape}")
        self._rot = rot
        self._om = np.zeros((n, 3))
        self.regulators.pressures_pa = (np.zeros(self.regulators.n) if pressures_pa is None
                                        else np.asarray(pressures_pa, float).copy())
        self.time_s = 0.0
        self._history: tuple[np.ndarray, np.ndarray, float] | None = None
        self._older: list[tuple[np.ndarray, float]] = []  # (W, t) before the history's
        self._rate = 1.0  # the kept factors' last contraction rate
        # Newton's LU factors, kept across steps while they serve: (lu, piv, h', steps used).
        self._factor: tuple | None = None

    # -- the joint moments' stiffness ------------------------------------------------------
    def joint_stiffness(self, rotations: np.ndarray, pressures_pa: np.ndarray) -> np.ndarray:
        """d r / d eta (3n, 3n) in the joints' turns, ``Rod3DModel.residual_jacobian``'s
        matrix, from its structure: the elastic and muscle part K kappa_i - M_act carried by
        J_l^{-1}(u_i) depends on joint i's turn alone (3 x 3 blocks, central differences over
        all joints at once); the weight's part -R_i^T G_i is analytic: turning joint j by
        dphi = R_j eta_j (world) turns every tangent beyond j, dH_i = dphi x H_max(i,j), and
        R_i itself for i >= j."""
        rot = np.asarray(rotations, dtype=float)
        n = self.grid.n
        world = self._world_stiffness(rot, np.asarray(pressures_pa, dtype=float))
        # Back to the joints' frames: R_i^T (world_ij) R_j.
        x = np.einsum("iba,ibjc->iajc", rot, world)
        return np.einsum("iajc,jcd->iajd", x, rot).reshape(3 * n, 3 * n)

    def _world_stiffness(self, rot: np.ndarray, p: np.ndarray) -> np.ndarray:
        """(n, 3, n, 3) R_i (dr_i / deta_j) R_j^T: the joint stiffness in world axes."""
        model = self.model
        n = self.grid.n
        lengths = self.grid.joint_lengths[:, None]
        u = model.joint_rotation_vectors(rot)  # (n, 3)
        q = so3_exp(u)
        pert = so3_exp(np.concatenate([np.eye(3), -np.eye(3)]) * _FD_STEP)  # (6, 3, 3)
        u_p = so3_log(q[None, :, :, :] @ pert[:, None, :, :])  # (6, n, 3)
        kappa = u_p / lengths
        p_eff = model.muscles.effective_pressures(p)
        m_act = model.actuator_matrix(kappa) @ p_eff
        el = np.einsum("...ab,...b->...a", left_jacobian_inverse(u_p),
                       model.stiffness * kappa - m_act)  # (6, n, 3)
        blocks = np.transpose((el[:3] - el[3:]) / (2.0 * _FD_STEP), (1, 2, 0))  # (n, a, b)
        # The weight: H_i = sum_{k>=i} g ds S_k t_k, G_i = H_i x e_z.
        t = rot[:, :, 2]
        h_vec = np.cumsum((self._gds[:, None] * t)[::-1], axis=0)[::-1]
        g_vec = np.stack([h_vec[:, 1], -h_vec[:, 0], np.zeros(n)], axis=-1)
        p_mat = self._ez_hat @ hat(h_vec)  # hat(e_z) hat(H_k), (n, 3, 3)
        q_mat = hat(g_vec)
        # World-frame blocks of d(R_i^T G_i)/d(dphi_j) times R_i: (Q_i + P_i) for i >= j,
        # P_j for i < j.
        lower = np.arange(n)[:, None] >= np.arange(n)[None, :]
        grav = np.where(lower[:, :, None, None], (q_mat + p_mat)[:, None],
                        p_mat[None, :])  # (i, j, 3, 3)
        world = -grav
        elastic_world = rot @ blocks @ np.swapaxes(rot, -1, -2)
        world[np.arange(n), np.arange(n)] += elastic_world
        return np.transpose(world, (0, 2, 1, 3))  # (i, a, j, b)

    # -- dynamics --------------------------------------------------------------------------
    def _mass_times(self, t: np.ndarray, v: np.ndarray) -> np.ndarray:
        """M_trans v, (n, 3): ds^2 sum_j W_kj hat(t_k)^T hat(t_j) v_j = -t_k x (W (t x v))_k."""
        return -_cross(t, self._w @ _cross(t, v))

    def _inertia_times(self, rot: np.ndarray, v: np.ndarray) -> np.ndarray:
        """R_k I_b R_k^T v_k, (n, 3)."""
        body = np.einsum("kba,kb->ka", rot, v) * self._inertia_diag
        return np.einsum("kab,kb->ka", rot, body)

    def _forces(self, rot: np.ndarray, om: np.ndarray, p: np.ndarray) -> tuple[
            np.ndarray, np.ndarray]:
        """(F (n, 3), the equation's right side, and b = R_k r_k (n, 3))."""
        t = rot[:, :, 2]
        r = self.model.residual(rot, p)
        b = np.einsum("kab,kb->ka", rot, r)  # R_k r_k, world
        joint = -b
        joint[:-1] += b[1:]
        cent = _cross(t, self._w @ _cross(om, _cross(om, t)))
        i_om = self._inertia_times(rot, om)
        mt_om = self._mass_times(t, om)
        rel = om.copy()
        rel[1:] -= om[:-1]
        damp = self._c_joint * rel
        damp[:-1] -= self._c_joint * rel[1:]
        force = joint - cent - _cross(om, i_om) - damp - self._air * mt_om
        return force, b

    def _mass_matrix(self, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M (3n, 3n), M_trans (3n, 3n)) at ``rot``."""
        n = self.grid.n
        # hat(a)^T hat(b) = (a . b) I - b a^T.
        t = rot[:, :, 2]
        mt = (self._w * (t @ t.T))[:, None, :, None] * np.eye(3)[None, :, None, :]
        mt -= self._w[:, None, :, None] * t.T[None, :, :, None] * t[:, None, None, :]
        mt = mt.reshape(3 * n, 3 * n)
        rot_i = rot @ self._inertia_body @ np.swapaxes(rot, -1, -2)
        mass = mt.copy()
        k = np.arange(n)
        mass.reshape(n, 3, n, 3)[k, :, k, :] += rot_i
        return mass, mt

    def _iteration_matrix(self, rot: np.ndarray, p: np.ndarray, b: np.ndarray,
                          he: float, om: np.ndarray, v: np.ndarray, factor: bool = True):
        """The LU factors of Newton's matrix dG/dw+ at ``rot`` (the matrix itself if not
        ``factor``), with b = R_k r_k (n, 3) the joint moments there, w+ = ``om`` and
        v = w+ - w^:

            M + h' (C_joint + c_air M_trans + d cent/dw + d(M_trans u)/dphi) + h'^2 K,

        u = v + h' c_air w (the inertial and drag terms' dependence on the shape, dphi =
        h' dw); what it leaves out (the centrifugal term's and the rotational inertia's
        dependence on the shape, the gyroscopic term) is second order in w or 1e-4 smaller.
        The shape terms cost ~0.2 ms and save a fifth of the iterations and a third of the
        halvings at 33 ms (nothing at 5 ms)."""
        n = self.grid.n
        mass, mt = self._mass_matrix(rot)
        t = rot[:, :, 2]
        w4 = self._w[:, None, :, None]  # (j, 1, l, 1)
        eye = np.eye(3)
        # d(M_trans u)/dphi: M_trans u = -t_j x (W (t x u))_j; turning t_j outside gives
        # (y_j . t_j) I - t_j y_j^T (y = W (t x u)), turning t_l inside
        # -W_jl [(t_j x t_l) u_l^T - (t_l . u_l) hat(t_j)].
        u = v + he * self._air * om
        hat_t = hat(t)
        y = self._w @ _cross(t, u)
        tt = _cross(t[:, None, :], t[None, :, :])  # (j, l, 3) t_j x t_l
        config = -w4 * (np.transpose(tt, (0, 2, 1))[:, :, :, None] * u[None, None, :, :]
                        - hat_t[:, :, None, :] * np.sum(t * u, axis=-1)[None, None, :, None])
        k = np.arange(n)
        config[k, :, k, :] += (np.sum(y * t, axis=-1)[:, None, None] * eye
                               - t[:, :, None] * y[:, None, :])
        # d cent/dW: cent_j = t_j x (W a)_j, a_l = W_l (W_l . t_l) - t_l |W_l|^2, so the
        # block is W_jl hat(t_j) C_l, C_l = (W . t) I + W t^T - 2 t W^T, i.e.
        # W_jl [(W_l . t_l) hat(t_j) + (t_j x W_l) t_l^T - 2 (t_j x t_l) W_l^T].
        ot = np.sum(om * t, axis=-1)
        t_om = _cross(t[:, None, :], om[None, :, :])  # (j, l, 3) t_j x W_l
        cent = w4 * (hat_t[:, :, None, :] * ot[None, None, :, None]
                     + np.transpose(t_om, (0, 2, 1))[:, :, :, None] * t[None, None, :, :]
                     - 2.0 * np.transpose(tt, (0, 2, 1))[:, :, :, None]
                     * om[None, None, :, :])
        mass = mass + he * (config + cent).reshape(3 * n, 3 * n)
        world = self._world_stiffness(rot, p)
        # K_phi = D^T (world) D - D^T diag(hat(R r)) with D the joints' first difference: the
        # joint moments' stiffness in the segments' turns (dphi = h' dW).
        x = world.copy()
        # Right: x D (column k = x_k - x_{k+1}).
        x[:, :, :-1, :] -= world[:, :, 1:, :]
        k = np.arange(n)
        x[k, :, k, :] -= hat(b)
        # Left: D^T x (row k = x_k - x_{k+1}).
        y = x.copy()
        y[:-1] -= x[1:]
        stiff = y.reshape(3 * n, 3 * n)
        jac = mass + he * (self._damp + self._air * mt) + he * he * stiff
        self.jacobians += 1
        if not factor:
            return jac
        return dgetrf(jac, overwrite_a=True)[:2]

    def _newton_residual(self, om: np.ndarray, rot0: np.ndarray, psi_base: np.ndarray,
                         om_base: np.ndarray, he: float, p: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(G (3n,), R+, b): G(W+) = M(R+) (W+ - W^) - h' F(R+, W+) with R+ = exp(psi^ +
        h' (W+ - psi^ x W+ / 2)) R_n."""
        psi = psi_base + he * (om - 0.5 * _cross(psi_base, om))
        rot = so3_exp(psi) @ rot0
        force, b = self._forces(rot, om, p)
        v = om - om_base
        mv = self._mass_times(rot[:, :, 2], v) + self._inertia_times(rot, v)
        return (mv - he * force).reshape(-1), rot, b

    def _substep(self, h: float, depth: int = 0) -> None:
        rot0, om0, t0 = self._rot, self._om, self.time_s
        hist = self._history
        ratio = h / (t0 - hist[2]) if hist is not None else 0.0
        if hist is not None and 1.0 / _MAX_RATIO <= ratio <= _MAX_RATIO:
            r = ratio
            psi_prev = so3_log(hist[0] @ np.swapaxes(rot0, -1, -2))
            psi_base = -r * r * psi_prev / (1.0 + 2.0 * r)
            om_base = ((1.0 + r) ** 2 * om0 - r * r * hist[1]) / (1.0 + 2.0 * r)
            he = h * (1.0 + r) / (1.0 + 2.0 * r)
            # Newton's first guess: W extrapolated through the last two or three states.
            om = _extrapolate([*self._older, (hist[1], hist[2]), (om0, t0)], t0 + h)
        else:
            psi_base, om_base, he, om = np.zeros_like(om0), om0, h, om0.copy()
        p = self.regulators.pressures_pa
        # Reuse the last step's factors if they were made for this h' and are young (the
        # matrix changes with the shape; a slow contraction below rebuilds them anyway).
        kept = self._factor
        factor = (kept[:2] if kept is not None and abs(he / kept[2] - 1.0) < _HE_SPREAD
                  and t0 - kept[3] < _MAX_AGE_S - 1e-12 else None)
        age, built = (kept[4] + 1, kept[3]) if factor is not None else (0, t0)
        converged = False
        last = 0.0
        rebuilt = 0
        for _ in range(_MAX_NEWTON):
            g, rot, b = self._newton_residual(om, rot0, psi_base, om_base, he, p)
            if factor is None:
                factor = self._iteration_matrix(rot, p, b, he, om, om - om_base)
                age, built = 0, t0
                rebuilt += 1
            delta = dgetrs(factor[0], factor[1], g)[0].reshape(-1, 3)
            big = float(np.max(np.abs(delta))) * he
            if big > 0.2:
                delta *= 0.2 / big
            om = om - delta
            self.newton_iterations += 1
            size = float(np.max(np.abs(delta))) * he
            # The contraction rate; for the first update of kept factors the rate they had
            # (Hairer & Wanner's reuse of the last step's rate, RADAU5), else unknown.
            if last > 0.0:
                rate = size / last
                self._rate = max(rate, 0.5 * self._rate) if age else rate
            else:
                rate = max(self._rate, _RATE_FLOOR) if age else 1.0
            if not np.isfinite(size):
                break
            if size < _NEWTON_TOL_RAD or (rate < 1.0
                                          and rate / (1.0 - rate) * size < _NEWTON_TOL_RAD):
                converged = True
                break
            # Contracting too slowly with kept factors: fresh ones at the new guess (fresh
            # factors that contract slowly have met a kink of the muscle law: a new Jacobian
            # on either side of it does no better, so Newton goes on).
            if last > 0.0 and rate > _SLOW_RATE and (age > 0 or rebuilt < 2):
                factor = None
            last = size
        self._factor = None if factor is None else (*factor, he, built, age)
        if not converged and depth < 4:
            self._factor = None
            self.substeps_halved += 1
            self._substep(h / 2, depth + 1)
            self._substep(h / 2, depth + 1)
            return
        psi = psi_base + he * (om - 0.5 * _cross(psi_base, om))
        rot = so3_exp(psi) @ rot0
        # One step of the polar projection back onto SO(3) against round-off's drift.
        rot = 0.5 * rot @ (3.0 * np.eye(3) - np.swapaxes(rot, -1, -2) @ rot)
        self._older = [] if hist is None else [(hist[1], hist[2])]
        self._history = (rot0, om0, t0)
        self._rot, self._om = rot, om
        self.time_s = t0 + h

    def step(self, dt: float, commanded_pressures_pa) -> None:
        """Advance by ``dt`` seconds with the regulators driven toward the commanded pressures:
        ceil(dt / plant.max_step_s) equal implicit sub-steps."""
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        n_sub = max(1, math.ceil(dt / self.rig.plant.max_step_s - 1e-9))
        h = dt / n_sub
        for _ in range(n_sub):
            self.regulators.step(h, commanded_pressures_pa)
            self._substep(h)

    def settle(self, commanded_pressures_pa, duration_s: float = 10.0,
               dt: float = 0.02) -> None:
        """Run with fixed commands for ``duration_s``."""
        for _ in range(int(round(duration_s / dt))):
            self.step(dt, commanded_pressures_pa)
