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
with D the first difference (joint i's moment acts on segments i-1 and i). Stepped by
variable-step BDF2 (implicit, second order, L-stable) with Newton iterations on the exact
Jacobian: the muscle law's stiffness would need ~40 us steps explicitly, and backward Euler at
the loop's 33 ms damped the pendulum modes enough to halve the settling time. Each period is cut
into one or two sub-steps by a local error estimate (docs/model.md, "Plant").
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.linalg.lapack import dgetrf, dgetrs

from core.kinematics import Grid, centreline
from core.models import RodModel
from core.params import RigParams

__all__ = ["Plant", "RegulatorState", "chain_w", "lag_with_slew", "perturbed_rig"]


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


# Sub-steps per call of ``Plant.step`` at most (the error control's ceiling).
_MAX_SUBSTEPS = 2
# Newton stops when theta is known to this, rad: 1 % of the sub-stepping's local error bound.
_NEWTON_TOL_RAD = 1e-6


def _extrapolate(states: list[tuple[np.ndarray, np.ndarray, float]],
                 t: float) -> tuple[np.ndarray, np.ndarray]:
    """(theta, omega) at time t by the Lagrange polynomial through the given (theta, omega, t)
    states (one, two or three of them: constant, linear, quadratic)."""
    times = [s[2] for s in states]
    theta, omega = np.zeros_like(states[0][0]), np.zeros_like(states[0][1])
    for i, (th, om, ti) in enumerate(states):
        w = 1.0
        for j, tj in enumerate(times):
            if j != i:
                w *= (t - tj) / (ti - tj)
        theta += w * th
        omega += w * om
    return theta, omega


def lag_with_slew(p0_pa: np.ndarray, target_pa: np.ndarray, time_constant_s: float,
                  slew_rate_pa_s: float, times_s: np.ndarray) -> np.ndarray:
    """The exact pressure of dp/dt = clip((u - p) / tau, -S, S) from p0 under a constant
    setpoint u, at each of ``times_s`` (k,): (k, N). While the gap |u - p| exceeds S tau the
    slew limit binds and p moves at S; from then on the lag decays the gap, S tau e^{-t/tau}.
    Exact at any time, so stepping it in any cut of a period gives the same pressures."""
    p0 = np.asarray(p0_pa, float)[None, :]
    u = np.asarray(target_pa, float)[None, :]
    t = np.asarray(times_s, float)[:, None]
    gap = u - p0
    sign = np.sign(gap)
    band = slew_rate_pa_s * time_constant_s  # the gap below which the lag alone acts
    t_slew = np.maximum(np.abs(gap) - band, 0.0) / slew_rate_pa_s
    slewing = t < t_slew
    start_gap = np.minimum(np.abs(gap), band)  # the gap when the lag takes over
    lagged = u - sign * start_gap * np.exp(-(t - t_slew) / time_constant_s)
    return np.where(slewing, p0 + sign * slew_rate_pa_s * t, lagged)


class RegulatorState:
    """One QB3 regulator per muscle: first-order lag toward the setpoint, slew-rate limited,
    integrated exactly over each step (``lag_with_slew``)."""

    def __init__(self, rig: RigParams) -> None:
        self.params = rig.regulator
        self.max_pa = np.array(rig.max_pressures_pa)  # the channel's limit (RigParams)
        self.n = len(rig.muscles)
        self.pressures_pa = np.zeros(self.n)

    def setpoints(self, commanded_pa) -> np.ndarray:
        """The commands a regulator can follow: clamped to its channel's range, NaN -> 0."""
        cmd = np.asarray(commanded_pa, float)[: self.n]
        cmd = np.where(np.isnan(cmd), 0.0, cmd)
        return np.minimum(np.maximum(cmd, 0.0), self.max_pa)

    def profile(self, times_s, commanded_pa) -> np.ndarray:
        """The pressures (k, N) at ``times_s`` after now under a constant command; no change
        of state (the Cosserat plant reads its sub-steps' pressures from this)."""
        return lag_with_slew(self.pressures_pa, self.setpoints(commanded_pa),
                             self.params.time_constant_s, self.params.slew_rate_pa_s,
                             np.atleast_1d(times_s))

    def step(self, dt: float, commanded_pa) -> np.ndarray:
        out = self.profile(dt, commanded_pa)[0]
        self.pressures_pa = out
        return out


def chain_w(segment_mass_kg: float, n: int, ds_m: float) -> np.ndarray:
    """(n, n) the chain's translational inertia coupling, times ds^2: W_kj = sum_l m c_lk c_lj
    with c_lk = 1 (k < l), 1/2 (k = l): the segment centres beyond both k and j, each
    segment's own centre half a segment past its joint (the planar and the 3D chain's)."""
    m = segment_mass_kg
    idx = np.arange(n)
    w = m * (n - 1 - np.maximum.outer(idx, idx) + 0.5)
    w[idx, idx] = m * (n - 1 - idx + 0.25)
    return w * ds_m**2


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
        self._w = chain_w(m, n, grid.ds)
        rod = self.true_rig.rod
        inertia = m * grid.ds**2 / 12.0 + rod.density_kg_m3 * rod.second_moment_m4 * grid.ds
        self._inertia_diag = np.diag(np.full(n, inertia))
        # Segment k gets -tau_k + tau_{k+1} from the joint moments tau: the matrix I - E_+.
        self._dt = np.eye(n) - np.eye(n, k=1)
        self._c_joint = self.true_rig.plant.joint_damping_n_m_s * (self._dt @ self._dt.T)
        # Linear drag per unit length on every segment centre: C = (c ds / m) M_trans.
        self._air = self.true_rig.plant.air_damping_n_s_m2 * grid.ds / m
        self.substeps_halved = 0
        self._diag = (np.arange(n), np.arange(n))
        self._reset_stepper()

    def _reset_stepper(self) -> None:
        # The last two states (theta, omega, t) before the current one: BDF2's second point
        # and the predictor's third; the last period's sub-step count and error estimate.
        self._history: list[tuple[np.ndarray, np.ndarray, float]] = []
        self._substeps = 0
        self._error_rad = 0.0

    @property
    def grid(self) -> Grid:
        return self.model.grid

    @property
    def substeps(self) -> int:
        """How many sub-steps the last ``step`` took (the error control's choice)."""
        return self._substeps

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
        self.regulators.pressures_pa = (np.zeros(self.regulators.n) if pressures_pa is None
                                        else np.asarray(pressures_pa, float).copy())
        self.time_s = 0.0
        self._reset_stepper()

    def _newton_system(self, th: np.ndarray, om: np.ndarray, om_base: np.ndarray,
                       he: float, p: np.ndarray, jacobian: bool = True
                       ) -> tuple[np.ndarray, np.ndarray | None]:
        """The implicit step's equation G(w+) = M(theta+)(w+ - w^) - h' F(theta+, w+) with
        theta+ = theta^ + h' w+, and its exact Jacobian dG/dw+ (n, n).

        F = -D R(theta, P) - S (w o w) - (C_joint + c_air Mt) w, with Mt = W o cos(theta_k -
        theta_j) and S = W o sin(theta_k - theta_j). The Jacobian keeps the configuration's
        terms (dM/dtheta, the centrifugal and drag terms' dependence on theta and w) besides
        the joint moments' stiffness: without them Newton converges only linearly during a fast
        swing and the step gets halved."""
        # cos/sin(theta_k - theta_j) from n sines and cosines: 2n trig calls instead of 2n^2.
        c, s = np.cos(th), np.sin(th)
        cos_d = np.outer(c, c)
        cos_d += np.outer(s, s)
        sin_d = np.outer(s, c)
        sin_d -= np.outer(c, s)
        m_trans = self._w * cos_d  # C in the docstring's terms, without the rotational part
        s_mat = self._w * sin_d
        mass = m_trans + self._inertia_diag
        om2 = om * om
        damping = self._c_joint + self._air * m_trans
        v = om - om_base
        force = -(self._dt @ self.model.residual(th, p)) - s_mat @ om2 - damping @ om
        g = mass @ v - he * force
        if not jacobian:
            return g, None
        # d(M v)/dtheta and d(c_air Mt w)/dtheta share the pattern S o x - diag(S x).
        y = v + he * self._air * om
        j_config = s_mat * y[None, :]
        j_config[self._diag] -= s_mat @ y
        # d(S (w o w))/dtheta = diag(Mt w^2) - Mt o w^2 (the diagonal's sin(0) is constant).
        j_centrifugal = -m_trans * om2[None, :]
        j_centrifugal[self._diag] += m_trans @ om2
        stiffness = self._dt @ self.model.residual_jacobian(th, p)
        jac = (mass + he * (damping + 2.0 * s_mat * om[None, :] + j_config)
               + he * he * (stiffness + j_centrifugal))
        return g, jac

    def _substep(self, h: float, depth: int = 0) -> float:
        """One implicit step of length h by variable-step BDF2 (second order, L-stable: it damps
        the muscle law's stiff modes and barely touches the ~1-3 Hz pendulum modes), backward
        Euler for the first step after a reset. With r = h / h_n (h_n the last step),

            theta+ = theta^ + h' w+,   M(theta+) (w+ - w^) = h' F(theta+, w+),
            x^ = ((1 + r)^2 x_n - r^2 x_{n-1}) / (1 + 2r),   h' = h (1 + r) / (1 + 2r)

        ((x_n, h) for Euler), solved for w+ by Newton with the exact Jacobian. Where Newton does
        not converge (a kink of the muscle law crossed), the step is halved. Returns the local
        error estimate of theta, rad: |theta+ - the quadratic extrapolation of the last three
        states| / 6 (BDF2's error constant 2/9 against the predictor's 1), 0 when the history is
        too short to tell."""
        th0, om0, t0 = self.theta, self.omega, self.time_s
        hist = self._history
        if hist:
            th1, om1, t1 = hist[-1]
            r = h / (t0 - t1)
            th_base = ((1.0 + r) ** 2 * th0 - r * r * th1) / (1.0 + 2.0 * r)
            om_base = ((1.0 + r) ** 2 * om0 - r * r * om1) / (1.0 + 2.0 * r)
            he = h * (1.0 + r) / (1.0 + 2.0 * r)
        else:
            th_base, om_base, he = th0, om0, h
        # First guess: w extrapolated through the last states (the better the guess, the fewer
        # Newton iterations during a swing); theta's extrapolation is the error estimate's.
        th_pred, om = _extrapolate([*hist, (th0, om0, t0)], t0 + h)
        p = self.regulators.pressures_pa
        converged = False
        last, rate_last = 0.0, 1.0  # no contraction rate before the second update
        factor = None
        for _ in range(8):
            # Simplified Newton: the Jacobian and its LU factors are kept while the updates
            # shrink fast (rate < 0.1), rebuilt otherwise; the tail of a swing then costs one
            # residual and one back-substitution per extra iteration.
            refresh = factor is None or rate_last > 0.1
            g, jac = self._newton_system(th_base + he * om, om, om_base, he, p, refresh)
            if refresh:
                # LAPACK directly: scipy.linalg's wrappers cost more than the 30 x 30 solve.
                factor = dgetrf(jac, overwrite_a=True)[:2]
            delta = dgetrs(factor[0], factor[1], g)[0]
            # Cap one update at 0.2 rad of theta: far from the solution (a kink of the muscle
            # law between guess and answer) a full Newton step can throw the chain around.
            big = float(np.max(np.abs(delta))) * he
            if big > 0.2:
                delta *= 0.2 / big
            om = om - delta
            # Converged when theta's remaining error is below _NEWTON_TOL_RAD, estimated from the
            # contraction rate of the updates (Hairer & Wanner's criterion for implicit
            # steps): with the exact Jacobian a quadratic tail is accepted one iteration early.
            size = float(np.max(np.abs(delta))) * he
            rate = size / last if last > 0.0 else 1.0
            if size < _NEWTON_TOL_RAD or (rate < 1.0
                                          and rate / (1.0 - rate) * size < _NEWTON_TOL_RAD):
                converged = True
                break
            # After the first update there is no rate yet: keep the Jacobian for one more.
            rate_last = rate if last > 0.0 else 0.0
            last = size
        if not converged and depth < 4:
            self.substeps_halved += 1
            return max(self._substep(h / 2, depth + 1), self._substep(h / 2, depth + 1))
        self._history = [*hist[-1:], (th0, om0, t0)]
        self.omega = om
        self.theta = th_base + he * om
        self.time_s = t0 + h
        if len(hist) < 2:
            return 0.0
        return float(np.max(np.abs(self.theta - th_pred))) / 6.0

    def step(self, dt: float, commanded_pressures_pa) -> None:
        """Advance by ``dt`` seconds with the regulators driven toward the commanded pressures.

        The period is cut into equal sub-steps, as many as the last period's local error
        estimate asks for to stay below ``plant.step_error_rad`` (one while the arm holds, two
        or three in a fast swing), never longer than ``plant.max_step_s``."""
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        pp = self.rig.plant
        n_min = max(1, int(np.ceil(dt / pp.max_step_s - 1e-9)))
        # BDF2's local error goes as h^3: the sub-step that would have met the tolerance.
        if self._error_rad > 0.0 and self._substeps:
            want = self._substeps * (self._error_rad / pp.step_error_rad) ** (1.0 / 3.0)
        else:
            want = 1.0
        # At most doubling or halving from one period to the next (variable-step BDF2 is
        # zero-stable for step ratios below 1 + sqrt 2); a little hysteresis against chatter.
        n_sub = int(np.ceil(want - 0.2))
        if self._substeps:
            n_sub = min(max(n_sub, (self._substeps + 1) // 2), 2 * self._substeps)
        n_sub = min(max(n_sub, n_min), _MAX_SUBSTEPS)
        h = dt / n_sub
        err = 0.0
        for _ in range(n_sub):
            self.regulators.step(h, commanded_pressures_pa)
            err = max(err, self._substep(h))
        self._error_rad, self._substeps = err, n_sub

    def settle(self, commanded_pressures_pa, duration_s: float = 10.0, dt: float = 0.02) -> None:
        """Run with fixed commands for ``duration_s``."""
        for _ in range(int(round(duration_s / dt))):
            self.step(dt, commanded_pressures_pa)
