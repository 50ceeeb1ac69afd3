"""Time-varying targets theta*(s, t) with their rate d theta*/dt (issue 26).

The paper's targets are static (eq. PD controller with theta*_tt = 0 and omega* = 0). A
``Trajectory`` gives, at any t, the target a tracking loop controls toward: the shape at the
markers and on the grid, its rate, and, when the trajectory is made from pressures, the static
pressures that hold that shape (the feedforward). Two kinds:

- ``periodic_between``: P(t) = P_a + (P_b - P_a) (1 - cos 2 pi f t) / 2 and theta*(s, t) the static
  shape at P(t). The shapes are solved once on a table along the path (uniform in the phase
  u = (1 - cos 2 pi f t) / 2 in [0, 1]) and interpolated by a cubic spline in u, so ``at`` costs
  microseconds and d theta*/dt = d theta*/du * du/dt is exact for the interpolant (the chain
  rule, not a finite difference).
- ``posture_sequence``: hold each posture for its hold time, then go to the next by a raised
  cosine of the transition time (zero rate at both ends); after the last hold the last posture
  is held. Pressures are interpolated the same way when every posture has them.

``check_trajectory`` refuses what a rig cannot do, naming the field (the server answers 422 with
it, the CLI one line).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline

from core.kinematics import Grid
from core.loop import Target, target_from_pressures

__all__ = [
    "TargetSample",
    "Trajectory",
    "periodic_between",
    "posture_sequence",
    "check_trajectory",
    "TABLE_POINTS",
]

# Table points along a periodic path: the spline's error at 41 points is below 1e-4 rad on the
# 10 kPa <-> mirrored path (tests/core/test_trajectory.py compares with the statics between knots).
TABLE_POINTS = 41


@dataclass(frozen=True)
class TargetSample:
    """The target at one instant: theta* and d theta*/dt at the markers (m,) and on the grid
    (n,), and the static pressures at t (one per muscle, Pa) when the trajectory has them."""

    t_s: float
    theta_markers_rad: np.ndarray
    theta_grid_rad: np.ndarray
    rate_markers_rad_s: np.ndarray
    rate_grid_rad_s: np.ndarray
    pressures_pa: tuple[float, ...] | None = None

    def as_target(self) -> Target:
        """A static Target with these values (source "trajectory"), for the control step."""
        return Target(self.theta_markers_rad, self.theta_grid_rad, "trajectory",
                      self.pressures_pa)


@dataclass(frozen=True)
class Trajectory:
    """A target that moves. Build it with ``periodic_between`` or ``posture_sequence``.

    Internally a phase function u(t) in [0, k] (k + 1 knots, each a shape) with its rate, and a
    spline per quantity over u: the shape on the grid, at the markers, and the pressures."""

    kind: str  # "periodic" | "sequence"
    duration_s: float
    cycle_s: float | None
    # Picklable values (Dask ships a trial's trajectory to its worker): no closures.
    _phase: Callable[[float], tuple[float, float]] = field(repr=False)
    _grid_spline: Callable = field(repr=False)  # (u, nu=0) -> values or their u-derivative
    _marker_spline: Callable = field(repr=False)
    _pressure_spline: Callable | None = field(repr=False)
    _spec: dict = field(repr=False)

    def at(self, t_s: float) -> TargetSample:
        """The target at ``t_s`` seconds from the trajectory's start (clamped to >= 0)."""
        t = max(0.0, float(t_s))
        u, du = self._phase(t)
        th = self._grid_spline(u)
        rate = self._grid_spline(u, 1) * du
        thm = self._marker_spline(u)
        ratem = self._marker_spline(u, 1) * du
        p = None
        if self._pressure_spline is not None:
            p = tuple(float(max(v, 0.0)) for v in self._pressure_spline(u))
        return TargetSample(t, thm, th, ratem, rate, p)

    def spec(self) -> dict:
        """A JSON-able description (pressures in Pa, times in s) for the trial's record."""
        return dict(self._spec)


@dataclass(frozen=True)
class _PeriodicPhase:
    """u(t) = (1 - cos 2 pi f t) / 2 and du/dt (picklable, unlike a closure)."""

    frequency_hz: float

    def __call__(self, t: float) -> tuple[float, float]:
        w = 2.0 * math.pi * self.frequency_hz
        return 0.5 * (1.0 - math.cos(w * t)), 0.5 * w * math.sin(w * t)


@dataclass(frozen=True)
class _SequencePhase:
    """u(t) through knots 0, 1, ..., k: hold knot j for holds[j], then a raised cosine of
    transitions[j] to knot j + 1; after the last hold stay at k."""

    holds: tuple[float, ...]
    transitions: tuple[float, ...]

    def __call__(self, t: float) -> tuple[float, float]:
        start = 0.0
        for j, hold in enumerate(self.holds):
            if t < start + hold:
                return float(j), 0.0
            start += hold
            if j == len(self.transitions):
                break
            tr = self.transitions[j]
            if t < start + tr:
                x = (t - start) / tr
                return j + 0.5 * (1.0 - math.cos(math.pi * x)), 0.5 * math.pi / tr * math.sin(
                    math.pi * x)
            start += tr
        return float(len(self.holds) - 1), 0.0


def _shape_function(statics) -> Callable[[Sequence[float]], Target]:
    """``statics``: a StaticsSolver (the target at P is its static shape) or a callable
    P -> Target (e.g. the Cosserat rod's own settled shape, core.experiments)."""
    if hasattr(statics, "solve"):
        return lambda p: target_from_pressures(statics, p)
    if callable(statics):
        return statics
    raise TypeError("statics must be a StaticsSolver or a callable pressures -> Target")


def _spline(u: np.ndarray, values: np.ndarray) -> CubicSpline:
    return CubicSpline(u, values, axis=0, bc_type="natural")


def periodic_between(statics, pressures_a_pa, pressures_b_pa, frequency_hz: float,
                     duration_s: float, *, grid: Grid,
                     table_points: int = TABLE_POINTS,
                     feedforward: Callable[[np.ndarray], np.ndarray] | None = None
                     ) -> Trajectory:
    """theta*(s, t) = the static shape at P(t) = P_a + (P_b - P_a) (1 - cos 2 pi f t) / 2,
    starting at P_a. ``statics`` is a StaticsSolver or a callable P -> Target; ``grid`` is the
    grid the target lives on (the controller's). The trajectory's pressures (the tracking
    feedforward) are P(t) itself, or with ``feedforward`` (theta on the grid -> pressures,
    e.g. core.inverse_statics.InverseStatics.pressures) what it says holds each table shape:
    the controller's own model, not the pressures that generated the shapes (issue 34). No
    validation of the rig's limits here: ``check_trajectory`` does that."""
    pa = np.asarray(pressures_a_pa, dtype=float)
    pb = np.asarray(pressures_b_pa, dtype=float)
    f = float(frequency_hz)
    if not (math.isfinite(f) and f > 0):
        raise ValueError(f"frequency_hz must be positive, got {frequency_hz!r}")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be positive, got {duration_s!r}")
    if pa.shape != pb.shape:
        raise ValueError("the two pressure vectors must have one entry per muscle each")
    shape_of = _shape_function(statics)
    u = np.linspace(0.0, 1.0, int(table_points))
    targets = [shape_of(tuple(float(v) for v in pa + (pb - pa) * x)) for x in u]
    grid_tab = np.array([t.theta_grid_rad for t in targets])
    if grid_tab.shape[1] != grid.n:
        raise ValueError(f"the shapes have {grid_tab.shape[1]} grid values, the grid {grid.n}")
    marker_tab = np.array([t.theta_markers_rad for t in targets])
    if feedforward is None:
        pressures = np.outer(1.0 - u, pa) + np.outer(u, pb)
    else:
        pressures = np.array([feedforward(row) for row in grid_tab])
    spec = {"kind": "periodic", "pressures_a_pa": pa.tolist(), "pressures_b_pa": pb.tolist(),
            "frequency_hz": f, "duration_s": float(duration_s), "profile": "raised_cosine",
            "feedforward": "generating pressures" if feedforward is None else "model"}
    return Trajectory("periodic", float(duration_s), 1.0 / f, _PeriodicPhase(f),
                      _spline(u, grid_tab), _spline(u, marker_tab), _spline(u, pressures),
                      spec)


def posture_sequence(targets: list[Target], hold_s: list[float], transition_s: list[float],
                     duration_s: float | None, *, grid: Grid, statics=None,
                     table_points: int = 17) -> Trajectory:
    """Hold ``targets[j]`` for ``hold_s[j]``, then a raised-cosine transition of
    ``transition_s[j]`` to ``targets[j + 1]``; ``duration_s`` None: the sequence's total. One
    hold per posture (a single number is used for all), one transition per gap (likewise).

    Between postures the shape is, by default, interpolated linearly in the phase. With
    ``statics`` (a StaticsSolver or a callable P -> Target) and pressures on every posture, it
    is instead the static shape at the interpolated pressures (``table_points`` per transition,
    a spline per gap, as ``periodic_between``), so the transition passes through shapes the arm
    can hold and agrees with the feedforward pressures: the linear blend of a curled and a
    straight shape is not an equilibrium (docs/results.md section 8 measures both)."""
    k = len(targets)
    if k < 2:
        raise ValueError(f"targets: a sequence needs at least two postures, got {k}")
    holds = _per(hold_s, k, "hold_s")
    trans = _per(transition_s, k - 1, "transition_s")
    for name, values in (("hold_s", holds), ("transition_s", trans)):
        for v in values:
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v!r}")
    total = sum(holds) + sum(trans)
    dur = total if duration_s is None else float(duration_s)
    if not (math.isfinite(dur) and dur > 0):
        raise ValueError(f"duration_s must be positive, got {duration_s!r}")
    grid_tab = np.array([np.asarray(t.theta_grid_rad, float) for t in targets])
    if grid_tab.shape[1] != grid.n:
        raise ValueError(f"targets: the shapes have {grid_tab.shape[1]} grid values, "
                         f"the grid {grid.n}")
    marker_tab = np.array([np.asarray(t.theta_markers_rad, float) for t in targets])
    pressures = [t.pressures_pa for t in targets]
    has_pressures = all(p is not None for p in pressures)
    spec = {"kind": "sequence",
            "waypoints_pa": [list(p) if p is not None else None for p in pressures],
            "waypoints_markers_rad": marker_tab.round(6).tolist(),
            "holds_s": holds, "transitions_s": trans, "duration_s": dur,
            "profile": "raised_cosine"}
    phase = _SequencePhase(tuple(holds), tuple(trans))
    p_tab = np.array(pressures, dtype=float) if has_pressures else None
    if statics is not None and has_pressures:
        shape_of = _shape_function(statics)
        x = np.linspace(0.0, 1.0, int(table_points))
        grids, markers = [], []
        for j in range(k - 1):
            gap = [shape_of(tuple(float(v) for v in p_tab[j] + (p_tab[j + 1] - p_tab[j]) * xi))
                   for xi in x]
            grids.append(_spline(x, np.array([t.theta_grid_rad for t in gap])))
            markers.append(_spline(x, np.array([t.theta_markers_rad for t in gap])))
        spec["interpolation"] = "statics"
        return Trajectory("sequence", dur, total, phase, _Gaps(tuple(grids)),
                          _Gaps(tuple(markers)), _Linear(p_tab), spec)
    # Each gap is its own segment, linear in u: a cubic through three or more postures would
    # overshoot between them. The raised cosine makes the motion smooth in time (du/dt = 0 at
    # every knot, so the kink in u is invisible in t).
    spec["interpolation"] = "linear"
    return Trajectory("sequence", dur, total, phase, _Linear(grid_tab), _Linear(marker_tab),
                      _Linear(p_tab) if has_pressures else None, spec)


@dataclass(frozen=True)
class _Gaps:
    """One spline per gap over its own x in [0, 1], called like a CubicSpline over u = 0..k."""

    splines: tuple

    def __call__(self, u: float, nu: int = 0) -> np.ndarray:
        k = len(self.splines)
        u = min(max(float(u), 0.0), float(k))
        j = min(int(math.floor(u)), k - 1)
        return self.splines[j](u - j, nu)


@dataclass(frozen=True)
class _Linear:
    """Piecewise linear over the knots u = 0..k, called like a CubicSpline: (u) the values,
    (u, 1) their u-derivative."""

    values: np.ndarray

    def __call__(self, x: float, nu: int = 0) -> np.ndarray:
        k = self.values.shape[0] - 1
        x = min(max(float(x), 0.0), float(k))
        j = min(int(math.floor(x)), k - 1)
        slope = self.values[j + 1] - self.values[j]
        if nu == 1:
            return slope.copy()
        return self.values[j] + (x - j) * slope


def _per(values, count: int, name: str) -> list[float]:
    if np.ndim(values) == 0:
        return [float(values)] * count
    out = [float(v) for v in values]
    if len(out) == 1:
        return out * count
    if len(out) != count:
        raise ValueError(f"{name} needs {count} values (or one for all), got {len(out)}")
    return out


def check_trajectory(rig, controller_config=None, *, pressures_pa: Sequence | None = None,
                     frequency_hz: float | None = None, hold_s=None, transition_s=None,
                     duration_s: float | None = None, shapes: int | None = None) -> None:
    """Refuse what the rig cannot follow; each ValueError names its field.

    ``pressures_pa``: the endpoints (periodic) or waypoints (sequence) in Pa, one vector per
    shape; ``shapes``: how many shapes the trajectory has (default: the pressure vectors);
    ``frequency_hz`` for a periodic trajectory; ``hold_s``/``transition_s`` for a sequence.
    The rate check: a periodic P(t) changes at most pi f |P_b - P_a| Pa/s, a raised-cosine
    transition at most pi |dP| / (2 T); both must stay within the regulators' slew limit
    (rig.regulator.slew_rate_pa_s), or the regulators cannot follow the feedforward itself."""
    n_muscles = rig.n_muscles
    pmax = np.array(rig.max_pressures_pa, dtype=float)
    if controller_config is not None:
        pmax = np.minimum(pmax, controller_config.max_pressure_pa)
    vectors = [] if pressures_pa is None else list(pressures_pa)
    count = shapes if shapes is not None else len(vectors)
    if count < 2:
        raise ValueError(f"shapes: a trajectory needs at least two shapes, got {count}")
    for i, p in enumerate(vectors):
        arr = np.asarray(p, dtype=float).ravel()
        if arr.size != n_muscles:
            raise ValueError(f"pressures_pa[{i}]: needs {n_muscles} values (one per muscle), "
                             f"got {arr.size}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"pressures_pa[{i}]: must be finite numbers")
        if np.any(arr < 0) or np.any(arr > pmax + 1e-9):
            raise ValueError(f"pressures_pa[{i}]: {np.round(arr / 1e3, 3).tolist()} kPa outside "
                             f"[0, {np.round(pmax / 1e3, 3).tolist()}] kPa")
    if len(vectors) >= 2 and all(np.array_equal(np.asarray(v, float), np.asarray(vectors[0],
                                                                                  float))
                                 for v in vectors[1:]):
        raise ValueError("shapes: every pressure vector is the same, so the target does not "
                         "move (a trajectory needs at least two different shapes)")
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s: must be positive, got {duration_s!r}")
    slew = float(rig.regulator.slew_rate_pa_s)
    if frequency_hz is not None:
        f = float(frequency_hz)
        if not (math.isfinite(f) and f > 0):
            raise ValueError(f"frequency_hz: must be positive, got {frequency_hz!r}")
        if len(vectors) >= 2:
            dp = float(np.max(np.abs(np.asarray(vectors[1], float)
                                      - np.asarray(vectors[0], float))))
            rate = math.pi * f * dp
            if rate > slew:
                raise ValueError(
                    f"frequency_hz: {f:g} Hz asks {rate / 1e3:.1f} kPa/s of the regulators "
                    f"(pi f |P_b - P_a|), more than their slew limit {slew / 1e3:g} kPa/s; "
                    f"at most {slew / (math.pi * dp):.3g} Hz for these endpoints")
    if hold_s is not None:
        for v in _per(hold_s, max(count, 1), "hold_s"):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"hold_s: must be positive, got {v!r}")
    if transition_s is not None:
        trans = _per(transition_s, count - 1, "transition_s")
        for v in trans:
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"transition_s: must be positive, got {v!r}")
        for j, tr in enumerate(trans):
            if j + 1 < len(vectors):
                dp = float(np.max(np.abs(np.asarray(vectors[j + 1], float)
                                          - np.asarray(vectors[j], float))))
                rate = math.pi * dp / (2.0 * tr)
                if rate > slew:
                    raise ValueError(
                        f"transition_s[{j}]: {tr:g} s asks {rate / 1e3:.1f} kPa/s of the "
                        f"regulators (pi |dP| / 2T), more than their slew limit "
                        f"{slew / 1e3:g} kPa/s; at least {math.pi * dp / (2 * slew):.3g} s")
