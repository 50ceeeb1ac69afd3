"""The paper's experiments (section V) as functions of a rig, on the digital twin.

1. posture convergence: targets are the shapes the plant settles at under a known pressure on one
   muscle; each trial starts from rest at zero pressure with its own seed (sensor noise and small
   parameter perturbations of the plant);
2. the gain lower bound trade-off: convergence time, overshoot and failures against k_bar;
3. shape replication: the pressure the controller settles at against the one that made the
   target;
4. beyond the paper (issue 26): tracking a moving shape, ``run_tracking`` with
   ``core.procedure.TrackingProcedure`` along a ``core.trajectory.Trajectory`` (the static shapes
   of the plant at P(t), ``plant_trajectory``), for the CLI's ``softarm experiment tracking``.

The closed loop is ``core.procedure.TrialProcedure`` (the server's) against
``core.plant.Plant``. The state comes from the plant's theta at the markers plus noise
(``state="truth"``) or from rendered camera frames through the marker estimator
(``state="vision"``). No I/O here: the CLI writes the files.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.controller import QPController
from core.estimation import StateEstimate, truth_estimate
from core.inverse_statics import InverseStatics
from core.kinematics import theta_at
from core.loop import Target, error_norm, target_from_markers, target_from_pressures
from core.params import ControllerParams, RigParams
from core.plant import Plant, perturbed_rig
from core.plants import ELASTICA_PLANTS, PLANTS, is_elastica, make_plant
from core.procedure import FEEDFORWARD_WEIGHT, TrackingProcedure, TrialProcedure
from core.statics import StaticsSolver
from core.tracking import TrackingSummary, tracking_summary
from core.trajectory import Trajectory, periodic_between

__all__ = [
    "TrialSpec",
    "TrialResult",
    "run_trial",
    "plant_target",
    "target_pressures",
    "perturb_rig",
    "static_mismatch",
    "convergence_experiment",
    "TrackingOptions",
    "TrackingResult",
    "plant_trajectory",
    "run_tracking",
    "PD_GAINS",
]


@dataclass(frozen=True)
class TrialSpec:
    """How one simulated trial runs."""

    rate_hz: float = 30.0
    duration_s: float = 15.0
    delay_s: float = 0.0
    noise_rad: float = 0.01
    state: str = "truth"  # "truth" | "vision"
    hold_s: float = 0.5
    seed: int = 0
    perturbation: float = 0.05  # relative std of the plant's E and muscle force per seed
    plant: str = "chain"  # one of core.plants.PLANTS (chain, elastica, elastica-endclamp)
    # A named controller (issue 37: core.controllers.registry.ControllerChoice) for posture
    # trials; None: the paper's QP (TrialProcedure), as before.
    controller: Any = None

    def __post_init__(self) -> None:
        if self.state not in ("truth", "vision"):
            raise ValueError(f"state must be 'truth' or 'vision', got {self.state!r}")
        if self.plant not in PLANTS:
            raise ValueError(f"plant must be one of {', '.join(PLANTS)}, got {self.plant!r}")
        for name in ("rate_hz", "duration_s", "hold_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v!r}")
        for name in ("delay_s", "noise_rad", "perturbation"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be non-negative, got {v!r}")


@dataclass
class TrialResult:
    """One trial's time series and summary (SI units)."""

    seed: int
    target: Target
    t_s: np.ndarray
    error: np.ndarray
    command_pa: np.ndarray  # (k, N)
    measured_pa: np.ndarray  # (k, N)
    theta_final_markers_rad: np.ndarray
    converged: bool
    time_to_converge_s: float | None
    final_error: float
    overshoot_rad: float
    final_pressures_pa: np.ndarray
    faults: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        tp = self.target.pressures_pa
        return {
            "seed": self.seed,
            "target_pressure_kpa": None if tp is None else [v / 1e3 for v in tp],
            "converged": self.converged,
            "time_to_converge_s": self.time_to_converge_s,
            "final_error": self.final_error,
            "overshoot_rad": self.overshoot_rad,
            "final_pressures_kpa": (self.final_pressures_pa / 1e3).round(4).tolist(),
            "faults": len(self.faults),
        }


def perturb_rig(rig: RigParams, seed: int, relative_std: float) -> RigParams:
    """The plant a seed draws: E and the muscles' force scaled by 1 + N(0, std) (clipped to
    +-3 std). The controller keeps the nominal model, as on the real arm."""
    if relative_std <= 0:
        return rig
    rng = np.random.default_rng([seed, 7919])
    e_scale, f_scale = 1.0 + np.clip(rng.normal(0.0, relative_std, 2), -3 * relative_std,
                                     3 * relative_std)
    plant = dataclasses.replace(
        rig.plant,
        youngs_modulus_scale=rig.plant.youngs_modulus_scale * float(e_scale),
        muscle_force_scale=rig.plant.muscle_force_scale * float(f_scale),
    )
    return rig.replace(plant=plant)


def plant_target(rig: RigParams, pressures_pa, plant: str = "chain") -> Target:
    """The shape the arm settles at under known pressures, as the paper recorded its targets:
    the rig's plant ([plant] section applied, no per-seed perturbation), so a mis-specified
    model is not handed an unreachable target. The chain plant's equilibria are exactly the
    statics' of its own muscle law (tests/core/test_plant.py), so the statics gives them without
    simulating. That law, not the controller's slack one: where a muscle would be contracted
    past eps_max (the kink between two sections bent opposite ways) the slack law lets gravity
    fold the joint, the arm's chambers do not. The Cosserat rod's equilibria are its own
    (core.plant_elastica.settled_theta), with the clamp the named rod has."""
    if is_elastica(plant):
        from core.plant_elastica import settled_theta

        # The rig as given: the Cosserat plant applies the [plant] scales itself (as the
        # trial's plant does), so passing perturbed_rig(rig) here applied them twice.
        theta, grid = settled_theta(rig, pressures_pa, centred_clamp=ELASTICA_PLANTS[plant])
        target = target_from_markers(StaticsSolver(rig).model.grid, theta_at(grid, theta),
                                     "pressure")
        return dataclasses.replace(target, pressures_pa=tuple(float(v) for v in pressures_pa))
    return target_from_pressures(StaticsSolver(perturbed_rig(rig), slack_muscles=False),
                                 pressures_pa)


def static_mismatch(rig: RigParams, target: Target) -> float | None:
    """How far the arm's own shape at the target's pressures is from the controller's model
    there, in the paper's error metric (``error_norm`` over the markers, rad): the model's
    statics (the rig without its [plant] section, the controller's slack muscle law) against
    the target (the plant's settled shape, ``plant_target``). The P form's steady offset
    e = delta / (rho J k) scales with it; the chain's is ~0 by construction, the centred
    Cosserat rod's ~0.002, the end-clamped rod's 0.11-0.16 (docs/results.md, "Issue 34").
    None for a target without pressures."""
    if target.pressures_pa is None:
        return None
    model = StaticsSolver(rig, slack_muscles=True).solve(target.pressures_pa)
    return error_norm(model.theta_markers_rad, target)


def _tip_overshoot(theta_tip: np.ndarray, start: float, goal: float) -> float:
    direction = np.sign(goal - start) or 1.0
    return float(max(0.0, np.max((theta_tip - goal) * direction)))


def _vision_source(rig: RigParams, plant: Plant, seed: int) -> Callable[[float], StateEstimate]:
    from core.devices.camera import SimCamera
    from core.vision.estimator import MarkerEstimator

    cam_params = dataclasses.replace(rig.camera, seed=seed)
    camera = SimCamera(rig.replace(camera=cam_params), lambda: (plant.theta.copy(), plant.time_s))
    estimator = MarkerEstimator(rig)

    def estimate(_t: float) -> StateEstimate:
        frame = camera.grab(0.0)
        if frame is None:
            return StateEstimate.invalid("camera silent", 0, plant.time_s)
        return estimator.estimate(frame)

    return estimate


def _lock_step(rig: RigParams, spec: TrialSpec, controller: ControllerParams | None):
    """What a lock-step trial needs, for posture and tracking trials alike: the controller,
    the seeded plant, the period, the measurement delay in periods and the state source (the
    plant's theta plus seeded noise, or rendered frames through the marker estimator)."""
    # The controller runs at the trial's rate and must know it: its time constants (the
    # correction's, the shape low-pass, the regulators' lag) are converted to periods of
    # config.rate_hz. Before, --rate-hz 2 ran a controller that believed it ran at 30 Hz.
    config = dataclasses.replace(controller or rig.controller, rate_hz=spec.rate_hz)
    ctrl = QPController(rig, config)
    plant = make_plant(spec.plant, perturb_rig(rig, spec.seed, spec.perturbation))
    rng = np.random.default_rng(spec.seed)
    dt = 1.0 / spec.rate_hz
    delay_steps = int(round(spec.delay_s / dt))
    if spec.state == "vision":
        source = _vision_source(rig, plant, spec.seed)
    else:
        def source(t: float) -> StateEstimate:
            return truth_estimate(plant.grid, plant.theta, t, rng, spec.noise_rad,
                                  model_grid=ctrl.model.grid)
    return ctrl, plant, dt, delay_steps, source


def run_trial(rig: RigParams, target: Target, spec: TrialSpec,
              controller: ControllerParams | None = None) -> TrialResult:
    """One closed-loop trial from rest at zero pressure, in lock-step with the plant.

    The trial is core.procedure.TrialProcedure, the object the server's loop drives; here it
    runs the whole ``duration_s`` (the paper plots ||e|| over the window) and keeps going
    through control-step faults (each is recorded in ``faults``, the safe pressure commanded)."""
    ctrl, plant, dt, delay_steps, source = _lock_step(rig, spec, controller)
    if spec.controller is None:
        procedure = TrialProcedure(ctrl, target, spec.duration_s, spec.hold_s,
                                   stop_at_convergence=False)
    else:  # the same rules as on the server (core/controllers/procedure.py)
        from core.controllers.api import ControllerContext
        from core.controllers.procedure import ControllerProcedure
        procedure = ControllerProcedure(spec.controller, ControllerContext.of(rig, ctrl.config),
                                        target, spec.duration_s, spec.hold_s,
                                        stop_at_convergence=False)
    queue: deque[StateEstimate] = deque(maxlen=delay_steps + 1)
    ts, errs, cmds, meas, tips, faults = [], [], [], [], [], []
    k = 0
    while True:
        t = k * dt
        queue.append(source(t))
        decision = procedure.step(queue[0], t)
        if decision.outcome is not None:
            break
        out = decision.output
        if decision.fault:
            faults.append(decision.fault)
        command = decision.command_pa
        plant.step(dt, command)
        ts.append(t)
        errs.append(out.error_norm if out is not None else float("nan"))
        cmds.append(command)
        meas.append(plant.regulator_pressures_pa)
        tips.append(plant.theta[-1])
        k += 1
    outcome = decision.outcome
    err = np.array(errs)
    return TrialResult(
        seed=spec.seed,
        target=target,
        t_s=np.array(ts),
        error=err,
        command_pa=np.array(cmds),
        measured_pa=np.array(meas),
        theta_final_markers_rad=theta_at(plant.grid, plant.theta),
        converged=outcome.status == "converged",
        time_to_converge_s=outcome.time_to_converge_s,
        final_error=float(err[-1]),
        overshoot_rad=_tip_overshoot(np.array(tips), 0.0, float(target.theta_grid_rad[-1])),
        final_pressures_pa=np.array(cmds[-1]),
        faults=faults,
    )


Progress = Callable[[int, int], None]


def _noop(_done: int, _total: int) -> None:
    pass


def target_pressures(rig: RigParams, pressure) -> tuple[float, ...]:
    """A target's pressure vector (one per muscle, Pa): a vector as given, or a single number
    for muscle 1 alone with the others at zero (the paper's targets, on any arm)."""
    if np.ndim(pressure) == 0:
        return (float(pressure),) + (0.0,) * (rig.n_muscles - 1)
    vector = tuple(float(v) for v in pressure)
    if len(vector) != rig.n_muscles:
        raise ValueError(f"a target needs {rig.n_muscles} pressures (one per muscle), got "
                         f"{len(vector)}")
    return vector


def convergence_experiment(rig: RigParams, pressures_pa: list, trials: int,
                           spec: TrialSpec, progress: Progress = _noop,
                           controller: ControllerParams | None = None
                           ) -> dict:
    """Experiment 1: per target, ``trials`` seeded trials. A target is the shape at a pressure
    vector (one per muscle) or at a single pressure on muscle 1 (``target_pressures``); the
    result is keyed by the target as given."""
    out: dict = {}
    total, done = len(pressures_pa) * trials, 0
    for p in pressures_pa:
        target = plant_target(rig, target_pressures(rig, p), spec.plant)
        out[p] = []
        for i in range(trials):
            out[p].append(run_trial(rig, target, dataclasses.replace(spec, seed=spec.seed + i),
                                    controller))
            done += 1
            progress(done, total)
    return out


# -- tracking (issue 26) ----------------------------------------------------------------------
@dataclass(frozen=True)
class TrackingOptions:
    """The tracking departures, each switchable (docs/results.md section 8 isolates them):
    ``lead_s`` the aim ahead of the target (None: the regulators' time constant), the
    feedforward weight, and ``use_rate`` (the PD form's omega* = d theta*/dt, else 0)."""

    lead_s: float | None = None
    feedforward_weight: float = FEEDFORWARD_WEIGHT
    use_rate: bool = True
    lowpass_rate: bool = True

    def __post_init__(self) -> None:
        if self.lead_s is not None and not (np.isfinite(self.lead_s) and self.lead_s >= 0):
            raise ValueError(f"lead_s must be >= 0 s, got {self.lead_s!r}")
        if not (np.isfinite(self.feedforward_weight) and self.feedforward_weight >= 0):
            raise ValueError(f"feedforward_weight must be >= 0, got {self.feedforward_weight!r}")


@dataclass
class TrackingResult:
    """One tracking trial: per period the time, the error against the target at t (from the
    estimate, as the server reports it), the commands and regulator pressures, the plant's
    true marker angles and the target's. ``summary`` is the procedure's (from the estimates);
    ``truth`` the same measures from the plant's own angles (no sensor noise)."""

    seed: int
    trajectory: dict
    t_s: np.ndarray
    error: np.ndarray
    command_pa: np.ndarray
    measured_pa: np.ndarray
    theta_markers_rad: np.ndarray  # (k, m) the plant's, noise-free
    target_markers_rad: np.ndarray  # (k, m)
    summary: TrackingSummary
    truth: TrackingSummary
    faults: list[str] = field(default_factory=list)
    # Per cycle of a periodic trajectory, the RMS ||e|| (the estimates', and the plant's own).
    cycle_rms: list[float] = field(default_factory=list)
    truth_cycle_rms: list[float] = field(default_factory=list)
    # A named controller's (issue 37): what its end_of_trial returned and its last record.
    end_summary: dict | None = None
    last_record: dict | None = None

    def summary_json(self) -> dict:
        out = {"seed": self.seed, **self.summary.to_json(),
               "truth": self.truth.to_json(), "faults": len(self.faults),
               "cycle_rms": [round(v, 5) for v in self.cycle_rms],
               "truth_cycle_rms": [round(v, 5) for v in self.truth_cycle_rms]}
        if self.faults:
            out["first_fault"] = self.faults[0]
        if self.end_summary is not None:
            # The learned table (if any) goes to its own file (the CLI's), not the summary.
            out["controller_end"] = {k: v for k, v in self.end_summary.items()
                                     if k != "learned"}
        return out


# The PD form's tracking gains on this arm. The rig's k_bar = 1e5 (the P form's) over-damps the
# PD form (tests/core/test_controller.py), so k_bar = 1e4 on e_w. k_theta: the static 10 kPa PD
# test whips at 1e5 and converges at 3e4, but tracking with the feedforward does not whip at
# 1e5, and 3e4 is too weak to follow (chain, 0.1 Hz, 3 seeds: RMS 0.059 at 1e5, 0.347 at 3e4;
# docs/results.md section 8). ``softarm experiment tracking --mode pd`` uses these when the rig's
# own form is P.
PD_GAINS = {"gain_lower_bound": 1e4, "k_theta": 1e5}


def plant_trajectory(rig: RigParams, pressures_a_pa, pressures_b_pa, frequency_hz: float,
                     duration_s: float, plant: str = "chain",
                     table_points: int | None = None,
                     shape_cache: dict | None = None,
                     oracle_feedforward: bool = False) -> Trajectory:
    """A periodic trajectory between two pressure vectors whose shapes are the arm's
    (``plant_target``'s rule: the chain's statics with the arm's muscle law and the [plant]
    scales, or the Cosserat rod's own settled shapes). The Cosserat shapes cost seconds each,
    so that table has 13 points unless told (the spline is within ~0.01 rad there), and
    ``shape_cache`` (a dict the caller keeps) lets several frequencies share them.

    The feedforward (the trajectory's pressures) is the controller's model's inverse statics
    of each table shape (core.inverse_statics), what a lab has for a recorded shape; the
    pressures that generated the shapes (an oracle on a simulated plant) are used only with
    ``oracle_feedforward`` (docs/results.md section 8 compares them)."""
    grid = StaticsSolver(rig).model.grid
    ff = None if oracle_feedforward else InverseStatics(rig).pressures
    if is_elastica(plant):
        cache = {} if shape_cache is None else shape_cache

        def shape_of(p):
            key = tuple(round(float(v), 6) for v in p)
            if key not in cache:
                cache[key] = plant_target(rig, p, plant)
            return cache[key]

        return periodic_between(shape_of, pressures_a_pa, pressures_b_pa, frequency_hz,
                                duration_s, grid=grid, table_points=table_points or 13,
                                feedforward=ff)
    statics = StaticsSolver(perturbed_rig(rig), slack_muscles=False)
    kw = {} if table_points is None else {"table_points": table_points}
    return periodic_between(statics, pressures_a_pa, pressures_b_pa, frequency_hz,
                            duration_s, grid=grid, feedforward=ff, **kw)


def run_tracking(rig: RigParams, trajectory: Trajectory, spec: TrialSpec,
                 controller: ControllerParams | None = None,
                 options: TrackingOptions = TrackingOptions()) -> TrackingResult:
    """One tracking trial from rest at zero pressure, in lock-step with the plant, for the
    trajectory's duration (``spec.duration_s`` and ``hold_s`` are not used: a tracking trial
    ends by its trajectory). Control-step faults are recorded and the loop goes on.

    ``spec.controller`` (a core.controllers.registry.ControllerChoice): the named controller
    runs the trial under the same rules as on the server (core/controllers/tracking.py);
    ``options`` are then not used (the controller aims as it chooses)."""
    ctrl, plant, dt, delay_steps, source = _lock_step(rig, spec, controller)
    if spec.controller is None:
        procedure = TrackingProcedure(ctrl, trajectory, lead_s=options.lead_s,
                                      feedforward_weight=options.feedforward_weight,
                                      use_rate=options.use_rate,
                                      lowpass_rate=options.lowpass_rate)
    else:
        from core.controllers.tracking import tracking_procedure

        procedure = tracking_procedure(spec.controller, rig, ctrl.config, trajectory)
        procedure.prepare()
    queue: deque[StateEstimate] = deque(maxlen=delay_steps + 1)
    ts, errs, cmds, meas, true_th, goal, faults = [], [], [], [], [], [], []
    k = 0
    while True:
        t = k * dt
        queue.append(source(t))
        decision = procedure.step(queue[0], t)
        if decision.outcome is not None:
            break
        out = decision.output
        if decision.fault:
            faults.append(decision.fault)
        true_th.append(theta_at(plant.grid, plant.theta, ctrl.model.grid.marker_s_m))
        goal.append(decision.target.theta_markers_rad)
        command = decision.command_pa
        plant.step(dt, command)
        ts.append(t)
        errs.append(out.error_norm if out is not None else float("nan"))
        cmds.append(command)
        meas.append(plant.regulator_pressures_pa)
        k += 1
    t_arr, th, gl = np.array(ts), np.array(true_th), np.array(goal)
    d = (th - gl + np.pi) % (2 * np.pi) - np.pi
    truth_err = np.linalg.norm(d, axis=1)
    truth = tracking_summary(t_arr, truth_err, th, gl, trajectory.cycle_s)
    from core.controllers.tracking import cycle_rms

    named = spec.controller is not None
    return TrackingResult(
        seed=spec.seed, trajectory=trajectory.spec(), t_s=t_arr, error=np.array(errs),
        command_pa=np.array(cmds), measured_pa=np.array(meas), theta_markers_rad=th,
        target_markers_rad=gl, summary=procedure.summary(), truth=truth, faults=faults,
        cycle_rms=cycle_rms(t_arr, np.array(errs), trajectory.cycle_s),
        truth_cycle_rms=cycle_rms(t_arr, truth_err, trajectory.cycle_s),
        end_summary=procedure.end_summary if named else None,
        last_record=procedure.last_record if named else None)
