"""The paper's realizability QP (section III, eq. programming), solved with OSQP every period.

    min_{P, k(s)}  || l(P) - l*(k) ||^2_{L2}     s.t.  0 <= P_i <= P_max,  k(s) >= k_bar

l(P) = l0 + B P is the actual input of eq. (l*) for the current shape (``RodModel.actual_input``:
the same physics the statics and the plant use), and l* the desired controller of
eq. (PD controller) with theta*_tt = 0 (static targets):
- proportional form (what the paper ran, the default): l* = -k(s) e_theta, k the decision
  variable, k >= k_bar;
- PD form (Theorem 1): l* = -k_theta e_theta - k_w(s) e_w, k_theta fixed, k_w >= k_bar.
e_theta = sin(theta - theta*), e_w = omega - omega* (omega* = 0 for a static target; a moving
target's rate d theta*/dt when one is given, issue 26).

Beyond the paper (issue 26, off unless asked): a feedforward term mu_ff ||(P - P_ff)/P_max||^2
pulls the pressures toward the static pressures of a moving target, mu_ff = the weight times
the mean diagonal of the L2 fit's Hessian in P (docs/model.md, "Tracking").

Both l and l* are taken at the n joints (the L2 quadrature's points); at the clamp e = 0
(theta there is the clamp's), so that joint's residual is the model's moment balance at the
clamp, which no gain absorbs: with the gains free it anchors the pressures.

Well-posedness and scaling (docs/model.md, "The QP"):
- variables are scaled, x = [P_eff / P_max (N), v (n)] with kappa = k / k_bar = v / s_i and
  s_i = sqrt(e_i^2 + lambda), and the objective by 1/k_bar^2, so every entry is O(1) whatever
  the units and the gain block of the Hessian is 2 w whatever e: with kappa itself as the
  variable that block was 2 w (e^2 + lambda), near-singular near the target once lambda is
  small (OSQP took 10x the iterations and missed the oracle at n = 100);
- regularisation (rig fields): where e = 0 a gain is free, so lambda ||k/k_bar - 1||^2 pulls idle
  gains to k_bar, and mu ||P/P_max||^2 picks the least air where the programme is flat in P.
  The paper has neither; lambda = 1e-2 held the gains at k_bar near the target and so set where
  the loop stopped (docs/results.md). The default is small enough not to, large enough to keep
  the gains at k_bar where e is at the noise's level (docs/model.md says what was measured);
- gains are bounded above (k <= gain_upper_ratio k_bar), which removes OSQP's "dual
  infeasible" without an upper bound;
- a muscle cannot push, so the paper's |P| <= P_max reads 0 <= P <= P_max.
The Hessian's sparsity (an arrow: a dense N x N pressure block for the N muscles, a diagonal
v block, and their N x n coupling) is fixed, so OSQP is set up once and only its values and
the v box are updated each period.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from core.model_correction import MomentCorrection, authority_n_m, correction_from_config
from core.models import RodModel
from core.params import ControllerParams, RigParams

__all__ = ["QPResult", "QPController", "BoxQP", "reduced_oracle", "QPProblem", "WINDUP_STATUS"]

# The status of a period refused because the model correction wound up (a fault, not a
# solver failure: core/loop.py names it as it is).
WINDUP_STATUS = "model correction wound up"

# Below this error (rad) the desired input counts as zero when the residual is normalised.
_RESIDUAL_FLOOR_RAD = 1e-3


@dataclass(frozen=True)
class QPProblem:
    """One period's problem in scaled form (see module docstring), for the solver and oracle.

    r = c + Bs p + e kappa;  cost = sum w r^2 + lam sum w (kappa - 1)^2 + mu |p|^2.
    """

    c: np.ndarray  # (n,)
    bs: np.ndarray  # (n, N)
    e: np.ndarray  # (n,)
    w: np.ndarray  # (n,) quadrature weights / L
    lam: float
    mu: float  # Tikhonov weight on the scaled pressures (uniqueness where l is flat in P)
    kappa_max: float
    scale: float  # k_bar: l = scale * r
    p_max_pa: np.ndarray  # (N,) effective-pressure bound
    l0: np.ndarray  # (n,) l0 / k_bar: the actual input at zero pressure, scaled
    # Beyond the paper (tracking): mu_ff |p - p_ff|^2 toward the target's static pressures.
    p_ff: np.ndarray | None = None  # (N,) scaled like p
    mu_ff: float = 0.0


@dataclass(frozen=True)
class QPResult:
    """One solve. ``pressures_pa`` are the pressures to command (dead zones added back),
    already clamped to [0, P_max]; on a failed solve they are the safe pressures."""

    pressures_pa: np.ndarray  # (N,) one per muscle
    gain: np.ndarray  # (n,) the tuned gain function k(s) (or k_w(s) in the PD form)
    realizability_residual: float
    status: str
    solved: bool
    solve_time_s: float
    iterations: int


def problem_cost(prob: QPProblem, p: np.ndarray, kappa: np.ndarray) -> float:
    r = prob.c + prob.bs @ p + prob.e * kappa
    return float(np.sum(prob.w * r * r) + prob.lam * np.sum(prob.w * (kappa - 1.0) ** 2)
                 + prob.mu * float(p @ p) + _ff_cost(prob, p))


def _ff_cost(prob: QPProblem, p: np.ndarray) -> float:
    if prob.p_ff is None or prob.mu_ff == 0.0:
        return 0.0
    d = p - prob.p_ff
    return prob.mu_ff * float(d @ d)


def _ff_gradient(prob: QPProblem, p: np.ndarray) -> np.ndarray:
    if prob.p_ff is None or prob.mu_ff == 0.0:
        return np.zeros_like(p)
    return 2.0 * prob.mu_ff * (p - prob.p_ff)


def _optimal_gains(prob: QPProblem, p: np.ndarray) -> np.ndarray:
    """For fixed pressures each scaled gain has a closed-form clipped optimum."""
    base = prob.c + prob.bs @ p
    kappa = (prob.lam - prob.e * base) / (prob.e**2 + prob.lam)
    return np.clip(kappa, 1.0, prob.kappa_max)


def reduced_oracle(prob: QPProblem) -> tuple[np.ndarray, np.ndarray]:
    """Exact solution by eliminating the gains: a convex problem in the N scaled pressures,
    minimised to machine precision. The test oracle for OSQP; returns (p, kappa)."""
    from scipy.optimize import minimize

    def f(p):
        kappa = _optimal_gains(prob, p)
        r = prob.c + prob.bs @ p + prob.e * kappa
        # Envelope theorem: the gains are optimal, so only the explicit p-dependence counts.
        return problem_cost(prob, p, kappa), (2.0 * prob.bs.T @ (prob.w * r) + 2.0 * prob.mu * p
                                              + _ff_gradient(prob, p))

    m = prob.bs.shape[1]
    best = None
    # The box's centre, its origin and each pressure alone at its maximum.
    for start in [np.full(m, 0.5), np.zeros(m), *np.eye(m)]:
        res = minimize(f, start, jac=True, method="L-BFGS-B",
                       bounds=[(0.0, 1.0)] * m,
                       options={"ftol": 1e-16, "gtol": 1e-13, "maxiter": 500})
        if best is None or res.fun < best.fun:
            best = res
    p = best.x
    return p, _optimal_gains(prob, p)


class BoxQP:
    """What the planar and the 3D QP (core/controller3d.py) share once a period's problem is
    built: the gains as a box on v = s kappa, the OSQP step warm-started from its last
    iterates, the command's clamp, and the safe answer on any failure. A subclass gives
    n, n_muscles, config, kappa_max, dead_zone_pa, p_max_command_pa, _solver,
    _last_command_pa, ``_gain_scale(prob)`` and ``realizability_residual(prob, p, kappa)``."""

    def _setup_solver(self, eps: float, osqp_settings: dict | None) -> None:
        """OSQP set up once on the Hessian's fixed pattern (the values change each period).
        Upper-triangular CSC: the pressure block's upper triangle by columns (column j: rows
        0..j), then per gain column i its N couplings to the pressures and its diagonal;
        ``_hessian_and_q`` writes the values in exactly that order (checked here once)."""
        n, m = self.n, self.n_muscles
        rows = [r for j in range(m) for r in range(j + 1)]
        cols = [j for j in range(m) for _ in range(j + 1)]
        for i in range(n):
            rows += [*range(m), m + i]
            cols += [m + i] * (m + 1)
        size = n + m
        pattern = sp.csc_matrix((np.ones(len(rows)), (rows, cols)), shape=(size, size))
        pattern.sort_indices()
        order = {}
        for col in range(size):
            for k in range(pattern.indptr[col], pattern.indptr[col + 1]):
                order[(int(pattern.indices[k]), col)] = k
        written = [order[(r, c)] for r, c in zip(rows, cols, strict=True)]
        assert written == list(range(len(rows))), "Hessian data order"
        head = m * (m + 1) // 2
        self._head_rows, self._head_cols = np.array(rows[:head]), np.array(cols[:head])
        settings = dict(eps_abs=eps, eps_rel=eps, max_iter=4000, polishing=False,
                        polish_refine_iter=3, warm_starting=True, verbose=False,
                        check_termination=5, adaptive_rho=True, rho=0.1)
        settings.update(osqp_settings or {})
        # Set up with a PSD placeholder of the same pattern (identity, explicit zeros kept);
        # the v box moves with e every period (``_box``): a placeholder too.
        placeholder = pattern.copy()
        placeholder.data[:] = 0.0
        placeholder.data[[order[(j, j)] for j in range(m)]] = 1.0
        placeholder.data[[order[(m + i, m + i)] for i in range(n)]] = 1.0
        self._solver = osqp.OSQP()
        self._solver.setup(P=placeholder, q=np.zeros(size), A=sp.identity(size, format="csc"),
                           l=np.zeros(size), u=np.concatenate([np.ones(m), np.zeros(n)]),
                           **settings)

    def _box(self, prob: Any) -> tuple[np.ndarray, np.ndarray]:
        """kappa in [1, kappa_max] as a box on v = s kappa."""
        s = self._gain_scale(prob)
        m = self.n_muscles
        return (np.concatenate([np.zeros(m), s]),
                np.concatenate([np.ones(m), self.kappa_max * s]))

    def _step(self, prob: Any, data: np.ndarray, q: np.ndarray, t0: float) -> QPResult:
        """The OSQP step on the problem's Hessian data and linear term, and its result."""
        if not (np.isfinite(data).all() and np.isfinite(q).all()):
            return self._failed("non-finite problem data", t0)
        lo, hi = self._box(prob)
        # OSQP keeps its last primal and dual iterates: that is the warm start.
        self._solver.update(Px=data, q=q, l=lo, u=hi)
        res = self._solver.solve(raise_error=False)  # the status is read below
        status = str(res.info.status)
        solved = status in ("solved", "solved inaccurate") and res.x is not None \
            and np.isfinite(res.x).all()
        if not solved:
            return self._failed(f"OSQP: {status}", t0, iterations=int(res.info.iter))
        x = res.x
        m = self.n_muscles
        p_hat = np.clip(x[:m], 0.0, 1.0)
        kappa = np.clip(x[m:] / self._gain_scale(prob), 1.0, self.kappa_max)
        command = self.command_pressures(p_hat * prob.p_max_pa)
        self._last_command_pa = command
        return QPResult(
            pressures_pa=command,
            gain=kappa * prob.scale,
            realizability_residual=self.realizability_residual(prob, p_hat, kappa),
            status=status,
            solved=True,
            solve_time_s=time.perf_counter() - t0,
            iterations=int(res.info.iter),
        )

    def safe_pressures(self) -> np.ndarray:
        return np.minimum(np.full(self.n_muscles, self.config.safe_pressure_pa),
                          self.p_max_command_pa)

    def command_pressures(self, p_eff_pa: np.ndarray) -> np.ndarray:
        """Effective pressures -> commanded ones: the dead zone added back where a muscle is
        used, then clamped to [0, P_max] whatever happened before (a NaN: 0)."""
        out = np.zeros(self.n_muscles)
        for i in range(self.n_muscles):  # a few floats: plain Python beats numpy's overhead
            p = float(p_eff_pa[i])
            p = p + self.dead_zone_pa[i] if p > 0.0 else 0.0
            out[i] = min(max(p, 0.0), self.p_max_command_pa[i]) if p == p else 0.0
        return out

    def _failed(self, status: str, t0: float, iterations: int = 0) -> QPResult:
        # The safe pressures are what the loop applies now: the correction's next update
        # pairs the shape with them, not with the last solved command.
        self._last_command_pa = self.safe_pressures()
        return QPResult(
            pressures_pa=self.safe_pressures(),
            gain=np.full(self.n, self.config.gain_lower_bound),
            realizability_residual=float("nan"),
            status=status,
            solved=False,
            solve_time_s=time.perf_counter() - t0,
            iterations=iterations,
        )


class QPController(BoxQP):
    """The QP for one rig and controller configuration; OSQP set up once, warm-started."""

    def __init__(self, rig: RigParams, config: ControllerParams | None = None,
                 n_nodes: int | None = None, *, eps: float = 1e-6,
                 osqp_settings: dict | None = None) -> None:
        self.rig = rig
        self.config = config or rig.controller
        # What pickling rebuilds from (``__reduce__``): the loop process gets its controllers
        # from the web process (app/server/supervision/loop_client.py) and an OSQP object cannot
        # travel.
        self._init_args = (rig, config, n_nodes, eps, osqp_settings)
        self.model = RodModel(rig, n_nodes)
        # Beyond the paper (config.model_correction): the model's moment error, estimated
        # while the arm holds, taken out of l (core/model_correction.py).
        self.correction = correction_from_config(MomentCorrection, self.model, rig, self.config)
        m = rig.n_muscles
        self.n_muscles = m
        self._last_command_pa = np.zeros(m)
        self._theta_model: np.ndarray | None = None
        grid = self.model.grid
        n = grid.n
        self.n = n
        self.w = grid.weights / grid.length_m
        self.dead_zone_pa = np.array([m.dead_zone_pa for m in rig.muscles])
        p_max = np.minimum(np.array(rig.max_pressures_pa), self.config.max_pressure_pa)
        self.p_max_command_pa = p_max
        self.p_max_eff_pa = np.maximum(p_max - self.dead_zone_pa, 1.0)
        # The correction's wind-up limit, N m (core/model_correction.py).
        self.correction_limit_n_m = (self.config.correction_windup_ratio
                                     * authority_n_m(self.model, self.p_max_eff_pa))
        self.kappa_max = self.config.gain_upper_ratio
        self.lam = self.config.regularization
        self.mu = self.config.pressure_regularization
        self._setup_solver(eps, osqp_settings)

    def __reduce__(self):
        """Pickled as its construction: the unpickled controller is a fresh one (no warm
        start, no model-correction estimate, no last command). Controllers are sent to the loop
        process before their trial starts, when they are fresh anyway."""
        rig, config, n_nodes, eps, osqp_settings = self._init_args
        return (_rebuild_controller, (rig, config, n_nodes, eps, osqp_settings))

    # -- the problem -------------------------------------------------------------------------
    def problem(self, theta: np.ndarray, theta_target: np.ndarray,
                omega: np.ndarray | None = None,
                theta_model: np.ndarray | None = None, *,
                omega_target: np.ndarray | None = None,
                feedforward_pa: np.ndarray | None = None,
                feedforward_weight: float = 0.0) -> QPProblem:
        """The scaled QP for the current shape ``theta`` (n,) and target (n,) on the grid;
        ``theta_model`` (default ``theta``) is the shape the model's l is evaluated at.
        ``omega_target`` (n,): the target's rate d theta*/dt, so that the PD form's
        e_w = omega - omega* (zero when not given: a static target; ignored by the P form).
        ``feedforward_pa`` (N,) with ``feedforward_weight`` > 0: the departure that pulls
        the pressures toward a moving target's static pressures (module docstring)."""
        cfg = self.config
        scale = cfg.gain_lower_bound
        l0, b = self.model.actual_input(theta if theta_model is None else theta_model)
        if self.correction is not None:
            l0 = l0 + self.correction.bias_n_m / self.model.rho_j
        # l lives at the joints, so l* is taken there too: theta at joint i is the mean of
        # its two segments' angles, and at the clamp (joint 0) the clamp's own angle for both
        # the shape and the target, so e = 0 there and l* = 0 whatever the gain. That joint's
        # residual is the model's moment balance at the clamp, which no gain can absorb: the
        # term of the paper's L2 norm that anchors the pressures where the free gains leave
        # the rest of the programme flat (docs/model.md, "The QP").
        e_theta = np.sin(self._at_joints(theta) - self._at_joints(theta_target))
        c = l0 / scale
        if not cfg.clamp_term:
            # Switched off (for measuring it, docs/results.md "Issue 34"): the clamp joint's
            # residual leaves the fit, r_0 = 0 whatever P (e_0 = 0, so no gain sees it).
            c = c.copy()
            c[0] = 0.0
        if cfg.mode == "p":
            e = e_theta
        else:
            if omega is None:
                raise ValueError("the PD form needs an angular-velocity estimate")
            # The clamp does not turn: omega = 0 at joint 0.
            e = self._at_joints(np.asarray(omega, float), clamp=0.0)
            if omega_target is not None:
                e = e - self._at_joints(np.asarray(omega_target, float), clamp=0.0)
            c = c + (cfg.k_theta / scale) * e_theta
        p_ff = None
        mu_ff = 0.0
        if feedforward_pa is not None and feedforward_weight > 0.0:
            # The target's pressures in the solver's scaled effective units (dead zone off).
            eff = np.maximum(np.asarray(feedforward_pa, float) - self.dead_zone_pa, 0.0)
            p_ff = np.clip(eff / self.p_max_eff_pa, 0.0, 1.0)
        bs = b * (self.p_max_eff_pa / scale)
        if not cfg.clamp_term:
            bs[0] = 0.0
        if p_ff is not None:
            # Relative to the realizability term's own curvature in P (the mean diagonal of
            # Bs' W Bs): a weight of 1 pulls as hard as the L2 fit does, whatever k_bar and the
            # units (the P and PD forms' k_bar differ tenfold).
            mu_ff = float(feedforward_weight) * float(np.mean(np.einsum("i,ij,ij->j", self.w,
                                                                        bs, bs)))
        return QPProblem(c=c, bs=bs, e=e, w=self.w,
                         lam=self.lam, mu=self.mu, kappa_max=self.kappa_max, scale=scale,
                         p_max_pa=self.p_max_eff_pa, l0=l0 / scale, p_ff=p_ff, mu_ff=mu_ff)

    def _at_joints(self, values: np.ndarray, clamp: float | None = None) -> np.ndarray:
        """Segment-centre values (n,) at the n joints: the clamp's value at joint 0 (the
        model's clamp angle unless ``clamp`` is given), the mean of the two segments at the
        others."""
        out = np.empty(self.n)
        out[0] = self.model.grid.clamp_angle_rad if clamp is None else clamp
        out[1:] = 0.5 * (values[:-1] + values[1:])
        return out

    def _model_shape(self, theta: np.ndarray, theta_target: np.ndarray) -> np.ndarray:
        """The shape l is evaluated at: ``theta`` itself, or the target plus a low-pass of the
        arm's deviation from it, with time constant config.model_shape_lowpass_s (one period
        = 1 / config.rate_hz). For a static target that is the low-pass of the shape; for a
        moving one (tracking) the filter's lag falls on the deviation only, not on the
        target's own motion, which is known exactly (issue 34: a 0.05 s low-pass of the shape
        itself took the chain's 0.2 Hz tracking from 0.099 to 0.123, docs/results.md)."""
        tau = self.config.model_shape_lowpass_s
        if tau <= 0.0 and self.config.model_correction:
            # The correction cancels the model error but not the marker noise's own bias of l;
            # a low-pass of the shape l sees does (docs/results.md, "Model correction").
            tau = self.config.correction_shape_lowpass_s
        if tau <= 0.0:
            return theta
        deviation = theta - theta_target
        if self._theta_model is None:
            self._theta_model = deviation.copy()
        else:
            dt = 1.0 / self.config.rate_hz
            self._theta_model += dt / (tau + dt) * (deviation - self._theta_model)
        return theta_target + self._theta_model

    def _hessian_and_q(self, prob: QPProblem) -> tuple[np.ndarray, np.ndarray]:
        """Hessian values in the fixed CSC order (checked in __init__): the N x N pressure
        block's upper triangle by columns, then per gain column its N couplings and its
        diagonal. In kappa: sum w (c + Bs p + e kappa)^2 + lam sum w (kappa - 1)^2 + mu |p|^2;
        with kappa = v / s, s = sqrt(e^2 + lam), the v diagonal is 2 w."""
        w, bs, e, c = prob.w, prob.bs, prob.e, prob.c
        m = self.n_muscles
        s = self._gain_scale(prob)
        wb = bs * w[:, None]
        hpp = 2.0 * bs.T @ wb + 2.0 * (prob.mu + prob.mu_ff) * np.eye(m)
        head = hpp[self._head_rows, self._head_cols]
        cols = np.empty((self.n, m + 1))
        cols[:, :m] = 2.0 * wb * (e / s)[:, None]
        cols[:, m] = 2.0 * w
        data = np.concatenate([head, cols.ravel()])
        q_p = 2.0 * wb.T @ c
        if prob.p_ff is not None and prob.mu_ff > 0.0:
            q_p = q_p - 2.0 * prob.mu_ff * prob.p_ff
        q = np.concatenate([q_p, 2.0 * w * (e * c - prob.lam) / s])
        return data, q

    @staticmethod
    def _gain_scale(prob: QPProblem) -> np.ndarray:
        return np.sqrt(prob.e * prob.e + prob.lam)

    def solve(self, theta: np.ndarray, theta_target: np.ndarray,
              omega: np.ndarray | None = None, *, omega_target: np.ndarray | None = None,
              feedforward_pa: np.ndarray | None = None,
              feedforward_weight: float = 0.0) -> QPResult:
        """Solve this period's QP. Never raises on bad numbers: a non-finite input or a
        non-solved status gives ``solved=False`` and the safe pressures. ``omega_target``,
        ``feedforward_pa`` and ``feedforward_weight``: see ``problem`` (tracking)."""
        t0 = time.perf_counter()
        theta = np.asarray(theta, float)
        theta_target = np.asarray(theta_target, float)
        n = self.n
        if (theta.shape != (n,) or theta_target.shape != (n,)
                or not (np.isfinite(theta).all() and np.isfinite(theta_target).all())
                or (omega is not None and not np.isfinite(omega).all())
                or (omega_target is not None
                    and not (np.shape(omega_target) == (n,) and np.isfinite(omega_target).all()))
                or (feedforward_pa is not None
                    and not (np.shape(feedforward_pa) == (self.n_muscles,)
                             and np.isfinite(feedforward_pa).all()))):
            return self._failed("non-finite or mis-shaped state", t0)
        if self.correction is not None:
            self.correction.update(theta, self._last_command_pa)
            if self.correction.wound_up(self.correction_limit_n_m):
                return self._failed(
                    f"{WINDUP_STATUS}: |b| = {self.correction.peak_n_m():.3f} N m exceeds "
                    f"{self.correction_limit_n_m:.3f} N m "
                    f"({self.config.correction_windup_ratio:g} of the muscles' authority); "
                    "the model is too far from the arm to be corrected: calibrate it", t0)
        theta_model = self._model_shape(theta, theta_target)
        try:
            prob = self.problem(theta, theta_target, omega, theta_model,
                                omega_target=omega_target, feedforward_pa=feedforward_pa,
                                feedforward_weight=feedforward_weight)
        except ValueError as exc:
            return self._failed(str(exc), t0)
        data, q = self._hessian_and_q(prob)
        return self._step(prob, data, q, t0)

    def realizability_residual(self, prob: QPProblem, p_hat: np.ndarray,
                               kappa: np.ndarray) -> float:
        """||l - l*||_{L2} / ||l*||_{L2}; the denominator is floored at the l* of a 1 mrad error
        at k_bar, so a state at its target does not divide by zero."""
        gain_term = prob.e * kappa
        r = prob.c + prob.bs @ p_hat + gain_term  # (l - l*) / k_bar
        l_star = (prob.l0 - prob.c) - gain_term  # l* / k_bar: -e k, plus -k_theta e_theta in PD
        num = math.sqrt(r @ (prob.w * r))
        den = max(math.sqrt(l_star @ (prob.w * l_star)), _RESIDUAL_FLOOR_RAD)
        return num / den

def _rebuild_controller(rig: RigParams, config: ControllerParams | None, n_nodes: int | None,
                        eps: float, osqp_settings: dict | None) -> QPController:
    return QPController(rig, config, n_nodes, eps=eps, osqp_settings=osqp_settings)
