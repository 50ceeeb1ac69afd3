"""The paper's realizability QP in 3D (issue 38; its remark after eq. programming: "extended to
the 3D case by changing (eq. PD controller) to its 3D version"), solved with OSQP each period.

    min_{P, k(s)}  || l(P) - l*(k) ||^2_{L2}     s.t.  0 <= P_i <= P_max,  k(s) >= k_bar

l(P) = l0 + B P is now a vector per joint, the body-frame moment balance of core/rod3d.py
(eq. 3D-M1) in the paper's 1/(rho J) scaling, affine in P for a given shape as in the plane.
l* is the 3D geometric controller (the paper's reference for it; Lee, Leok and McClamroch's
attitude errors on SO(3)) with theta*_tt = 0:
- proportional form (the default, what the paper ran): l* = -k(s) e_R;
- PD form: l* = -k_theta e_R - k_w(s) e_w, k_w the decision variable;
    e_R = (R*^T R - R^T R*)^vee / 2,    e_w = w - R^T R* w*
with R, R* the joint frames of the shape and target and w the body angular velocity. The gain
stays one scalar function of s, so the QP has the planar one's structure and size (N + n).

e_R, not the log map: on a planar shape R = R_x(-theta), so R*^T R = R_x(-(theta - theta*)) and
e_R = -sin(theta - theta*) e_1: the paper's e_theta (with the 3D frames' sign on axis 1, as l's).
The log map would give theta - theta*, which is not the controller the paper ran; |e_R| =
sin(angle) also keeps the programme's cost bounded as the planar e_theta does.

Everything else is core/controller.py's, and so is the planar reduction: joint 0 takes the
clamp's frame for shape and target (e = 0 there, the clamp term anchors the pressures), the
joints' frames are the geodesic midpoints of their segments' (the planar joint angle is the
mean), the same quadrature weights, scaling x = [P_eff / P_max, v] with v = s kappa and
s = sqrt(|e|^2 + lambda), the same lambda, mu, upper gain ratio and clamping. On a planar rig
with a planar target the data are the planar problem's with rows (n, 3) whose components 2, 3
vanish and component 1 is minus the planar row, so the cost, the optimum and OSQP's iterates
are the planar ones: the commands agree to round-off (tests/core/test_controller3d.py).
Beyond the paper, carried over: the model correction (config.model_correction,
core/model_correction3d.py: the low-passed moment error b (n, 3), its bends taken out of l,
the wind-up fault); the tracking feedforward (issue 38's cone, off unless given: the planar
mu_ff |p - p_ff|^2 toward a moving target's static pressures, mu_ff the weight times the mean
diagonal of the L2 fit's Hessian in p, as core/controller.py). Not carried over (yet): the
shape low-pass (model_shape_lowpass_s and the correction's own correction_shape_lowpass_s).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from core.controller import WINDUP_STATUS, BoxQP, QPResult
from core.model_correction import correction_from_config
from core.model_correction3d import MomentCorrection3D, authority_n_m_3d
from core.params import ControllerParams, RigParams
from core.rod3d import MuscleLayout3D, Rod3DModel, Rod3DParams, so3_exp, vee

__all__ = ["QPProblem3D", "QPController3D", "attitude_error", "reduced_oracle3d"]

_RESIDUAL_FLOOR_RAD = 1e-3  # as core/controller.py


def attitude_error(rotations: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """e_R = (R*^T R - R^T R*)^vee / 2, (..., 3) in R's body frame."""
    m = np.swapaxes(targets, -1, -2) @ rotations
    return vee(m)  # vee already takes the skew part's half: (m - m^T)^vee / 2


@dataclass(frozen=True)
class QPProblem3D:
    """One period's problem in scaled form: r_i = c_i + Bs_i p + e_i kappa_i (3-vectors);
    cost = sum w |r|^2 + lam sum w (kappa - 1)^2 + mu |p|^2."""

    c: np.ndarray  # (n, 3)
    bs: np.ndarray  # (n, 3, N)
    e: np.ndarray  # (n, 3)
    w: np.ndarray  # (n,)
    lam: float
    mu: float
    kappa_max: float
    scale: float
    p_max_pa: np.ndarray  # (N,)
    l0: np.ndarray  # (n, 3) l0 / k_bar
    # Beyond the paper (tracking): mu_ff |p - p_ff|^2 toward the target's static pressures.
    p_ff: np.ndarray | None = None  # (N,) scaled like p
    mu_ff: float = 0.0


def _ff_cost(prob: QPProblem3D, p: np.ndarray) -> float:
    if prob.p_ff is None or prob.mu_ff == 0.0:
        return 0.0
    d = p - prob.p_ff
    return prob.mu_ff * float(d @ d)


def problem_cost3d(prob: QPProblem3D, p: np.ndarray, kappa: np.ndarray) -> float:
    r = prob.c + prob.bs @ p + prob.e * kappa[:, None]
    return float(np.sum(prob.w * np.sum(r * r, axis=1))
                 + prob.lam * np.sum(prob.w * (kappa - 1.0) ** 2) + prob.mu * float(p @ p)
                 + _ff_cost(prob, p))


def _optimal_gains(prob: QPProblem3D, p: np.ndarray) -> np.ndarray:
    base = prob.c + prob.bs @ p
    e2 = np.sum(prob.e * prob.e, axis=1)
    kappa = (prob.lam - np.sum(prob.e * base, axis=1)) / (e2 + prob.lam)
    return np.clip(kappa, 1.0, prob.kappa_max)


def reduced_oracle3d(prob: QPProblem3D) -> tuple[np.ndarray, np.ndarray]:
    """Exact solution with the gains eliminated (closed-form clipped optimum for fixed P) and
    L-BFGS-B on the N scaled pressures, as core.controller.reduced_oracle: the tests' check of
    OSQP. Returns (p, kappa)."""
    from scipy.optimize import minimize

    def f(p):
        kappa = _optimal_gains(prob, p)
        r = prob.c + prob.bs @ p + prob.e * kappa[:, None]
        grad = 2.0 * np.einsum("i,ia,iaj->j", prob.w, r, prob.bs) + 2.0 * prob.mu * p
        if prob.p_ff is not None and prob.mu_ff > 0.0:
            grad = grad + 2.0 * prob.mu_ff * (p - prob.p_ff)
        return problem_cost3d(prob, p, kappa), grad

    m = prob.bs.shape[2]
    best = None
    for start in [np.full(m, 0.5), np.zeros(m), *np.eye(m)]:
        res = minimize(f, start, jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * m,
                       options={"ftol": 1e-16, "gtol": 1e-13, "maxiter": 500})
        if best is None or res.fun < best.fun:
            best = res
    return best.x, _optimal_gains(prob, best.x)


class QPController3D(BoxQP):
    """The 3D QP for one rig, muscle layout and controller configuration; OSQP set up once."""

    def __init__(self, rig: RigParams, layout: MuscleLayout3D | None = None,
                 config: ControllerParams | None = None, n_nodes: int | None = None, *,
                 rod3d: Rod3DParams | None = None, eps: float = 1e-6,
                 osqp_settings: dict | None = None) -> None:
        self.rig = rig
        config = config or rig.controller
        # Beyond the paper: the model correction (config.model_correction, as the planar
        # controller's, core/model_correction3d.py). The shape low-pass is not carried to 3D
        # yet: a configuration that asks for it (or the correction's own shape low-pass,
        # which the planar controller applies with the correction on) runs without it, and
        # says so here.
        self.dropped = tuple(name for name, on in (
            ("model_shape_lowpass_s", config.model_shape_lowpass_s > 0),
            ("correction_shape_lowpass_s", config.model_correction
             and config.model_shape_lowpass_s <= 0 and config.correction_shape_lowpass_s > 0))
            if on)
        self.config = dataclasses.replace(config, model_shape_lowpass_s=0.0)
        # The controller's model holds the law at zero past eps_max, as core/controller.py's.
        self.model = Rod3DModel(rig, layout, n_nodes, rod3d=rod3d, slack_muscles=True)
        grid = self.model.grid
        self.n = grid.n
        self.n_muscles = m = rig.n_muscles
        self.w = grid.weights / grid.length_m
        self.dead_zone_pa = np.array([mu.dead_zone_pa for mu in rig.muscles])
        p_max = np.minimum(np.array(rig.max_pressures_pa), self.config.max_pressure_pa)
        self.p_max_command_pa = p_max
        self.p_max_eff_pa = np.maximum(p_max - self.dead_zone_pa, 1.0)
        self.correction = correction_from_config(MomentCorrection3D, self.model, rig, self.config)
        # The wind-up limits per body component, N m (twist's unused: core/model_correction3d).
        self.correction_limit_n_m = (self.config.correction_windup_ratio
                                     * authority_n_m_3d(self.model, self.p_max_eff_pa))
        self._last_command_pa = np.zeros(m)
        self.kappa_max = self.config.gain_upper_ratio
        self.lam = self.config.regularization
        self.mu = self.config.pressure_regularization
        # The planar controller's Hessian pattern and write order (core/controller.py): OSQP
        # sees the planar problem bit for bit where the data agree.
        self._setup_solver(eps, osqp_settings)

    # -- the problem -------------------------------------------------------------------------
    def joint_frames_for_error(self, rotations: np.ndarray) -> np.ndarray:
        """The frames e_R compares: the clamp's at joint 0 (for shape and target alike, so
        e = 0 there), the geodesic midpoint of the two segments at the others (the planar
        controller's mean angle)."""
        frames = self.model.joint_frames(rotations)
        frames[0] = self.model.clamp_rotation
        return frames

    def errors(self, rotations: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """(n, 3) e_R at the joints, in segment i's frame (where l_i lives: core/rod3d.py's
        residual): taken between the joints' midpoint frames and carried by exp(-u_i/2)."""
        mid = self.joint_frames_for_error(rotations)
        e_mid = attitude_error(mid, self.joint_frames_for_error(targets))
        half_back = so3_exp(-0.5 * self.model.joint_rotation_vectors(rotations))
        return np.einsum("iab,ib->ia", half_back, e_mid)

    def _at_joints(self, rotations: np.ndarray, values: np.ndarray) -> np.ndarray:
        """(n, 3) body angular velocities of the segments at the joints, in segment i's
        frame: 0 at the clamp (it does not turn), else the mean of segment i's and segment
        i-1's (carried by Q_i^T); the planar mean when all turn about one axis."""
        q = self.model.joint_turns(rotations)
        out = np.zeros((self.n, 3))
        out[1:] = 0.5 * (np.einsum("iba,ib->ia", q[1:], values[:-1]) + values[1:])
        return out

    def problem(self, rotations: np.ndarray, targets: np.ndarray,
                omega: np.ndarray | None = None, *,
                omega_target: np.ndarray | None = None,
                feedforward_pa: np.ndarray | None = None,
                feedforward_weight: float = 0.0,
                feedforward_corrected: bool = False) -> QPProblem3D:
        """The scaled QP for the shape ``rotations`` (n, 3, 3) and target (n, 3, 3);
        ``omega`` (n, 3) body angular velocity at the segments (the PD form's), and
        ``omega_target`` (n, 3) the target's, in its own body frame; ``feedforward_pa`` (N,)
        with ``feedforward_weight`` > 0 the pull toward a moving target's static pressures
        (the module's doc). ``feedforward_corrected`` (with the model correction on): those
        pressures moved by what realises the correction's moment (``_corrected_feedforward``)."""
        cfg = self.config
        scale = cfg.gain_lower_bound
        l0, b = self.model.actual_input(rotations)
        if self.correction is not None:
            l0 = l0 + self.correction.bias_n_m / self.model.rho_j  # l = -(r - b) / (rho J)
        e_r = self.errors(rotations, targets)
        c = l0 / scale
        if not cfg.clamp_term:
            c = c.copy()
            c[0] = 0.0
        if cfg.mode == "p":
            e = e_r
        else:
            if omega is None:
                raise ValueError("the PD form needs an angular-velocity estimate")
            e = self._at_joints(rotations, np.asarray(omega, float))
            if omega_target is not None:
                # w* in the target's body frame, seen from the shape's: R_i^T R*_i w*.
                rel = np.swapaxes(rotations, -1, -2) @ targets
                e = e - np.einsum("iab,ib->ia", rel,
                                  self._at_joints(targets, np.asarray(omega_target, float)))
            c = c + (cfg.k_theta / scale) * e_r
        bs = b * (self.p_max_eff_pa / scale)
        if not cfg.clamp_term:
            bs[0] = 0.0
        p_ff, mu_ff = None, 0.0
        if feedforward_pa is not None and feedforward_weight > 0.0:
            # As core/controller.py: the target's pressures in the solver's scaled effective
            # units, the weight relative to the L2 fit's mean curvature in p.
            eff = np.maximum(np.asarray(feedforward_pa, float) - self.dead_zone_pa, 0.0)
            p_ff = np.clip(eff / self.p_max_eff_pa, 0.0, 1.0)
            if feedforward_corrected and self.correction is not None:
                p_ff = self._corrected_feedforward(p_ff, bs, scale)
            mu_ff = float(feedforward_weight) * float(np.mean(np.einsum("i,iaj,iaj->j", self.w,
                                                                        bs, bs)))
        return QPProblem3D(c=c, bs=bs, e=e, w=self.w, lam=self.lam, mu=self.mu,
                           kappa_max=self.kappa_max, scale=scale, p_max_pa=self.p_max_eff_pa,
                           l0=l0 / scale, p_ff=p_ff, mu_ff=mu_ff)

    def _corrected_feedforward(self, p_ff: np.ndarray, bs: np.ndarray,
                               scale: float) -> np.ndarray:
        """The feedforward's pressures (scaled effective units) on the corrected model
        (issue 38's cone, beyond the paper): the correction moves the actual input by
        dc = b / (rho J) / k_bar, so the pressures that balance the target move by the dp
        with Bs dp = -dc in the L2 fit's weighted least squares. Without it the weighted pull
        toward the nominal model's pressures undoes the correction on a moving arm (a weak
        arm's muscles bent short: docs/results.md, "Tracking a cone")."""
        dc = self.correction.bias_n_m / self.model.rho_j / scale
        if not self.config.clamp_term:
            dc = dc.copy()
            dc[0] = 0.0
        sw = np.sqrt(self.w)[:, None, None]
        a = (bs * sw).reshape(-1, self.n_muscles)
        dp = np.linalg.lstsq(a, -(dc * sw[:, :, 0]).ravel(), rcond=None)[0]
        return np.clip(p_ff + dp, 0.0, 1.0)

    def _gain_scale(self, prob: QPProblem3D) -> np.ndarray:
        return np.sqrt(np.sum(prob.e * prob.e, axis=1) + prob.lam)

    def _hessian_and_q(self, prob: QPProblem3D) -> tuple[np.ndarray, np.ndarray]:
        """In kappa: sum w |c + Bs p + e kappa|^2 + lam sum w (kappa - 1)^2 + mu |p|^2; with
        kappa = v / s, s = sqrt(|e|^2 + lam), the v diagonal is 2 w, the couplings
        2 w Bs^T e / s, and q_v = 2 w (e . c - lam) / s (the planar ones with e^2 -> |e|^2)."""
        w, bs, e, c = prob.w, prob.bs, prob.e, prob.c
        m = self.n_muscles
        s = self._gain_scale(prob)
        wb = bs * w[:, None, None]  # (n, 3, N)
        hpp = 2.0 * np.einsum("iaj,iak->jk", bs, wb) + 2.0 * (prob.mu + prob.mu_ff) * np.eye(m)
        head = hpp[self._head_rows, self._head_cols]
        cols = np.empty((self.n, m + 1))
        cols[:, :m] = 2.0 * np.einsum("iaj,ia->ij", wb, e) / s[:, None]
        cols[:, m] = 2.0 * w
        data = np.concatenate([head, cols.ravel()])
        q_p = 2.0 * np.einsum("iaj,ia->j", wb, c)
        if prob.p_ff is not None and prob.mu_ff > 0.0:
            q_p = q_p - 2.0 * prob.mu_ff * prob.p_ff
        q = np.concatenate([q_p, 2.0 * w * (np.sum(e * c, axis=1) - prob.lam) / s])
        return data, q

    def solve(self, rotations: np.ndarray, targets: np.ndarray,
              omega: np.ndarray | None = None, *,
              omega_target: np.ndarray | None = None,
              feedforward_pa: np.ndarray | None = None,
              feedforward_weight: float = 0.0,
              feedforward_corrected: bool = False) -> QPResult:
        """This period's QP; never raises on bad numbers (``solved=False`` and the safe
        pressures instead), as QPController.solve."""
        t0 = time.perf_counter()
        rotations = np.asarray(rotations, float)
        targets = np.asarray(targets, float)
        shape = (self.n, 3, 3)
        if (rotations.shape != shape or targets.shape != shape
                or not (np.isfinite(rotations).all() and np.isfinite(targets).all())
                or (omega is not None and not (np.shape(omega) == (self.n, 3)
                                               and np.isfinite(omega).all()))
                or (omega_target is not None
                    and not (np.shape(omega_target) == (self.n, 3)
                             and np.isfinite(omega_target).all()))
                or (feedforward_pa is not None
                    and not (np.shape(feedforward_pa) == (self.n_muscles,)
                             and np.isfinite(feedforward_pa).all()))):
            return self._failed("non-finite or mis-shaped state", t0)
        if self.correction is not None:
            self.correction.update(rotations, self._last_command_pa)
            if self.correction.wound_up(self.correction_limit_n_m):
                peak = self.correction.peak_n_m()
                return self._failed(
                    f"{WINDUP_STATUS}: |b| = {peak[0]:.3f}, {peak[1]:.3f} N m (bends) exceeds "
                    f"{self.correction_limit_n_m[0]:.3f}, {self.correction_limit_n_m[1]:.3f} N m "
                    f"({self.config.correction_windup_ratio:g} of the muscles' authority); "
                    "the model is too far from the arm to be corrected: calibrate it", t0)
        try:
            prob = self.problem(rotations, targets, omega, omega_target=omega_target,
                                feedforward_pa=feedforward_pa,
                                feedforward_weight=feedforward_weight,
                                feedforward_corrected=feedforward_corrected)
        except ValueError as exc:
            return self._failed(str(exc), t0)
        data, q = self._hessian_and_q(prob)
        return self._step(prob, data, q, t0)

    def realizability_residual(self, prob: QPProblem3D, p_hat: np.ndarray,
                               kappa: np.ndarray) -> float:
        """||l - l*||_{L2} / ||l*||_{L2} over the joints and components, the denominator
        floored at the l* of a 1 mrad error at k_bar (core/controller.py)."""
        gain_term = prob.e * kappa[:, None]
        r = prob.c + prob.bs @ p_hat + gain_term
        l_star = (prob.l0 - prob.c) - gain_term
        num = math.sqrt(float(np.sum(prob.w * np.sum(r * r, axis=1))))
        den = max(math.sqrt(float(np.sum(prob.w * np.sum(l_star * l_star, axis=1)))),
                  _RESIDUAL_FLOOR_RAD)
        return num / den
