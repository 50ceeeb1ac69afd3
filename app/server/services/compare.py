"""A comparison of 2-6 recorded trials, as the routes ask for it: the records read, checked
(ids, count, rigs), aligned (app/server/records/compare.py), and given back on one time axis
as JSON, CSV or one MCAP with every trial under its own prefix.

Errors are the domain's (app/server/api/errors.py), each naming the field and the trial: a
malformed list, too few or too many ids are 422s (the schema's pattern says so too); an unknown
id, or a shift for a trial not compared, is a 404; what the records themselves refuse is a 409
(one trial listed twice, a trial of another rig than ``rig`` asks for, rigs whose muscle or
marker counts differ, a trial without samples, an alignment instant a trial lacks).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import threading
from collections import OrderedDict
from dataclasses import dataclass
from datetime import UTC, timedelta
from typing import Any

import numpy as np

from app.server.api.errors import Conflict, NotFound, Unprocessable
from app.server.lab import Lab
from app.server.records.compare import (
    MAX_TRIALS,
    MIN_TRIALS,
    Alignment,
    AlignmentError,
    TrialSeries,
    align,
    events_of,
    parse_align,
    series_from_samples,
    settings_table,
)
from app.server.records.frames import FrameRecord, read_index
from app.server.services import service

__all__ = ["Compared", "compare_trials", "compare_public", "compare_csv", "parse_ids",
           "parse_shifts", "compare_mcap", "parse_instants", "rods_at", "AT_PATTERN"]

_ID = r"[0-9]{1,16}"
_SHIFT = r"[0-9]{1,16}:[+-]?[0-9]{1,4}(\.[0-9]{0,6})?"
IDS_PATTERN = rf"^{_ID}(,{_ID}){{{MIN_TRIALS - 1},{MAX_TRIALS - 1}}}$"
SHIFTS_PATTERN = rf"^{_SHIFT}(,{_SHIFT}){{0,{MAX_TRIALS - 1}}}$"
_AT = r"[0-9]{1,16}:[0-9]{1,4}(\.[0-9]{0,6})?"
AT_PATTERN = rf"^{_AT}(,{_AT}){{0,{MAX_TRIALS - 1}}}$"

_RECORD_KEYS = ("name", "status", "rig_name", "tags", "timeout_s", "note")


@dataclass
class Compared:
    """What one comparison read and decided: the records, samples, series and alignment."""

    ids: list[int]
    trials: list[dict[str, Any]]          # TrialPublic dumps, in ids' order
    rows: list[Any]                       # the Trial rows
    samples: list[list[Any]]              # each trial's Sample rows
    frames: list[list[FrameRecord]]
    series: list[TrialSeries]
    muscles: list[list[str]]
    alignment: Alignment
    settings: dict[str, list[dict[str, Any]]]
    differing: int
    warnings: list[str]


def parse_ids(text: str) -> list[int]:
    """``"3,5,8"`` as ids: 2 to 6 of them, each once."""
    parts = text.split(",") if text else []
    if not parts or any(re.fullmatch(_ID, p) is None for p in parts):
        raise Unprocessable("ids", f"a comma-separated list of trial ids (digits, up to 16), "
                            f"got {text!r}")
    ids = [int(p) for p in parts]
    if len(ids) < MIN_TRIALS:
        raise Unprocessable("ids", f"a comparison needs at least {MIN_TRIALS} trials, got "
                            f"{len(ids)}")
    if len(ids) > MAX_TRIALS:
        raise Unprocessable("ids", f"at most {MAX_TRIALS} trials are compared, got {len(ids)}")
    twice = sorted({i for i in ids if ids.count(i) > 1})
    if twice:
        raise Conflict(f"ids: trial {twice[0]} is listed twice")
    return ids


def parse_shifts(text: str | None) -> dict[int, float]:
    """``"5:0.7,8:-0.25"`` (trial id: shift in s) as a dict."""
    out: dict[int, float] = {}
    if not text:
        return out
    parts = text.split(",")
    if len(parts) > MAX_TRIALS:
        raise Unprocessable("shifts", f"at most {MAX_TRIALS} shifts, got {len(parts)}")
    for part in parts:
        if re.fullmatch(_SHIFT, part) is None:
            raise Unprocessable("shifts", f"each entry is <trial id>:<shift s> (a decimal, "
                                f"at most 4 digits before the point and 6 after), got {part!r}")
        tid, _sep, value = part.partition(":")
        if int(tid) in out:
            raise Conflict(f"shifts: trial {int(tid)} is given two shifts")
        out[int(tid)] = float(value)
    return out


def _rig_params(lab: Lab, rig_config_id: int | None) -> dict[str, Any]:
    return {} if rig_config_id is None else service.rig_config_public(lab, rig_config_id)["params"]


def compare_trials(lab: Lab, ids: list[int], align_text: str = "start",
                   shifts: dict[int, float] | None = None, rig: str | None = None) -> Compared:
    """The trials ``ids`` read, checked and aligned by ``align_text`` (records/compare.py's
    modes), with ``shifts`` (trial id -> s) overriding the computed shifts; ``rig``: every
    trial must be that rig's."""
    try:
        mode, event = parse_align(align_text)
    except AlignmentError as exc:
        raise Unprocessable(exc.field, exc.message) from None
    rows, trials, samples, frames, series, muscles = [], [], [], [], [], []
    rigs: dict[int, dict[str, Any]] = {}
    for tid in ids:
        row, _n = service.get_trial(lab, tid)  # NotFound: "trial 99 not found"
        if rig is not None and row.rig_name != rig:
            raise Conflict(f"ids: trial {tid} belongs to rig {row.rig_name!r}, not {rig!r}")
        s = service.samples_of(lab, tid)
        if lab.frames is not None and row.status == "running":
            lab.frames.flush(2.0)
        directory = lab.frames_path(row.frames_dir)
        fr = read_index(directory) if directory is not None else []
        public = service.trial_public(lab, row, len(s)).model_dump()
        if not s:
            raise Conflict(f"ids: trial {tid} has no samples (nothing to compare)")
        rate = (public.get("controller") or {}).get("rate_hz")
        period = 1.0 / float(rate) if rate else lab.period_s
        rows.append(row)
        trials.append(public)
        samples.append(s)
        frames.append(fr)
        series.append(series_from_samples(public, s, period, [f.t_s for f in fr]))
        muscles.append(service.trial_muscles(lab, row, s))
        rigs[tid] = _rig_params(lab, row.rig_config_id)
    for what, count in (("muscle", lambda x: x.command_kpa.shape[1]),
                        ("marker", lambda x: x.theta_rad.shape[1])):
        counts = {x.id: count(x) for x in series}
        if len(set(counts.values())) > 1:
            listed = ", ".join(f"trial {i} ({trials[k]['rig_name']}): {counts[i]}"
                               for k, i in enumerate(ids))
            raise Conflict(f"ids: the trials' rigs are incompatible: their {what} counts "
                           f"differ ({listed}); compare trials of one arm")
    for tid in shifts or {}:
        if tid not in ids:
            raise NotFound(f"shifts: trial {tid} is not among the compared ids "
                           f"({', '.join(map(str, ids))})")
    try:
        alignment = align(series, mode, event, shifts)
    except AlignmentError as exc:
        # The instant a trial's record lacks (not converged, no such event): its state.
        raise Conflict(f"{exc.field}: {exc.message}") from None
    records = {tid: {"record": {k: t.get(k) for k in _RECORD_KEYS},
                     "target": t.get("target") or {}, "controller": t.get("controller") or {},
                     "rig": rigs[tid]} for tid, t in zip(ids, trials, strict=True)}
    table, differing = settings_table(records)
    warnings = []
    names = {t["rig_name"] for t in trials}
    if len(names) > 1:
        warnings.append("the trials ran on different rigs (" + ", ".join(
            f"#{t['id']} {t['rig_name']}" for t in trials) + "): see the rig_name row")
    if any(not r["same"] for r in table.get("rig", [])) and len(names) == 1:
        warnings.append("the rig's parameters differ between the trials (a calibration "
                        "applied between them?): see the rig rows")
    return Compared(ids=ids, trials=trials, rows=rows, samples=samples, frames=frames,
                    series=series, muscles=muscles, alignment=alignment, settings=table,
                    differing=differing, warnings=warnings)


def _clean(a: np.ndarray, nd: int = 6) -> list:
    """An array as JSON-ready lists: rounded, NaN (and inf) as null."""
    a = np.asarray(a, dtype=float)
    out = np.round(a, nd).astype(object)
    out[~np.isfinite(a)] = None
    return out.tolist()


def compare_public(c: Compared) -> dict[str, Any]:
    out = []
    for t, s, fr, m in zip(c.trials, c.series, c.frames, c.muscles, strict=True):
        shift = c.alignment.shift_of(t["id"])
        events = events_of(s)
        out.append({
            "id": t["id"], "name": t["name"], "status": t["status"], "rig_name": t["rig_name"],
            "started_at": t["started_at"], "muscles": m, "shift_s": shift,
            "duration_s": s.duration_s, "period_s": s.period_s,
            "events": events,
            "events_aligned": {k: round(v - shift, 6) for k, v in events.items()},
            "t_s": _clean(s.t_s), "t_aligned_s": _clean(s.t_s - shift),
            "error_norm": _clean(s.error_norm), "command_kpa": _clean(s.command_kpa, 4),
            "measured_kpa": _clean(s.measured_kpa, 4), "theta_rad": _clean(s.theta_rad),
            "target_theta_rad": _clean(s.target_theta_rad),
            "frames": [{"n": f.n, "t_s": f.t_s} for f in fr],
        })
    return {"ids": c.ids, "align": c.alignment.public(), "trials": out,
            "settings": c.settings, "differing": c.differing, "warnings": c.warnings}


def compare_csv(c: Compared) -> str:
    """One row per trial and instant: ``trial``, ``t_aligned_s`` (the comparison's clock),
    the trial's own ``t_s`` and its sample's columns (the samples CSV's names); leading
    ``# key: json`` lines carry the alignment, the trials and the settings that differ."""
    buf = io.StringIO()
    head = {"align": c.alignment.public(), "trials": [
        {k: t[k] for k in ("id", "name", "status", "rig_name", "started_at")} for t in c.trials],
        "differing": {part: [r for r in rows if not r["same"]]
                      for part, rows in c.settings.items()},
        "warnings": c.warnings}
    for key, value in head.items():
        buf.write(f"# {key}: {json.dumps(value)}\n")
    n_p = c.series[0].command_kpa.shape[1]
    n_m = c.series[0].theta_rad.shape[1]
    cols = (["trial", "t_aligned_s", "t_s", "k", "error_norm"]
            + [f"command{i + 1}_kpa" for i in range(n_p)]
            + [f"measured{i + 1}_kpa" for i in range(n_p)]
            + [f"theta{i + 1}_rad" for i in range(n_m)]
            + [f"target_theta{i + 1}_rad" for i in range(n_m)])
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)

    def cell(v: float) -> str:
        return "" if not math.isfinite(v) else repr(round(float(v), 6))

    for t, s, rows in zip(c.trials, c.series, c.samples, strict=True):
        shift = c.alignment.shift_of(t["id"])
        for i, row in enumerate(rows):
            w.writerow([t["id"], cell(s.t_s[i] - shift), cell(s.t_s[i]), row.k,
                        cell(s.error_norm[i]),
                        *map(cell, s.command_kpa[i]), *map(cell, s.measured_kpa[i]),
                        *map(cell, s.theta_rad[i]), *map(cell, s.target_theta_rad[i])])
    return buf.getvalue()


def compare_mcap(lab: Lab, c: Compared, dest) -> dict[str, int]:
    """The comparison as one MCAP (app/server/records/export_compare_mcap.py): every trial's
    channels under ``/trial_<id>``, stamped on the comparison's clock, which starts at the
    reference trial's start."""
    from app.server.records.export_compare_mcap import write_compare_mcap
    from app.server.records.export_mcap import TrialExport

    ref = c.rows[0].started_at
    t0 = ref if ref.utcoffset() is not None else ref.replace(tzinfo=UTC)
    exports = []
    for t, row, s, fr in zip(c.trials, c.rows, c.samples, c.frames, strict=True):
        shift = c.alignment.shift_of(t["id"])
        exports.append(TrialExport(trial=t, started_at=t0 - timedelta(seconds=shift),
                                   samples=s, grid=lab.statics.model.grid, frames=fr,
                                   frames_dir=lab.frames_path(row.frames_dir)))
    meta = {"align": c.alignment.public(), "ids": c.ids,
            "clock_start": t0.isoformat(), "warnings": c.warnings}
    return write_compare_mcap(dest, exports, meta)


# -- the page's rods at one instant ----------------------------------------------------------
# Each compared trial's timeline (its samples and frames), kept for the page's scrubbing: the
# playback's cache keeps one trial, and six trials asked in turn would reread each every time.
_TIMELINES: OrderedDict[tuple[int, int], Any] = OrderedDict()
_TIMELINES_MAX = 2 * MAX_TRIALS
_TIMELINES_LOCK = threading.Lock()


def parse_instants(text: str) -> list[tuple[int, float]]:
    """``"3:1.25,5:1.3"`` (trial id: its own time, s) as pairs: 1 to 6 of them, each id once."""
    if re.fullmatch(AT_PATTERN, text or "") is None:
        raise Unprocessable("at", f"1 to {MAX_TRIALS} entries <trial id>:<its own time s> "
                            f"(a decimal, at most 4 digits before the point), got {text!r}")
    out = [(int(i), float(t)) for i, t in (p.split(":") for p in text.split(","))]
    ids = [i for i, _t in out]
    twice = sorted({i for i in ids if ids.count(i) > 1})
    if twice:
        raise Conflict(f"at: trial {twice[0]} is listed twice")
    return out


def _timeline(lab: Lab, trial_id: int):
    from app.server.records.playback import TrialTimeline

    row, _n = service.get_trial(lab, trial_id)  # NotFound
    key = (id(lab), trial_id)
    with _TIMELINES_LOCK:
        tl = _TIMELINES.get(key)
        if tl is not None and tl.status != "running" and row.status == tl.status:
            _TIMELINES.move_to_end(key)
            return tl
    samples = service.samples_of(lab, trial_id)
    directory = lab.frames_path(row.frames_dir)
    frames = read_index(directory) if directory is not None else []
    target = json.loads(row.target_json).get("theta_markers_rad")
    tl = TrialTimeline(trial_id, row.status, [s.t_s for s in samples], samples, target, frames,
                       directory)
    with _TIMELINES_LOCK:
        _TIMELINES[key] = tl
        _TIMELINES.move_to_end(key)
        while len(_TIMELINES) > _TIMELINES_MAX:
            _TIMELINES.popitem(last=False)
    return tl


def _points(grid, theta_markers) -> list[list[float]] | None:
    if not theta_markers:
        return None
    from core.estimation import grid_from_markers
    from core.kinematics import centreline

    rod = centreline(grid, grid_from_markers(grid, np.asarray(theta_markers, dtype=float)))
    return [[round(float(y), 5), round(float(z), 5)] for y, z in rod]


def rods_at(lab: Lab, instants: list[tuple[int, float]]) -> list[dict[str, Any]]:
    """Each trial's rod and target shape at its own time: one request for the page's side
    view, whatever the number of trials."""
    grid = lab.statics.model.grid
    out = []
    for tid, t in instants:
        inst = _timeline(lab, tid).instant(t, grid)
        out.append({"trial_id": tid, "t_s": inst["t_s"], "k": inst["k"],
                    "points_m": inst["points_m"],
                    "target_points_m": _points(grid, inst["target_markers_rad"])})
    return out
