"""Model calibration from data (issue 8): fit the rig's model parameters to measured shapes.

Two parts, both free of files and threads (the CLI reads and writes):

- ``run_sweep`` drives a ``Rig`` through a list of pressure pairs (each muscle alone, then
  pairs), waits at each for the estimated shape to settle, and records the marker angles
  averaged over a few frames. Any fault (BoardFault, the estimate invalid for too long, no
  settling before the timeout) vents the board and raises ``SweepAborted``: no data comes back.
- ``fit`` solves the nonlinear least-squares problem

      min_x  sum_j sum_m ( theta_statics(s_m; P_j, x) + delta_roll - theta_measured_jm )^2

  over the parameters a ``CalibrationSpec`` marks free: the bending stiffness EJ (through E,
  since J is a measured geometry), each muscle's force scale and dead-zone pressure (the muscle
  law's F = scale * pi r0^2 max(P - P_dz, 0) [a(1-eps)^2 - b], docs/model.md), the clamp angle
  theta(0), and the camera roll. The roll enters as one additive offset on every measured
  angle: the estimator reads a rod direction theta at image angle theta + g (conventions.md),
  so an error in g shifts every marker angle by the same amount, whatever the shape.
  Uncertainties come from the Jacobian at the solution, cov = s^2 (J^T J)^-1 with
  s^2 = SSR / (N - p). The fit refuses (``CalibrationRefused``) when J^T J is near singular (the
  data cannot separate the parameters, e.g. one pressure cannot tell EJ from a muscle's scale or
  its scale from its dead zone) or when the fitted residual is not below the uncalibrated
  model's.

``settled_segments`` extracts the same kind of data from a trial's recorded samples (plain
arrays), so a lab can calibrate from past trials without a dedicated sweep.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from core.devices.base import BoardFault
from core.estimation import StateEstimate, truth_estimate
from core.params import MAX_MUSCLES, RigParams
from core.procedure import SweepAborted, SweepProcedure
from core.statics import StaticsError, StaticsSolver
from core.sweep_data import SweepData, chord_angles

__all__ = [
    "FREE_PARAMETERS",
    "parameter_names",
    "CalibrationSpec",
    "CalibrationRefused",
    "CalibrationResult",
    "SweepAborted",
    "SweepData",
    "default_sweep_pressures",
    "antagonist_pairs",
    "run_sweep",
    "vision_source",
    "truth_source",
    "fit",
    "apply_parameters",
    "calibrated_sim_rig",
    "settled_segments",
    "split_calibration_table",
]



def parameter_names(n_muscles: int) -> tuple[str, ...]:
    """Every parameter the fit can change on a rig of ``n_muscles`` muscles: EJ, one force
    scale and one dead zone per muscle (``force_scale_k``, ``dead_zone_k``, k = 1..N in the
    order of rig.muscles), the clamp angle and the camera roll."""
    ks = range(1, n_muscles + 1)
    return ("ej", *(f"force_scale_{k}" for k in ks), *(f"dead_zone_{k}" for k in ks),
            "clamp_angle", "camera_roll")


# The paper's two-muscle arm. As a spec's ``free`` (its default) it means "every parameter",
# whatever the rig's muscle count: ``_free_for`` expands it.
FREE_PARAMETERS: tuple[str, ...] = parameter_names(2)
PARAMETER_UNITS = {
    name: ("N m^2" if name == "ej" else "-" if name.startswith("force_scale") else
           "Pa" if name.startswith("dead_zone") else "rad")
    for name in parameter_names(MAX_MUSCLES)
}


def _muscle_index(name: str) -> int | None:
    """0-based muscle of ``force_scale_k`` / ``dead_zone_k``; None for the rod's parameters."""
    if name.startswith(("force_scale_", "dead_zone_")):
        return int(name.rsplit("_", 1)[1]) - 1
    return None


class CalibrationRefused(RuntimeError):
    """The data cannot give a trustworthy calibration; the message says why."""


@dataclass(frozen=True)
class CalibrationSpec:
    """What to fit and how the sweep waits (a rig file's ``[calibration]`` table).

    ``free`` lists the parameters the fit may change (``parameter_names``); the rest keep the
    rig's values. The default, FREE_PARAMETERS, means all of them for any muscle count.
    Settling: the shape counts as settled when, over the last ``settle_window_s``, the
    mean of the newer half of the estimates differs from the older half's by less than
    ``settle_tolerance_rad`` at every marker (comparing means rather than single frames keeps
    the camera's frame-to-frame noise out of the test); then ``average_frames`` more estimates
    are averaged. ``settle_timeout_s`` bounds each point, ``max_invalid_s`` how long the
    estimate may stay invalid. ``max_condition`` bounds the condition number of J^T J with J's
    columns normalised (unit-free); beyond it the parameters are not separable.
    """

    free: tuple[str, ...] = FREE_PARAMETERS
    settle_window_s: float = 1.0
    settle_tolerance_rad: float = 1.5e-3
    settle_timeout_s: float = 20.0
    average_frames: int = 15
    frame_period_s: float = 1.0 / 30.0
    max_invalid_s: float = 1.0
    max_condition: float = 1e6

    def __post_init__(self) -> None:
        free = tuple(self.free)
        object.__setattr__(self, "free", free)
        if not free:
            raise ValueError("calibration.free must name at least one parameter")
        for name in free:
            if name not in PARAMETER_UNITS:
                raise ValueError(f"calibration.free: unknown parameter {name!r} (known: ej, "
                                 "force_scale_<k>, dead_zone_<k> for muscle k = 1.."
                                 f"{MAX_MUSCLES}, clamp_angle, camera_roll)")
        if len(set(free)) != len(free):
            raise ValueError("calibration.free lists a parameter twice")
        for name in ("settle_window_s", "settle_tolerance_rad", "settle_timeout_s",
                     "frame_period_s", "max_invalid_s", "max_condition"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"calibration.{name} must be a positive finite number, got {v!r}")
        if not (isinstance(self.average_frames, int) and self.average_frames >= 1):
            raise ValueError("calibration.average_frames must be an integer >= 1")
        if self.settle_window_s < 2 * self.frame_period_s:
            raise ValueError("calibration.settle_window_s must cover at least two frames")

def _free_for(free: Sequence[str], n_muscles: int) -> tuple[str, ...]:
    free = tuple(free)
    if free == FREE_PARAMETERS:
        return parameter_names(n_muscles)
    known = parameter_names(n_muscles)
    for name in free:
        if name not in known:
            raise ValueError(f"calibration.free: {name!r} names a muscle this rig does not "
                             f"have (it has {n_muscles})")
    return free


def split_calibration_table(raw: dict[str, Any]) -> tuple[dict[str, Any], CalibrationSpec]:
    """A parsed rig file without its ``[calibration]`` table, and that table as a spec.

    core/params.py does not know the table (it is not physics), so it is taken off before the
    rig is built. Keys ending ``_deg`` are converted like the rig loader does."""
    rest = {k: v for k, v in raw.items() if k != "calibration"}
    table = raw.get("calibration", {})
    if not isinstance(table, dict):
        raise ValueError("[calibration] must be a table")
    names = {f.name for f in dataclasses.fields(CalibrationSpec)}
    kwargs: dict[str, Any] = {}
    for key, value in table.items():
        target = key
        if key.endswith("_deg") and key.replace("_deg", "_rad") in names:
            target, value = key.replace("_deg", "_rad"), math.radians(float(value))
        if target not in names:
            raise ValueError(f"calibration.{key}: unknown key (known: {', '.join(sorted(names))})")
        kwargs[target] = tuple(value) if isinstance(value, list) else value
    return rest, CalibrationSpec(**kwargs)


# -- the sweep ---------------------------------------------------------------------------------


def default_sweep_pressures(max_pressures_pa: Sequence[float],
                            antagonists: Sequence[tuple[int, int]] | None = None
                            ) -> list[tuple[float, ...]]:
    """Each muscle alone (1, 2, 5, 10, 20, 30 kPa, capped at its maximum), back to zero between,
    then antagonist pairs together. Low pressures matter most: most of the shape change is
    below ~5 kPa (model.md), and they separate a muscle's dead zone from its force scale.

    ``antagonists``: the (i, j) muscle pairs to press together (``antagonist_pairs(rig)``);
    default (0, 1), the paper's arm."""
    n = len(max_pressures_pa)
    levels = (1e3, 2e3, 5e3, 10e3, 20e3, 30e3)
    zero = (0.0,) * n

    def alone(i: int, p: float) -> tuple[float, ...]:
        return tuple(p if k == i else 0.0 for k in range(n))

    out: list[tuple[float, ...]] = [zero]
    for i in range(n):
        for p in levels:
            if p <= max_pressures_pa[i]:
                out.append(alone(i, p))
        out.append(zero)
    pairs = [(0, 1)] if antagonists is None and n >= 2 else list(antagonists or [])
    for i, j in pairs:
        for a, b in ((5e3, 2e3), (2e3, 5e3), (10e3, 5e3), (5e3, 10e3), (20e3, 10e3),
                     (10e3, 20e3)):
            if a <= max_pressures_pa[i] and b <= max_pressures_pa[j]:
                out.append(tuple(a if k == i else b if k == j else 0.0 for k in range(n)))
    return out


def antagonist_pairs(rig: RigParams) -> list[tuple[int, int]]:
    """Muscle pairs (i < j) on opposite sides whose spans overlap: pressed together, they
    show each one's dead zone and force scale apart from the other's."""
    ms = rig.muscles
    return [(i, j) for i in range(len(ms)) for j in range(i + 1, len(ms))
            if ms[i].side != ms[j].side
            and min(ms[i].span_end_m, ms[j].span_end_m) > max(ms[i].span_start_m,
                                                              ms[j].span_start_m)]


def vision_source(rig: Any, estimator: Any) -> Callable[[], StateEstimate]:
    """Estimates from the rig's camera: grab a frame, run the estimator on it. The returned
    callable's ``marker_points(est)`` gives the rod-frame marker centres (m, 2) through the
    estimator's pixel map, or None unless every marker was found."""

    def source() -> StateEstimate:
        frame = rig.camera.grab(0.5)
        if frame is None:
            return StateEstimate.invalid("camera silent", 0, math.nan)
        return estimator.estimate(frame)

    def marker_points(est: StateEstimate) -> np.ndarray | None:
        obs = est.markers
        if [o.index for o in obs] != list(range(len(rig.grid.marker_s_m))):
            return None
        return estimator.pixel_map.to_rod(np.array([[o.x_px, o.y_px] for o in obs]))

    source.marker_points = marker_points  # type: ignore[attr-defined]
    return source


def truth_source(rig: Any, noise_rad: float = 0.0, seed: int = 0) -> Callable[[], StateEstimate]:
    """Estimates from the sim plant's true shape (``--state truth``), with Gaussian noise."""
    if rig.plant is None:
        raise ValueError("the truth state needs the sim rig (it has no plant to read)")
    rng = np.random.default_rng(seed)

    def source() -> StateEstimate:
        theta, t = rig.true_theta()
        return truth_estimate(rig.grid, theta, t, rng, noise_rad)

    return source


def _wait(rig: Any, dt: float) -> None:
    # The sim rig's time passes only when advanced; the hardware's passes by itself.
    rig.advance(dt)
    if not rig.simulated:
        time.sleep(dt)


def run_sweep(rig: Any, source: Callable[[], StateEstimate],
              pressures_pa: Sequence[Sequence[float]], spec: CalibrationSpec | None = None,
              progress: Callable[[int, int], None] | None = None) -> SweepData:
    """Drive ``rig`` (core.rig.Rig) through ``pressures_pa`` and record the settled shapes.

    The sweep is core.procedure.SweepProcedure, the same object the server's loop drives; this
    is its driver for the CLI: one period of ``spec.frame_period_s`` per step (lock-step on the
    sim rig), ``source()`` giving the estimate (``vision_source``/``truth_source``). The board
    is armed at the start and vented at the end, also on any error.
    """
    spec = spec or CalibrationSpec()
    points = [tuple(float(v) for v in p) for p in pressures_pa]
    for p in points:
        if len(p) != rig.params.n_muscles or not all(math.isfinite(v) and v >= 0 for v in p):
            raise ValueError(f"sweep pressures must be {rig.params.n_muscles} finite values "
                             f">= 0 (one per muscle), got {p!r}")
    if not points:
        raise ValueError("the sweep needs at least one pressure vector")
    dt = spec.frame_period_s
    procedure = SweepProcedure(points, spec, dt, progress,
                               getattr(source, "marker_points", None))
    board = rig.board
    t = 0.0
    try:
        board.arm()
        estimate: StateEstimate | None = None
        reading = None
        while True:
            decision = procedure.step(estimate, t, reading)
            if decision.outcome is not None:
                if decision.outcome.status != "completed":
                    raise SweepAborted(decision.outcome.reason or decision.outcome.status)
                break
            try:
                board.set_pressures(tuple(decision.command_pa))
            except ValueError as exc:  # outside the board's range: refused, not clamped
                raise SweepAborted(f"point {procedure.j}: {exc}") from exc
            _wait(rig, dt)
            t += dt
            fault = board.status().fault
            if fault is not None:
                raise BoardFault(fault)
            reading = board.read()
            estimate = source()
    except BoardFault as exc:
        raise SweepAborted(f"board fault: {exc}") from exc
    finally:
        # Vent on every exit, success included: the arm is left depressurised and disarmed.
        try:
            board.vent()
        except Exception:  # noqa: BLE001 - venting is best effort once the link is gone
            pass
    return procedure.data()


# -- the fit -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class CalibrationResult:
    """A successful fit. Values, nominal values and 1-sigma uncertainties in SI (see
    PARAMETER_UNITS); ``camera_roll`` is the offset to add to the camera's roll. ``residual_rad``
    is (k, m) modelled minus measured at the fit (k, m - 2 when the ``observable`` was the
    chords); ``residual_per_marker_rad`` its rms over the
    points; ``nominal_rms_rad`` the uncalibrated model's rms on the same data."""

    free: tuple[str, ...]
    values: dict[str, float]
    nominal: dict[str, float]
    uncertainty: dict[str, float]
    rms_rad: float
    nominal_rms_rad: float
    residual_rad: np.ndarray
    residual_per_marker_rad: np.ndarray
    model_theta_rad: np.ndarray
    condition_number: float
    observable: str
    rig: RigParams
    n_points: int = 0
    message: str = ""
    correlation: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    def table(self) -> list[dict[str, Any]]:
        """Rows (name, unit, nominal, fitted, sigma) for reports."""
        return [{"name": n, "unit": PARAMETER_UNITS[n], "nominal": self.nominal[n],
                 "fitted": self.values[n], "sigma": self.uncertainty[n]} for n in self.free]


def _nominal_values(rig: RigParams) -> dict[str, float]:
    out = {"ej": rig.rod.bending_stiffness_n_m2}
    out.update({f"force_scale_{k}": m.force_scale for k, m in enumerate(rig.muscles, 1)})
    out.update({f"dead_zone_{k}": m.dead_zone_pa for k, m in enumerate(rig.muscles, 1)})
    out.update({"clamp_angle": rig.rod.clamp_angle_rad, "camera_roll": 0.0})
    return out


def apply_parameters(rig: RigParams, values: dict[str, float]) -> RigParams:
    """The rig with fitted values in place: EJ through E (J is the measured geometry), the
    muscles' scale and dead zone, the clamp angle; ``camera_roll`` is added to the angle the
    estimator uses for gravity (the calibration's, when the camera has one, else the roll)."""
    rod = rig.rod
    if "ej" in values:
        rod = dataclasses.replace(rod, youngs_modulus_pa=values["ej"] / rod.second_moment_m4)
    if "clamp_angle" in values:
        rod = dataclasses.replace(rod, clamp_angle_rad=values["clamp_angle"])
    muscles = list(rig.muscles)
    for i in range(len(muscles)):
        kw = {}
        if f"force_scale_{i + 1}" in values:
            kw["force_scale"] = values[f"force_scale_{i + 1}"]
        if f"dead_zone_{i + 1}" in values:
            kw["dead_zone_pa"] = values[f"dead_zone_{i + 1}"]
        muscles[i] = dataclasses.replace(muscles[i], **kw)
    cam = rig.camera
    roll = values.get("camera_roll", 0.0)
    if roll != 0.0:
        if cam.calib_scale_m_per_px > 0 and len(cam.calib_clamp_px) == 2:
            cam = dataclasses.replace(cam, calib_gravity_angle_rad=cam.calib_gravity_angle_rad
                                      + roll)
        else:
            cam = dataclasses.replace(cam, roll_rad=cam.roll_rad + roll)
    return rig.replace(rod=rod, muscles=tuple(muscles), camera=cam)


def calibrated_sim_rig(rig: RigParams, result: CalibrationResult) -> RigParams:
    """The sim rig whose controller uses the fitted model while its plant stays the same
    physical arm: the plant's scales are re-expressed relative to the fitted values (E and the
    clamp exactly; the one muscle-force scale as the mean over both muscles, since PlantParams
    has one). Dead zones are not a plant perturbation, so they stay the rig's."""
    values = {k: v for k, v in result.values.items()
              if k != "camera_roll" and not k.startswith("dead_zone_")}
    fitted = apply_parameters(rig, values)
    pp = rig.plant
    true_e = rig.rod.youngs_modulus_pa * pp.youngs_modulus_scale
    true_clamp = rig.rod.clamp_angle_rad + pp.clamp_angle_offset_rad
    true_force = [m.force_scale * pp.muscle_force_scale for m in rig.muscles]
    scale = float(np.mean([t / m.force_scale for t, m in zip(true_force, fitted.muscles,
                                                              strict=True)]))
    plant = dataclasses.replace(
        pp, youngs_modulus_scale=true_e / fitted.rod.youngs_modulus_pa,
        clamp_angle_offset_rad=true_clamp - fitted.rod.clamp_angle_rad,
        muscle_force_scale=scale)
    return fitted.replace(plant=plant)


# Optimiser variables are (value - nominal) / scale, so that every step is O(1): EJ and force
# scales relative, dead zones per kPa, angles per 10 mrad (~0.6 deg).
def _scales(nominal: dict[str, float]) -> dict[str, float]:
    return {name: (value if name == "ej" or name.startswith("force_scale") else
                   1e3 if name.startswith("dead_zone") else 1e-2)
            for name, value in nominal.items()}


def _bounds(rig: RigParams, name: str) -> tuple[float, float]:
    # Physical ranges: positive stiffness and scale (a factor 20 either way is a different
    # arm, not a calibration), dead zone within half the range, clamp within +-30 deg.
    nominal = _nominal_values(rig)
    if name == "ej" or name.startswith("force_scale"):
        return nominal[name] / 20.0, nominal[name] * 20.0
    if name.startswith("dead_zone"):
        return 0.0, 0.5 * rig.muscles[_muscle_index(name)].max_pressure_pa
    return -math.radians(30.0), math.radians(30.0)


def _model(rig: RigParams, values: dict[str, float], pressures_pa: np.ndarray,
           start: np.ndarray | None = None, chords: bool = False
           ) -> tuple[np.ndarray, np.ndarray]:
    """Modelled marker angles (k, m) (or chord directions (k, m - 2)), including the
    camera-roll offset, and the grid shapes (k, n). ``start`` (k, n): warm-start each
    point's Newton solve from these shapes at the same pressures (for the Jacobian's tiny
    steps); without it, continuation from zero finds the branch a slowly inflated arm
    follows."""
    r = apply_parameters(rig, {k: v for k, v in values.items() if k != "camera_roll"})
    solver = StaticsSolver(r)
    shapes = [solver.solve(p) if start is None else solver.solve(p, start[j], p)
              for j, p in enumerate(pressures_pa)]
    if chords:
        s_joints = np.linspace(0.0, r.rod.length_m, solver.model.grid.n + 1)
        s_m = np.asarray(r.grid.marker_s_m)
        obs = np.array([chord_angles(np.column_stack([np.interp(s_m, s_joints, sh.points_m[:, i])
                                                      for i in range(2)])) for sh in shapes])
    else:
        obs = np.array([s.theta_markers_rad for s in shapes])
    return obs + values.get("camera_roll", 0.0), np.array([s.theta for s in shapes])


_MIN_IMPROVEMENT = 0.01


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def fit(rig: RigParams, data: SweepData, free: Sequence[str] | None = None,
        spec: CalibrationSpec | None = None) -> CalibrationResult:
    """Fit the free parameters of ``rig``'s model to ``data`` (see the module docstring).

    Raises CalibrationRefused when the parameters are not identifiable from the data, when the
    model cannot be evaluated, or when the fit does not improve on the uncalibrated model."""
    spec = spec or CalibrationSpec()
    names = _free_for(tuple(free) if free is not None else spec.free, rig.n_muscles)
    spec = dataclasses.replace(spec, free=names)  # validates the names
    p = data.pressures_pa
    if p.shape[1] != rig.n_muscles:
        raise ValueError(f"data has {p.shape[1]} pressures per point, the rig "
                         f"{rig.n_muscles} muscles")
    m = len(rig.grid.marker_s_m)
    if data.theta_markers_rad.shape[1] != m:
        raise ValueError(f"data has {data.theta_markers_rad.shape[1]} marker angles, the rig "
                         f"{m} markers")
    use_chords = data.chord_rad is not None
    measured = data.chord_rad if use_chords else data.theta_markers_rad
    pmax = np.array(rig.max_pressures_pa)
    if np.any(p < 0) or np.any(p > pmax + 1e-9):
        raise ValueError("data pressures lie outside the rig's [0, max] range")
    n_obs, n_par = measured.size, len(names)
    if n_obs <= n_par:
        raise CalibrationRefused(f"unidentifiable: {n_obs} measured angles for {n_par} "
                                 "parameters")
    nominal = _nominal_values(rig)
    scale = _scales(nominal)
    lo, hi = zip(*(_bounds(rig, n) for n in names), strict=True)
    u_lo = np.array([(lo_i - nominal[n]) / scale[n] for n, lo_i in zip(names, lo, strict=True)])
    u_hi = np.array([(hi_i - nominal[n]) / scale[n] for n, hi_i in zip(names, hi, strict=True)])

    def values_of(u: np.ndarray) -> dict[str, float]:
        v = dict(nominal)
        for n, ui in zip(names, u, strict=True):
            v[n] = nominal[n] + scale[n] * float(ui)
        return v

    # The last cold (continuation) solution, keyed by u: the Jacobian's columns warm-start
    # from it, one Newton solve per point instead of a ramp from zero.
    last: dict[str, Any] = {"u": None, "shapes": None, "r": None}

    def residual(u: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
        try:
            model, shapes = _model(rig, values_of(u), p, start, use_chords)
        except (StaticsError, ValueError):
            # A parameter set where the statics fails is far from the data; a large finite
            # residual steers the trust region away instead of aborting the fit.
            return np.full(n_obs, 10.0)
        r = _wrap(model - measured).ravel()
        if start is None:
            last.update(u=np.array(u, dtype=float), shapes=shapes, r=r)
        return r

    def jacobian(u: np.ndarray) -> np.ndarray:
        if last["u"] is None or not np.array_equal(last["u"], u):
            residual(u)
        r, shapes = last["r"], last["shapes"]
        if shapes is None:
            raise CalibrationRefused("the model cannot be evaluated at the fit's start")
        return _jacobian(lambda v: residual(v, shapes), u, r, u_hi)

    r0 = residual(np.zeros(n_par))
    if last["shapes"] is None:
        raise CalibrationRefused("the uncalibrated model cannot be evaluated at these pressures")
    nominal_rms = float(np.sqrt(np.mean(r0**2)))

    # Identifiability at the start, before any iteration: a singular J^T J here (a parameter
    # with no effect, two with the same effect) means the data cannot separate them anywhere.
    # The trust-region-reflective method cannot leave a bound it starts on (its scaling is
    # zero there), so a dead zone at its lower bound 0 starts 100 Pa inside.
    u0 = np.array([max(0.0, u_lo[i] + 0.1) if n.startswith("dead_zone") and u_lo[i] >= -0.1
                   else 0.0 for i, n in enumerate(names)])
    _check_identifiable(jacobian(u0), names, spec.max_condition)
    # Tolerances: 1e-8 of the O(1) variables is far below any uncertainty the data can give.
    res = least_squares(residual, u0, jac=jacobian, bounds=(u_lo, u_hi), method="trf",
                        x_scale=1.0, xtol=1e-6, ftol=1e-8, gtol=1e-8, max_nfev=100)
    if res.status <= 0:
        raise CalibrationRefused(f"the least-squares fit did not converge: {res.message}")
    r = residual(res.x)
    jac = jacobian(res.x)
    cond = _check_identifiable(jac, names, spec.max_condition)
    rms = float(np.sqrt(np.mean(r**2)))
    # "Better" means by a margin: a 1e-10 reduction is the optimiser's noise, not a fit.
    if not rms < (1.0 - _MIN_IMPROVEMENT) * nominal_rms:
        raise CalibrationRefused(
            f"the fitted residual ({math.degrees(rms):.3f} deg rms) is not below the "
            f"uncalibrated model's ({math.degrees(nominal_rms):.3f} deg rms)")
    dof = n_obs - n_par
    s2 = float(r @ r) / dof
    cov_u = s2 * np.linalg.inv(jac.T @ jac)
    sig_u = np.sqrt(np.diag(cov_u))
    corr = cov_u / np.outer(sig_u, sig_u)
    values = values_of(res.x)
    fitted = {n: values[n] for n in names}
    sigma = {n: float(scale[n] * s) for n, s in zip(names, sig_u, strict=True)}
    resid = r.reshape(measured.shape)
    return CalibrationResult(
        free=names,
        values=fitted,
        nominal={n: nominal[n] for n in names},
        uncertainty=sigma,
        rms_rad=rms,
        nominal_rms_rad=nominal_rms,
        residual_rad=resid,
        residual_per_marker_rad=np.sqrt(np.mean(resid**2, axis=0)),
        model_theta_rad=resid + measured,
        condition_number=cond,
        observable="chords" if use_chords else "angles",
        rig=apply_parameters(rig, fitted),
        n_points=int(p.shape[0]),
        message=str(res.message),
        correlation=corr,
    )


def _jacobian(residual: Callable[[np.ndarray], np.ndarray], u: np.ndarray, r: np.ndarray,
              u_hi: np.ndarray) -> np.ndarray:
    """Forward differences (steps into the feasible side: a dead zone at 0 cannot go below),
    1e-4 of the O(1) scaled variables: well above the statics' 1e-11 N m convergence."""
    h = 1e-4
    cols = []
    for i in range(u.size):
        step = h if u[i] + h <= u_hi[i] else -h
        du = np.zeros_like(u)
        du[i] = step
        cols.append((residual(u + du) - r) / step)
    return np.column_stack(cols)


def _check_identifiable(jac: np.ndarray, names: Sequence[str], max_condition: float) -> float:
    """The condition number of J^T J with J's columns normalised; refuse beyond the bound."""
    norms = np.linalg.norm(jac, axis=0)
    scale_ref = max(float(np.max(norms)), 1e-300)
    dead = [n for n, c in zip(names, norms, strict=True) if c <= 1e-9 * scale_ref]
    if dead:
        raise CalibrationRefused(
            "unidentifiable: the data do not depend on " + ", ".join(dead)
            + " (e.g. a muscle that was never pressurised); add sweep points or fix them")
    jn = jac / norms
    sv = np.linalg.svd(jn, compute_uv=False)
    cond = float((sv[0] / sv[-1]) ** 2) if sv[-1] > 0 else math.inf
    if not cond <= max_condition:
        _, _, vt = np.linalg.svd(jn)
        weak = vt[-1]
        involved = [n for n, w in zip(names, weak, strict=True) if abs(w) > 0.3]
        raise CalibrationRefused(
            f"unidentifiable: J^T J is near singular (condition number {cond:.3g} > "
            f"{max_condition:.3g}); the data cannot separate " + ", ".join(involved)
            + " (sweep more pressures, or fix some of them)")
    return cond


# -- recorded trials ---------------------------------------------------------------------------


def settled_segments(t_s, command_pa, theta_markers_rad, *, min_duration_s: float = 1.0,
                     settle_skip_s: float = 2.0, tolerance_rad: float = 3e-3,
                     pressure_tolerance_pa: float = 1.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Settled segments of one trial's samples: stretches where the commanded pressures held
    still, after ``settle_skip_s`` for the arm to follow, lasting ``min_duration_s`` or more,
    over which the marker angles moved less than ``tolerance_rad`` (newer half's mean vs older
    half's). Returns (pressures (N,) Pa, mean marker angles (m,) rad) per segment.

    ``t_s`` (k,), ``command_pa`` (k, N), ``theta_markers_rad`` (k, m) with NaN rows where the
    estimate was invalid. A closed-loop trial that converged holds its pressures at the end,
    which is the segment this finds; the QP's own tiny pressure changes count as still when
    within ``pressure_tolerance_pa``."""
    t = np.asarray(t_s, dtype=float).reshape(-1)
    cmd = np.asarray(command_pa, dtype=float)
    th = np.asarray(theta_markers_rad, dtype=float)
    k = t.size
    if cmd.ndim != 2 or cmd.shape[0] != k or th.ndim != 2 or th.shape[0] != k:
        raise ValueError(f"samples: need t (k,), command (k, N), theta (k, m); got {t.shape}, "
                         f"{cmd.shape}, {th.shape}")
    if k and not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)):
        raise ValueError("samples: times must be finite and increasing")
    if not np.all(np.isfinite(cmd)):
        raise ValueError("samples: commanded pressures must be finite")
    out: list[tuple[np.ndarray, np.ndarray]] = []
    start = 0
    for i in range(1, k + 1):
        if i < k and np.max(np.abs(cmd[i] - cmd[start])) <= pressure_tolerance_pa:
            continue
        # [start, i) held the command of sample ``start``: keep its settled tail.
        seg = np.arange(start, i)
        seg = seg[t[seg] >= t[start] + settle_skip_s]
        rows = th[seg]
        good = np.all(np.isfinite(rows), axis=1)
        seg, rows = seg[good], rows[good]
        if seg.size >= 4 and t[seg[-1]] - t[seg[0]] >= min_duration_s:
            half = rows.shape[0] // 2
            drift = np.max(np.abs(rows[half:].mean(axis=0) - rows[:half].mean(axis=0)))
            if drift < tolerance_rad:
                out.append((cmd[seg].mean(axis=0), rows.mean(axis=0)))
        start = i
    return out
