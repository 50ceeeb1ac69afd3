"""A cone for the 3D arm (issue 38): the tip circling, the bend direction turning around the
ring at ``f`` with a fixed bend magnitude, as target shapes of the model's statics; and its
tracking trial on the 3D PyElastica rod (or the 3D chain twin: ``Trial3DSpec.plant``), beside
core.experiments3d.run_trial3d.

The pressure law (``cone_trajectory``) is the model's inverse statics for a bend direction and a
magnitude, not a closed-form law of the phase. Two closed forms were tried on the nominal
three-muscle ring (torsion100, 4 kPa) and neither gives a cone: the raised cosine
P_i = m/2 (1 + cos(psi - phi_i)), exact in the linear moment model (sum P_i n_i = 3m/4 u_psi),
turns the tip tangent 80 deg toward a muscle and 180 deg between two, and the bracket law
(the two muscles either side of psi, P n_a + P n_b = m u_psi) 111 deg toward a muscle and
144 deg between (4 + 4 kPa), the tip's azimuth off psi by up to 29 deg (the muscle law is
strongly nonlinear: a bend between two muscles contracts each by half, so each keeps more
force). So at each of K phases psi_k = phi_1 + 2 pi k / K the law is
the bracket law's shape, P = s m w(psi'), w_a = sin(120 deg - |a|) / sin(120 deg) on the two
muscles bracketing psi' (angle a from each, zero on the others), with (psi', s) found by
Newton on the statics so that the equilibrium's tip lies at azimuth psi_k and its bend, the
summed angle of the joints' bends (the tip tangent's turn from the clamp, unfolded past
180 deg), equals the bend of m on one muscle alone (the posture trials' "on 1 @ m" target).
So the tip tangent keeps its angle to the clamp's axis and its direction turns uniformly: a
cone of tip tangents, the tip's azimuth turning 2 pi per cycle. The tip's distance from the
axis is not constant (at 4 kPa, torsion100: 178 mm on a muscle, 116 mm between two; the tip
48 mm lower there): a cone of constant tip radius (``size="radius"``) is not reachable at
4 kPa, since a bend between two muscles never brings the tip further than ~152 mm out. The
pressures are continuous in psi (C0 where psi passes a muscle and the trailing one hands
over) and each phase says whether its shape is a stable equilibrium (``stable``).

Between phases (``Cone3D.at``) the segment rotations are interpolated geodesically between the
neighbours, R(t) = R_k exp(alpha log(R_k^T R_k+1)), so the target's body angular rate is
log(R_k^T R_k+1) K f per segment (constant within an interval); the markers are frames_at of
the interpolated rotations (the shapes between phases are near, not exactly, equilibria).

The trial (``run_tracking3d``): core.experiments3d.run_trial3d's loop (the same plant, seed,
noise, estimate and error) with the target of time t; the controller is given the target of
t + ``lead_s`` (aiming ahead by the regulators' lag, as the planar tracking's lead;
0 = no lead), the error is against the target of t; optionally (``feedforward_weight``) the
QP is pulled toward the cone's own statics pressures of that time (the planar tracking's
feedforward, carried to core/controller3d.py). Summary: the per-cycle RMS of ||e|| (estimate
and truth; the first cycle is the start from rest), the RMS after the first cycle, and the
tip's phase lag.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.controllers.tracking import cycle_rms
from core.experiments3d import Trial3DSpec, error_norm3d, estimate_rotations, trial_parts
from core.params import RigParams
from core.plant import perturbed_rig
from core.rod3d import MuscleLayout3D, Rod3DParams, Statics3D, frames_at, so3_exp, so3_log
from core.target3d import bracket_weights

__all__ = ["Cone3D", "ConeTarget", "bracket_weights", "bend_angle", "tip_azimuth",
           "cone_trajectory", "run_tracking3d"]


def bend_angle(model, rotations: np.ndarray) -> float:
    """The summed angle of the joints' bends (rad; the twist left out): for a bend in one
    direction the tip tangent's turn, unfolded past 180 deg."""
    u = model.joint_rotation_vectors(rotations)
    return float(np.sum(np.hypot(u[:, 0], u[:, 1])))


def tip_azimuth(tip_m) -> float:
    return math.atan2(float(tip_m[1]), float(tip_m[0]))


@dataclass(frozen=True)
class ConeTarget:
    rotations: np.ndarray  # (n, 3, 3)
    markers: np.ndarray  # (m, 3, 3)
    omega: np.ndarray  # (n, 3) body angular rate of the target, rad/s
    pressures_pa: np.ndarray  # (N,) the statics' pressures, interpolated linearly


@dataclass(frozen=True)
class Cone3D:
    """K precomputed target shapes around the cone (phase k at t = k / (K f)), interpolated
    in time (``at``)."""

    frequency_hz: float
    phases_rad: np.ndarray  # (K,) the tip azimuths asked for
    rotations: np.ndarray  # (K, n, 3, 3)
    markers: np.ndarray  # (K, m, 3, 3)
    pressures_pa: np.ndarray  # (K, N)
    tips_m: np.ndarray  # (K, 3)
    bends_rad: np.ndarray  # (K,)
    stable: tuple[bool, ...]
    magnitude_pa: float
    reference_bend_rad: float
    grid: object
    clamp: np.ndarray

    @property
    def k(self) -> int:
        return len(self.phases_rad)

    @property
    def cycle_s(self) -> float:
        return 1.0 / self.frequency_hz

    def at(self, t_s: float) -> ConeTarget:
        x = (float(t_s) * self.frequency_hz * self.k) % self.k
        i = int(math.floor(x)) % self.k
        j = (i + 1) % self.k
        alpha = x - math.floor(x)
        r0 = self.rotations[i]
        u = so3_log(np.swapaxes(r0, -1, -2) @ self.rotations[j])  # (n, 3) body frame
        rot = r0 @ so3_exp(alpha * u) if alpha > 0 else r0.copy()
        omega = u * (self.k * self.frequency_hz)
        p = (1 - alpha) * self.pressures_pa[i] + alpha * self.pressures_pa[j]
        return ConeTarget(rot, frames_at(self.grid, rot, self.clamp), omega, p)


def cone_trajectory(rig: RigParams, layout: MuscleLayout3D, magnitude_pa: float,
                    frequency_hz: float, k: int = 36, *, rod3d: Rod3DParams | None = None,
                    n_nodes: int | None = None, size: str = "bend",
                    tol_rad: float = 1e-4, max_iter: int = 20,
                    max_step_rad: float = math.radians(10.0)) -> Cone3D:
    """The cone of bend magnitude that of ``magnitude_pa`` on muscle 1 alone, turning at
    ``frequency_hz`` from muscle 1's direction, at ``k`` phases (see the module's doc). The
    model's statics with the arm's law and the rig's [plant] scales, as target_from_statics."""
    if not (np.isfinite(frequency_hz) and frequency_hz > 0):
        raise ValueError(f"frequency_hz must be positive, got {frequency_hz!r}")
    if not (np.isfinite(magnitude_pa) and magnitude_pa > 0):
        raise ValueError(f"magnitude_pa must be positive, got {magnitude_pa!r}")
    if layout.n < 3 or k < 3:
        raise ValueError(f"a cone needs >= 3 muscles and >= 3 phases, got {layout.n}, {k}")
    statics = Statics3D(perturbed_rig(rig), layout, n_nodes, slack_muscles=False, rod3d=rod3d)
    model = statics.model
    pmax = np.array(rig.max_pressures_pa, float)
    phi1 = float(layout.angles_rad[0])
    ref = statics.solve(bracket_weights(layout, phi1) * magnitude_pa)
    ref_bend = bend_angle(model, ref.rotations)
    if size not in ("radius", "bend"):
        raise ValueError(f"size must be 'radius' or 'bend', got {size!r}")

    def size_of(shp):
        return (math.hypot(shp.tip_m[0], shp.tip_m[1]) if size == "radius"
                else bend_angle(model, shp.rotations))

    ref_size = size_of(ref)

    # Each solve continues from the last accepted equilibrium (its pressures are near), which
    # is the same stable equilibrium as from the straight rod on this path (checked in
    # tests/core/test_tracking3d.py) at a fraction of the cost.
    start = {"rot": None, "p": None}

    def shape_at(x):
        p = np.clip(x[1] * magnitude_pa * bracket_weights(layout, x[0]), 0.0, pmax)
        shp = statics.solve(p, rotations0=start["rot"], p0=start["p"])
        return shp, p

    def resid(shp, psi):
        return np.array([math.remainder(tip_azimuth(shp.tip_m) - psi, 2 * math.pi),
                         size_of(shp) / ref_size - 1.0])

    phases = phi1 + 2 * math.pi * np.arange(k) / k
    # Continuation in the azimuth, in sub-steps of at most ``max_step_rad`` (near a muscle the
    # tip's azimuth moves fast with the second muscle's pressure, so a far start diverges),
    # each from the last two solutions' extrapolation, Newton's step capped.
    sub = max(1, int(math.ceil(2 * math.pi / k / max_step_rad)))
    rots, pres, tips, bends, stable = [], [], [], [], []
    hist = [np.array([phi1, 1.0])]
    for n_phase in range(k):
        for j in range(sub if n_phase else 1):
            psi = phases[n_phase] - (sub - 1 - j) * (2 * math.pi / k / sub) if n_phase else phi1
            x = (2 * hist[-1] - hist[-2]) if len(hist) > 1 else hist[-1].copy()
            shp, p = shape_at(x)
            r = resid(shp, psi)
            for it in range(max_iter + 1):
                if abs(r[0]) < tol_rad and abs(r[1]) < tol_rad:
                    break
                if it == max_iter:
                    raise RuntimeError(f"cone phase {n_phase}: the statics did not reach the "
                                       f"bend (residuals {r.tolist()})")
                jac = np.empty((2, 2))
                for c in (0, 1):
                    xh = x.copy()
                    xh[c] += 1e-4
                    jac[:, c] = (resid(shape_at(xh)[0], psi) - r) / 1e-4
                step = np.linalg.lstsq(jac, r, rcond=None)[0]
                step *= min(1.0, 0.15 / max(abs(step[0]), 1e-12), 0.25 / max(abs(step[1]), 1e-12))
                x = x - step
                shp, p = shape_at(x)
                r = resid(shp, psi)
            hist = [hist[-1], x]
            start["rot"], start["p"] = shp.rotations, np.asarray(p, float)
        rots.append(shp.rotations)
        pres.append(p)
        tips.append(np.asarray(shp.tip_m, float))
        bends.append(bend_angle(model, shp.rotations))
        stable.append(bool(shp.stable))
    rots = np.array(rots)
    grid = model.grid
    clamp = model.clamp_rotation
    markers = np.array([frames_at(grid, r, clamp) for r in rots])
    return Cone3D(float(frequency_hz), phases, rots, markers, np.array(pres), np.array(tips),
                  np.array(bends), tuple(stable), float(magnitude_pa), ref_bend, grid, clamp)


def run_tracking3d(rig: RigParams, layout: MuscleLayout3D, cone: Cone3D, spec: Trial3DSpec,
                   rod3d: Rod3DParams | None = None, *, lead_s: float = 0.0,
                   feedforward_weight: float = 0.0, hold_first: bool = False,
                   record_every: int = 3, feedforward_corrected: bool = False) -> dict:
    """One tracking trial from rest at zero pressure along ``cone`` for ``spec.duration_s``
    (see the module's doc; ``spec.hold_s`` is unused). ``hold_first``: a check, the controller
    aims at the first target throughout while the error is still against the moving one.
    ``feedforward_weight`` > 0: the QP is pulled toward the cone's statics pressures of the
    aimed-at time (core/controller3d.py; the planar tracking's feedforward, P_ff(t + lead)).
    The controller keeps the nominal model; the model correction is off unless the spec asks.
    ``feedforward_corrected``: with the correction on, the feedforward's pressures are the
    corrected model's (core/controller3d.py ``_corrected_feedforward``)."""
    if not (np.isfinite(lead_s) and lead_s >= 0):
        raise ValueError(f"lead_s must be non-negative, got {lead_s!r}")
    if not (np.isfinite(feedforward_weight) and feedforward_weight >= 0):
        raise ValueError(f"feedforward_weight must be non-negative, got {feedforward_weight!r}")
    ff = {}
    config, ctrl, plant, rng = trial_parts(rig, layout, spec, rod3d)
    grid = ctrl.model.grid
    clamp = ctrl.model.clamp_rotation
    if plant.grid.n != grid.n or cone.rotations.shape[1] != grid.n:
        raise ValueError("the plant's and the cone's grid must be the controller's")
    if cone.pressures_pa.shape[1] != rig.n_muscles:
        raise ValueError("the cone's pressures must be one per muscle of the rig")
    dt = 1.0 / spec.rate_hz
    steps = int(round(spec.duration_s * spec.rate_hz))
    pd = config.mode != "p"
    first = cone.at(0.0)
    t_all, err_all, true_all, lag_all = [], [], [], []
    rec = {"t_s": [], "error": [], "true_error": [], "command_pa": [], "tip_m": [],
           "target_tip_m": []}
    failed = 0
    tip_target = np.zeros(3)
    for k in range(steps):
        t = k * dt
        rot = plant.rotations
        est, markers = estimate_rotations(grid, rot, clamp, rng, spec.noise_rad)
        now = cone.at(t)
        aim = first if hold_first else (cone.at(t + lead_s) if lead_s > 0 else now)
        if feedforward_weight > 0:
            ff = {"feedforward_pa": aim.pressures_pa, "feedforward_weight": feedforward_weight,
                  "feedforward_corrected": feedforward_corrected}
        if pd:
            res = ctrl.solve(est, aim.rotations, plant.omega, omega_target=(
                None if hold_first else aim.omega), **ff)
        else:
            res = ctrl.solve(est, aim.rotations, **ff)
        failed += int(not res.solved)
        err = error_norm3d(markers, now.markers)
        true_err = error_norm3d(frames_at(grid, rot, clamp), now.markers)
        tip = plant.points_m[-1]
        # The target's tip at t: the model's centreline of the interpolated shape.
        tip_target = ctrl.model.centreline(now.rotations)[-1]
        t_all.append(t)
        err_all.append(err)
        true_all.append(true_err)
        lag_all.append(math.remainder(tip_azimuth(tip_target) - tip_azimuth(tip), 2 * math.pi))
        if k % record_every == 0:
            rec["t_s"].append(round(t, 4))
            rec["error"].append(round(err, 5))
            rec["true_error"].append(round(true_err, 5))
            rec["command_pa"].append([round(float(v), 1) for v in res.pressures_pa])
            rec["tip_m"].append([round(float(v), 5) for v in tip])
            rec["target_tip_m"].append([round(float(v), 5) for v in tip_target])
        plant.step(dt, res.pressures_pa)
    t_arr, err_arr, true_arr = np.array(t_all), np.array(err_all), np.array(true_all)
    after = t_arr >= cone.cycle_s - 1e-9

    def rms(v):
        return float(np.sqrt(np.mean(v[after] ** 2))) if after.any() else float("nan")

    lag = np.array(lag_all)
    return {
        "seed": spec.seed, "plant": spec.plant, "lead_s": lead_s,
        "feedforward_weight": feedforward_weight, "hold_first": hold_first,
        "feedforward_corrected": feedforward_corrected,
        "frequency_hz": cone.frequency_hz, "magnitude_kpa": cone.magnitude_pa / 1e3,
        "cycle_rms_error": cycle_rms(t_arr, err_arr, cone.cycle_s),
        "cycle_rms_true_error": cycle_rms(t_arr, true_arr, cone.cycle_s),
        "rms_error_after_first_cycle": rms(err_arr),
        "rms_true_error_after_first_cycle": rms(true_arr),
        "worst_error_after_first_cycle": (float(np.max(err_arr[after])) if after.any()
                                          else float("nan")),
        # The tip's azimuth behind the target's (rad, mean after the first cycle; / 2 pi f:
        # seconds): a positive lag is the arm late.
        "tip_phase_lag_rad": float(np.mean(lag[after])) if after.any() else float("nan"),
        "tip_lag_s": (float(np.mean(lag[after])) / (2 * math.pi * cone.frequency_hz)
                      if after.any() else float("nan")),
        "qp_failures": failed,
        "correction_peak_n_m": (None if ctrl.correction is None
                                else [float(v) for v in ctrl.correction.peak_n_m()]),
        "correction_updates": None if ctrl.correction is None else ctrl.correction.updates,
        **rec,
    }
