"""The receding-horizon plan over the regulators' lag (issue 37): one QP, solved by OSQP, for
the commanded pressures of the next few steps, free of any rig or controller (the horizon
controller, core/controllers/horizon.py, gives it the arm's linearised statics).

The model, per muscle (the same for every channel; docs/model.md, "Tracking over a horizon"):

    dP/dt = (u - P) / tau          the regulator (core/plant.py RegulatorState), while
                                   |u - P| <= S tau (then its slew limit S never binds)
    dQ/dt = (P - Q) / tau_arm      the arm's own lag behind its statics (tau_arm = 0: Q = P)

discretised exactly for a command u held over each step (the matrix exponential, so a plan
of any step length predicts the same pressures the regulator reaches). The shape at the end
of step k is the linearised statics theta_k = theta_model(F_k) + J_k (Q_k - F_k) + d, with F_k
the target's static pressures there, J_k (m, N) the model's response at F_k and d the
measured offset (the estimate less the model's shape at the predicted pressures). The plan
minimises over u_0 .. u_{K-1}

    sum_k |theta_k - theta*_k|^2 + rho |Q_k - F_k|^2 + r |u_k - u_{k-1}|^2

subject to 0 <= u_k <= u_max and |u_k - P_k| <= S tau (which keeps the plant on the linear
lag the plan assumes, and implies the slew |P_{k+1} - P_k| <= S h_k). Pressures are in kPa
inside the QP (the Hessian's entries near 1 for OSQP's tolerances), Pa outside."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sp

__all__ = ["LagModel", "LagHorizonPlanner", "Plan"]

_KPA = 1e3


@dataclass(frozen=True)
class LagModel:
    """The lag cascade of the module's doc: ``tau_s`` the regulators', ``arm_tau_s`` the arm's
    (0: none), ``slew_pa_s`` the regulators' slew limit S."""

    tau_s: float
    slew_pa_s: float
    arm_tau_s: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tau_s) and self.tau_s > 0):
            raise ValueError(f"tau_s must be > 0 s, got {self.tau_s!r}")
        if not (math.isfinite(self.slew_pa_s) and self.slew_pa_s > 0):
            raise ValueError(f"slew_pa_s must be > 0 Pa/s, got {self.slew_pa_s!r}")
        if not (math.isfinite(self.arm_tau_s) and self.arm_tau_s >= 0):
            raise ValueError(f"arm_tau_s must be >= 0 s, got {self.arm_tau_s!r}")

    def step(self, h_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(A (2, 2), B (2,)): x' = A x + B u over h_s with u held, x = (P, Q), exact."""
        if self.arm_tau_s == 0:  # Q = P: the shape follows the regulators' pressure itself
            a = math.exp(-h_s / self.tau_s)
            return np.array([[a, 0.0], [a, 0.0]]), np.array([1.0 - a, 1.0 - a])
        c = np.array([[-1 / self.tau_s, 0.0, 1 / self.tau_s],
                      [1 / self.arm_tau_s, -1 / self.arm_tau_s, 0.0],
                      [0.0, 0.0, 0.0]])
        e = scipy.linalg.expm(c * h_s)
        return e[:2, :2], e[:2, 2]

    def advance(self, x: np.ndarray, u: np.ndarray, h_s: float) -> np.ndarray:
        """x (2, N) after h_s under the commands u (N,)."""
        a, b = self.step(h_s)
        return a @ x + b[:, None] * np.asarray(u, float)[None, :]


@dataclass(frozen=True)
class Plan:
    """A solved plan: ``u_pa`` (K, N) the commands, ``p_pa`` (K + 1, N) the regulators'
    pressures and ``q_pa`` (K + 1, N) the arm's, both from now; ``cost`` the objective's
    value (rad^2); ``status`` OSQP's; ``iterations``."""

    u_pa: np.ndarray
    p_pa: np.ndarray
    q_pa: np.ndarray
    cost: float
    status: str
    iterations: int

    @property
    def solved(self) -> bool:
        return self.status in ("solved", "solved inaccurate")


class LagHorizonPlanner:
    """The QP of the module's doc over steps of ``steps_s`` (K,) seconds (the first is the
    control period: its command is the one applied), for N muscles with limits ``u_max_pa``
    (N,). ``rho`` (rad^2 per kPa^2) pulls Q toward the target's static pressures where the
    shape does not decide them (two antagonists co-contracting); ``r`` (rad^2 per kPa^2) prices
    each change of command. Set up once (the sparsity fixed), updated and warm-started each
    call (OSQP keeps the last solution)."""

    def __init__(self, model: LagModel, steps_s: Sequence[float], u_max_pa: Sequence[float],
                 rho: float, r: float, eps: float = 1e-5, max_iter: int = 4000) -> None:
        h = np.asarray(steps_s, float)
        if h.ndim != 1 or h.size < 1 or not np.all(np.isfinite(h)) or np.any(h <= 0):
            raise ValueError("steps_s must be positive step lengths (s)")
        umax = np.asarray(u_max_pa, float)
        if umax.ndim != 1 or umax.size < 1 or not np.all(np.isfinite(umax)) or np.any(umax <= 0):
            raise ValueError("u_max_pa must be positive limits (Pa), one per muscle")
        if not (math.isfinite(rho) and rho >= 0 and math.isfinite(r) and r >= 0):
            raise ValueError(f"rho and r must be >= 0, got {rho!r}, {r!r}")
        self.model = model
        self.h = h
        self.k = h.size
        self.n = umax.size
        self.u_max_kpa = umax / _KPA
        self.rho, self.r = float(rho), float(r)
        self.band_kpa = model.slew_pa_s * model.tau_s / _KPA  # S tau: the lag's linear band
        self._lift()
        kn = self.k * self.n
        # The Hessian's parts that do not move with the phase: rho's and r's.
        self._gq_full = np.kron(self._gq[1:], np.eye(self.n))
        self._diff = np.eye(kn) - np.eye(kn, k=-self.n)  # u_k - u_{k-1}
        self._fixed_hess = (self.rho * self._gq_full.T @ self._gq_full
                            + self.r * self._diff.T @ self._diff)
        # Constraints on u (kn): the box, then u_k - P_k (P_k affine in u_0..u_{k-1}).
        gap = np.eye(self.k) - self._gp[:-1]  # rows k: u_k - (G_P u)_k
        a = sp.vstack([sp.identity(kn), sp.csc_matrix(np.kron(gap, np.eye(self.n)))])
        self._a = sp.csc_matrix(a)
        # The Hessian is dense: its whole upper triangle is the pattern, set up with explicit
        # zeros off the diagonal so that every later update keeps it (OSQP requires that).
        rows, cols = np.triu_indices(kn)
        pattern = sp.csc_matrix((np.where(rows == cols, 1.0, 0.0), (rows, cols)),
                                shape=(kn, kn))
        pattern.sort_indices()
        self._p_rows = pattern.indices.copy()
        self._p_cols = np.repeat(np.arange(kn), np.diff(pattern.indptr))
        self._solver = osqp.OSQP()
        self._solver.setup(P=pattern, q=np.zeros(kn), A=self._a, l=np.zeros(2 * kn),
                           u=np.ones(2 * kn), eps_abs=eps, eps_rel=eps, max_iter=max_iter,
                           warm_starting=True, polishing=False, verbose=False,
                           adaptive_rho=True)

    def _lift(self) -> None:
        """The scalar system's lifting: P_k, Q_k (k = 0..K) = phi x_0 + G u (per muscle)."""
        k = self.k
        steps = [self.model.step(float(hk)) for hk in self.h]
        phi = np.zeros((k + 1, 2, 2))
        phi[0] = np.eye(2)
        g = np.zeros((k + 1, 2, k))
        for i, (a, b) in enumerate(steps):
            phi[i + 1] = a @ phi[i]
            g[i + 1] = a @ g[i]
            g[i + 1][:, i] += b
        self._phi = phi
        self._gp, self._gq = g[:, 0, :], g[:, 1, :]  # (K + 1, K)

    def _upper(self, h: np.ndarray) -> np.ndarray:
        """The upper triangle of h in the pattern's csc data order."""
        return h[self._p_rows, self._p_cols]

    def solve(self, x0_pa: np.ndarray, last_u_pa: np.ndarray, jac_rad_pa: np.ndarray,
              ff_pa: np.ndarray, miss_rad: np.ndarray) -> Plan:
        """The plan from the state ``x0_pa`` (2, N) (the regulators' and the arm's pressures
        now), the last command (N,), and per step end k = 1..K: ``jac_rad_pa`` (K, m, N) the
        model's response J_k, ``ff_pa`` (K, N) the target's static pressures F_k and
        ``miss_rad`` (K, m) theta_model(F_k) + d - theta*_k (what remains at Q = F)."""
        k, n = self.k, self.n
        x0 = np.asarray(x0_pa, float) / _KPA
        jac = np.asarray(jac_rad_pa, float) * _KPA
        ff = np.asarray(ff_pa, float) / _KPA
        miss = np.asarray(miss_rad, float)
        m = jac.shape[1]
        # Q (K, N) at the step ends: free (x0) + G_Q u; the shapes' residual is linear in u.
        q_free = np.einsum("kj,jn->kn", self._phi[1:, 1, :], x0)
        p_free = np.einsum("kj,jn->kn", self._phi[:, 0, :], x0)
        gq = self._gq[1:]  # (K, K)
        # Each step's residual J_k (Q_k - F_k): rows (k, m), columns (j, n).
        big_g = np.einsum("kj,kmn->kmjn", gq, jac).reshape(k * m, k * n)
        c0 = (np.einsum("kmn,kn->km", jac, q_free - ff) + miss).reshape(k * m)
        q0 = (q_free - ff).reshape(k * n)
        d0 = np.zeros(k * n)
        d0[:n] = -np.asarray(last_u_pa, float) / _KPA
        hess = big_g.T @ big_g + self._fixed_hess
        lin = big_g.T @ c0 + self.rho * self._gq_full.T @ q0 + self.r * self._diff.T @ d0
        hess = 2.0 * hess
        lin = 2.0 * lin
        const = float(c0 @ c0 + self.rho * q0 @ q0 + self.r * d0 @ d0)
        # The gap rows are u_k - (G_P u)_k, whose bound is p_free_k +- S tau.
        lo = np.concatenate([np.zeros(k * n), (p_free[:-1] - self.band_kpa).reshape(k * n)])
        hi = np.concatenate([np.tile(self.u_max_kpa, k),
                             (p_free[:-1] + self.band_kpa).reshape(k * n)])
        self._solver.update(Px=self._upper(hess), q=lin, l=lo, u=hi)
        res = self._solver.solve(raise_error=False)
        status = str(res.info.status)
        x = res.x
        if x is None or not np.all(np.isfinite(x)):
            x = np.clip(np.tile(ff[0], k), 0.0, np.tile(self.u_max_kpa, k))
            status = status if status != "solved" else "no solution"
        x = np.clip(x, 0.0, np.tile(self.u_max_kpa, k))  # OSQP's tolerance, not past the box
        u = x.reshape(k, n)
        p = p_free + self._gp @ u
        q = np.concatenate([x0[1][None, :], q_free + gq @ u])
        cost = float(0.5 * x @ hess @ x + lin @ x + const)
        return Plan(u * _KPA, p * _KPA, q * _KPA, cost, status, int(res.info.iter))
