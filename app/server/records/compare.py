"""2-6 recorded trials on one time axis: each trial's series (‖e_θ‖, pressures, marker
angles), its named events, and the shift that puts it on the comparison's clock.

Pure: numpy arrays in, numbers out; no database, no web (the service reads the records,
app/server/services/compare.py). A trial's aligned time is ``t_s - shift_s`` (its own loop time
from its start, less its shift), so a trial whose arm started moving 0.7 s later than the
reference's gets ``shift_s = 0.7``.

Alignments (``Alignment.mode``):
- ``start``: no shift (every trial from its own start);
- ``target_change``: the target's first change: a moving target's first instant off its
  initial shape; a fixed target's is the trial's start (the trial sets it then);
- ``convergence``: the start of the stretch under the stopping error that converged it
  (``time_to_converge_s``); a trial that did not converge has no such instant;
- ``event:<name>``: one of the trial's named events (``events_of``);
- ``auto``: the shift that best aligns the marker angles with the reference's (the first
  trial): least squares over shifts, on a grid a quarter of a control period apart, refined
  by a parabola through the best three; its value (the RMS marker-angle residual at that
  shift, and at no shift) is reported.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["ALIGN_MODES", "ALIGN_PATTERN", "MAX_TRIALS", "MIN_TRIALS", "AlignmentError",
           "Alignment", "TrialSeries", "TrialShift", "align", "auto_shift", "events_of",
           "parse_align", "series_from_samples", "settings_table"]

MIN_TRIALS, MAX_TRIALS = 2, 6
ALIGN_MODES = ("start", "target_change", "convergence", "auto")  # and "event:<name>"
ALIGN_PATTERN = r"^(start|target_change|convergence|auto|event:[a-z_]{1,40})$"
# The largest shift taken (an override, or the search's reach): the API's pattern allows four
# integer digits; a trial lasts at most an hour.
MAX_SHIFT_S = 9999.999999


class AlignmentError(ValueError):
    """An alignment the trials cannot take; ``field`` names the input that asked for it."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field, self.message = field, message


@dataclass
class TrialSeries:
    """One trial's recorded series, SI but for the pressures (kPa, as the API gives them)."""

    id: int
    t_s: np.ndarray                      # (n,) loop time from the trial's start
    error_norm: np.ndarray               # (n,) NaN where no estimate
    command_kpa: np.ndarray              # (n, N)
    measured_kpa: np.ndarray             # (n, N) NaN without a reading
    theta_rad: np.ndarray                # (n, m) NaN where no estimate
    target_theta_rad: np.ndarray         # (n, m) the target that period
    period_s: float                      # the controller's period (1 / rate)
    status: str = ""
    time_to_converge_s: float | None = None
    frames_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def duration_s(self) -> float:
        ends = [float(self.t_s[-1]) if len(self.t_s) else 0.0,
                float(self.frames_t_s[-1]) if len(self.frames_t_s) else 0.0]
        return max(ends)


@dataclass
class TrialShift:
    id: int
    shift_s: float
    source: str                          # the mode that gave it, or "override"
    rms_rad: float | None = None         # auto: the residual at this shift
    rms_at_zero_rad: float | None = None  # auto: the residual with no shift


@dataclass
class Alignment:
    mode: str                            # start | target_change | convergence | auto | event
    event: str | None                    # event:<name>'s name
    reference: int                       # the trial the others are put on
    shifts: list[TrialShift]
    method: str                          # what the shift is, in words

    def shift_of(self, trial_id: int) -> float:
        return next(s.shift_s for s in self.shifts if s.id == trial_id)

    def public(self) -> dict[str, Any]:
        return {"mode": self.mode, "event": self.event, "reference": self.reference,
                "method": self.method,
                "shifts": [{"id": s.id, "shift_s": s.shift_s, "source": s.source,
                            "rms_rad": s.rms_rad, "rms_at_zero_rad": s.rms_at_zero_rad}
                           for s in self.shifts]}


def parse_align(text: str) -> tuple[str, str | None]:
    """``start`` | ``target_change`` | ``convergence`` | ``auto`` | ``event:<name>`` as
    (mode, event name)."""
    if re.fullmatch(ALIGN_PATTERN, text) is not None:
        return ("event", text[6:]) if text.startswith("event:") else (text, None)
    raise AlignmentError("align", f"unknown alignment {text!r}: one of "
                         f"{', '.join(ALIGN_MODES)} or event:<name>")


def _vectors(rows: Sequence[Any], width: int, scale: float = 1.0) -> np.ndarray:
    out = np.full((len(rows), width), np.nan)
    for i, row in enumerate(rows):
        if row is None:
            continue
        values = json.loads(row) if isinstance(row, str) else row
        for j, v in enumerate(values[:width]):
            if v is not None:
                out[i, j] = float(v) * scale
    return out


def series_from_samples(trial: Mapping[str, Any], samples: Sequence[Any], period_s: float,
                        frames_t_s: Iterable[float] = ()) -> TrialSeries:
    """A trial's series from its record (the API's trial dict) and its sample rows
    (app.server.records.db.Sample: Pa and JSON text inside)."""
    target = (trial.get("target") or {}).get("theta_markers_rad") or []
    n_m = max([len(target)] + [len(json.loads(s.theta_markers_json)) for s in samples[:1]
                               if s.theta_markers_json])
    n_p = max([len(json.loads(s.command_pa_json)) for s in samples[:1]] or [0])
    moving = [s.target_theta_markers_json or target for s in samples]
    return TrialSeries(
        id=int(trial["id"]),
        t_s=np.array([float(s.t_s) for s in samples]),
        error_norm=np.array([np.nan if s.error_norm is None else float(s.error_norm)
                             for s in samples]),
        command_kpa=_vectors([s.command_pa_json for s in samples], n_p, 1e-3),
        measured_kpa=_vectors([s.measured_pa_json for s in samples], n_p, 1e-3),
        theta_rad=_vectors([s.theta_markers_json for s in samples], n_m),
        target_theta_rad=_vectors(moving, n_m),
        period_s=float(period_s), status=str(trial.get("status") or ""),
        time_to_converge_s=trial.get("time_to_converge_s"),
        frames_t_s=np.array(sorted(float(t) for t in frames_t_s)))


def _target_change(s: TrialSeries) -> float:
    target = s.target_theta_rad
    if len(target) < 2:
        return 0.0
    first = target[0]
    moved = np.nanmax(np.abs(target - first), axis=1) > 1e-9
    if not moved.any():
        return 0.0  # a fixed target: set at the start
    return float(s.t_s[int(np.argmax(moved))])


def events_of(s: TrialSeries) -> dict[str, float]:
    """The named instants of a trial (s from its start): ``start``, ``target_change``,
    ``first_estimate`` (the first period with marker angles), ``first_frame`` (the first
    recorded camera frame), ``converged`` (its converging stretch's start; converged trials
    only), ``end`` (its last sample)."""
    out: dict[str, float] = {"start": 0.0}
    if len(s.t_s):
        out["target_change"] = _target_change(s)
        seen = ~np.isnan(s.theta_rad).all(axis=1) if s.theta_rad.size else np.zeros(0, bool)
        if seen.any():
            out["first_estimate"] = float(s.t_s[int(np.argmax(seen))])
    if len(s.frames_t_s):
        out["first_frame"] = float(s.frames_t_s[0])
    if s.status == "converged" and s.time_to_converge_s is not None:
        out["converged"] = float(s.time_to_converge_s)
    if len(s.t_s):
        out["end"] = float(s.t_s[-1])
    return out


def _valid_theta(s: TrialSeries) -> tuple[np.ndarray, np.ndarray]:
    ok = ~np.isnan(s.theta_rad).any(axis=1) if s.theta_rad.size else np.zeros(0, bool)
    return s.t_s[ok], s.theta_rad[ok]


def _resample(t: np.ndarray, y: np.ndarray, at: np.ndarray) -> np.ndarray:
    """(len(at), m): each column interpolated, held at its first and last value outside."""
    return np.stack([np.interp(at, t, y[:, j]) for j in range(y.shape[1])], axis=1)


def _costs(grid: np.ndarray, a: np.ndarray, t: np.ndarray, y: np.ndarray,
           lags: np.ndarray) -> np.ndarray:
    """Mean squared marker-angle difference of ``a`` (on ``grid``) and (t, y) shifted by each
    lag: y read at grid + lag."""
    out = np.empty(len(lags))
    for i, lag in enumerate(lags):
        d = a - _resample(t, y, grid + lag)
        out[i] = float(np.mean(d * d))
    return out


def auto_shift(ref: TrialSeries, other: TrialSeries, max_shift_s: float | None = None
               ) -> tuple[float, float, float]:
    """The shift of ``other`` that best puts its marker angles on ``ref``'s: (shift_s, RMS per
    marker angle at that shift, RMS at no shift), rad. Least squares over shifts, on
    ``ref``'s span, each trial's angles interpolated and held at their first and last values
    beyond their ends (the hanging arm before, the last shape after): a search over every
    shift a control period apart, then one an eighth of a period apart around the best,
    refined by a parabola through the best three."""
    tr, yr = _valid_theta(ref)
    to, yo = _valid_theta(other)
    if len(tr) < 2 or len(to) < 2:
        bad = ref if len(tr) < 2 else other
        raise AlignmentError("align", f"auto: trial {bad.id} has fewer than two periods "
                             "with marker angles (nothing to align on)")
    if yr.shape[1] != yo.shape[1]:
        raise AlignmentError("align", f"auto: trials {ref.id} and {other.id} have different "
                             f"marker counts ({yr.shape[1]}, {yo.shape[1]})")
    period = min(ref.period_s, other.period_s)
    reach = max(float(tr[-1] - tr[0]), float(to[-1] - to[0]))
    reach = min(reach if max_shift_s is None else max_shift_s, MAX_SHIFT_S)
    coarse_grid = np.arange(tr[0], tr[-1] + period / 2, period)
    n_lag = int(math.ceil(reach / period))
    coarse = np.arange(-n_lag, n_lag + 1) * period
    # Whole periods: other's angles once on a grid wide enough for every shift, each shift a
    # slice of it (no interpolation per shift).
    a0 = _resample(tr, yr, coarse_grid)
    wide = _resample(to, yo, np.arange(-n_lag, len(coarse_grid) + n_lag) * period
                     + coarse_grid[0])
    n = len(coarse_grid)
    costs = np.array([float(np.mean((a0 - wide[i:i + n]) ** 2)) for i in range(len(coarse))])
    centre = float(coarse[int(np.argmin(costs))])
    step = period / 8.0
    grid = np.arange(tr[0], tr[-1] + period / 8, period / 4)
    a = _resample(tr, yr, grid)
    lags = centre + np.arange(-12, 13) * step
    lags = lags[np.abs(lags) <= reach + 1e-12]
    cost = _costs(grid, a, to, yo, lags)
    best = int(np.argmin(cost))
    shift = float(lags[best])
    if 0 < best < len(lags) - 1:
        c0, c1, c2 = cost[best - 1], cost[best], cost[best + 1]
        curv = c0 - 2 * c1 + c2
        if curv > 0:
            shift += step * 0.5 * (c0 - c2) / curv
    # The cost is a mean over instants and markers: its root is the RMS per marker angle.
    rms = math.sqrt(max(float(_costs(grid, a, to, yo, np.array([shift]))[0]), 0.0))
    rms_zero = math.sqrt(float(_costs(grid, a, to, yo, np.array([0.0]))[0]))
    return shift, rms, rms_zero


def align(series: Sequence[TrialSeries], mode: str, event: str | None = None,
          overrides: Mapping[int, float] | None = None,
          max_shift_s: float | None = None) -> Alignment:
    """Each trial's shift under ``mode`` (the first trial is the reference); ``overrides``
    (trial id → shift, s) replace the computed ones. A trial without the instant the mode
    needs is an AlignmentError naming it."""
    if not series:
        raise AlignmentError("ids", "no trials")
    overrides = dict(overrides or {})
    ids = [s.id for s in series]
    for tid in overrides:
        if tid not in ids:
            raise AlignmentError("shifts", f"trial {tid} is not among the compared ids "
                                 f"({', '.join(map(str, ids))})")
    for tid, v in overrides.items():
        if not math.isfinite(v) or abs(v) > MAX_SHIFT_S:
            raise AlignmentError("shifts", f"trial {tid}: shift {v} s outside "
                                 f"[-{MAX_SHIFT_S:g}, {MAX_SHIFT_S:g}] s")
    ref = series[0]
    shifts: list[TrialShift] = []
    if mode == "start":
        method = "each trial from its own start"
        shifts = [TrialShift(s.id, 0.0, mode) for s in series]
    elif mode in ("target_change", "convergence", "event"):
        name = {"target_change": "target_change", "convergence": "converged"}.get(mode, event)
        method = {"target_change": "the target's first change (a fixed target's: the start)",
                  "convergence": "the start of the converging stretch (time_to_converge_s)"
                  }.get(mode, f"the event {name!r}")
        missing = []
        times = {}
        for s in series:
            ev = events_of(s)
            if name in ev:
                times[s.id] = ev[name]
            elif s.id not in overrides:
                missing.append((s, ev))
        if missing:
            field = "align"
            what = ("did not converge" if name == "converged" else f"has no event {name!r}")
            parts = [f"trial {s.id} {what} ({s.status or 'no status'}; its events: "
                     f"{', '.join(ev)})" for s, ev in missing]
            raise AlignmentError(field, "; ".join(parts))
        zero = times.get(ref.id, overrides.get(ref.id, 0.0))
        shifts = [TrialShift(s.id, times[s.id] - zero if s.id in times else 0.0, mode)
                  for s in series]
    elif mode == "auto":
        method = ("least squares over shifts of the marker angles against the reference's "
                  "(every period, then an eighth of a period around the best, parabola-"
                  "refined); rms_rad: the RMS residual per marker angle at that shift")
        shifts = [TrialShift(ref.id, 0.0, mode, 0.0, 0.0)]
        for s in series[1:]:
            if s.id in overrides:
                shifts.append(TrialShift(s.id, 0.0, mode))
                continue
            shift, rms, rms0 = auto_shift(ref, s, max_shift_s)
            shifts.append(TrialShift(s.id, float(shift), mode, round(rms, 6), round(rms0, 6)))
    else:
        raise AlignmentError("align", f"unknown alignment {mode!r}")
    for sh in shifts:
        if sh.id in overrides:
            sh.shift_s, sh.source = float(overrides[sh.id]), "override"
            sh.rms_rad = sh.rms_at_zero_rad = None
        sh.shift_s = round(float(sh.shift_s), 6)
    return Alignment(mode=mode, event=event, reference=ref.id, shifts=shifts, method=method)


def settings_table(records: Mapping[int, Mapping[str, Mapping[str, Any]]]
                   ) -> tuple[dict[str, list[dict[str, Any]]], int]:
    """N trials' settings side by side: for each part (``record``, ``target``,
    ``controller``, ``rig``), one row per flattened key (app.columns.flatten's names) with
    every trial's value and ``same``; and how many rows differ. ``records``: trial id →
    part → nested dict."""
    from app.columns import flatten

    ids = list(records)
    parts: dict[str, list[dict[str, Any]]] = {}
    differing = 0
    names = []
    for rec in records.values():
        names.extend(p for p in rec if p not in names)
    for part in names:
        flat = {tid: flatten("", records[tid].get(part) or {}) for tid in ids}
        keys = sorted(set().union(*(f.keys() for f in flat.values())))
        rows = []
        for key in keys:
            values = [flat[tid].get(key) for tid in ids]
            same = all(v == values[0] for v in values[1:])
            differing += not same
            rows.append({"key": key, "values": values, "same": same})
        parts[part] = rows
    return parts, differing
