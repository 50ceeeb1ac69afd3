"""A trial's samples as CSV: leading ``#`` lines carry the trial's record (target, controller
settings, the rig's name and its parameters, tags, the muscles' names), then one row per loop
period with the target's θ beside the estimate's (the target that period: a tracking trial's
moves, its samples carry it; a posture trial's is its record's).

Pressures: one column per muscle, numbered in channel order, ``command1_kpa..commandN_kpa`` then
``measured1_kpa..measuredN_kpa`` (N = the trial's rig's muscle count; a two-muscle trial has
the columns it always had). The ``# muscles:`` line names muscle i (channel i) of the columns.

The QP's gain kappa(s) that period, one column per grid node, ``gain1..gainM`` (M = the rig's
grid.n_nodes, node k at s_k = (k - 1/2) L / M), after the theta columns, so that the columns
before them are where they always were; empty cells where the QP was not solved. A trial
recorded before migration 0003 stored no gain and has no such columns.

A named controller's own record of each period (``samples.controller_json``, issue 37: its
gains, its residual, what it learned that cycle) is the last column, ``controller``, one JSON
object a cell (empty for a period it was not asked), written only when some period has one, so
a paper-controller trial's columns are unchanged.
A 3D trial's (issue 38, app/server/records/three_d.py) adds, after the gain columns and
before ``controller``, per marker i = 1..m: its frame's rotation vector ``rx_i, ry_i, rz_i``
(rad, core/rod3d.py's world frame; ``core.rod3d.so3_exp`` gives the frame back), its
triangulated centre ``x_i, y_i, z_i`` (m), its ``confidence_i``, and the target's rotation
vector ``target_rx_i, target_ry_i, target_rz_i`` when its record has one; a ``# dimension: 3``
line says so in the header. Its ``theta<i>_rad`` are the markers' bend angles. A planar trial
has none of these.
Read it with ``pandas.read_csv(path, comment="#")``; the comment lines are ``# key: <json>``.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from typing import Any

from app.server.records.db import vector_of
from app.server.records.three_d import is_three_d, n_markers_3d, target_rotvecs

__all__ = ["samples_csv", "sample_columns", "columns_3d", "read_csv_header"]

# ``rig``: the rig parameters the trial ran with (its stored rig configuration), one line.
HEADER_KEYS = ("id", "name", "status", "started_at", "rig_name", "rig_config_id", "tags",
               "note", "target", "controller", "timeout_s", "rig")
# Written only for a tracking trial (core's trajectory spec, its summary).
TRACKING_KEYS = ("trajectory", "tracking")


def sample_columns(n_muscles: int) -> list[str]:
    """The per-period columns before the θ ones, for a trial of ``n_muscles`` muscles."""
    return (["k", "t_s", "error_norm"]
            + [f"command{i + 1}_kpa" for i in range(n_muscles)]
            + [f"measured{i + 1}_kpa" for i in range(n_muscles)]
            + ["residual", "markers_found"])


def columns_3d(m: int, target: bool) -> list[str]:
    """A 3D trial's columns for m markers (after the gain columns); ``target``: with the
    target's rotation vectors."""
    cols = [f"{c}_{i + 1}" for i in range(m) for c in ("rx", "ry", "rz")]
    cols += [f"{c}_{i + 1}" for i in range(m) for c in ("x", "y", "z")]
    cols += [f"confidence_{i + 1}" for i in range(m)]
    if target:
        cols += [f"target_{c}_{i + 1}" for i in range(m) for c in ("rx", "ry", "rz")]
    return cols


def _cells_3d(text: str | None, m: int, width: int) -> list[Any]:
    """A stored per-marker list (``width`` numbers a marker, or 1) as m * width cells."""
    values = json.loads(text) if text else []
    out: list[Any] = []
    for i in range(m):
        v = values[i] if i < len(values) else None
        if width == 1:
            out.append(v)
        else:
            out.extend(v if v is not None else [None] * width)
    return out


def samples_csv(trial: dict[str, Any], samples: Sequence[Any], n_markers: int,
                muscles: Sequence[str]) -> str:
    """``trial``: the trial as the API shows it; ``samples``: app.server.records.db.Sample rows
    (Pa);
    ``muscles``: the names of its muscles in channel order (their count is N)."""
    n = len(muscles)
    buf = io.StringIO()
    for key in HEADER_KEYS:
        if key in trial:
            buf.write(f"# {key}: {json.dumps(trial[key], separators=(',', ':'))}\n")
    for key in TRACKING_KEYS:  # a tracking trial's: what it followed and how well
        if trial.get(key) is not None:
            buf.write(f"# {key}: {json.dumps(trial[key], separators=(',', ':'))}\n")
    buf.write(f"# muscles: {json.dumps(list(muscles), separators=(',', ':'))}\n")
    three_d = is_three_d(samples, trial.get("target"))
    if three_d:
        buf.write("# dimension: 3\n")
    target = (trial.get("target") or {}).get("theta_markers_rad") or [None] * n_markers
    gains = [vector_of(s.gain_json, 1.0, 1) for s in samples]
    n_gain = max((len(g) for g in gains if g), default=0)
    records = [getattr(s, "controller_json", None) for s in samples]
    own = any(records)
    target_rot = target_rotvecs(trial.get("target")) if three_d else None
    m3 = max(n_markers_3d(samples), len(target_rot or [])) if three_d else 0
    target_cells = _cells_3d(json.dumps(target_rot), m3, 3) if target_rot else []
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(sample_columns(n) + [f"theta{i + 1}_rad" for i in range(n_markers)]
               + [f"target_theta{i + 1}_rad" for i in range(n_markers)]
               + [f"gain{i + 1}" for i in range(n_gain)]
               + (columns_3d(m3, bool(target_rot)) if three_d else [])
               + (["controller"] if own else []))
    for s, gain, record in zip(samples, gains, records, strict=True):
        extra = []
        if three_d:
            extra = (_cells_3d(getattr(s, "rotvec_markers_json", None), m3, 3)
                     + _cells_3d(getattr(s, "points_markers_json", None), m3, 3)
                     + _cells_3d(getattr(s, "confidence_json", None), m3, 1) + target_cells)
        theta = json.loads(s.theta_markers_json) if s.theta_markers_json else [None] * n_markers
        command = _fit(vector_of(s.command_pa_json, 1e-3, 4), n)
        measured = _fit(vector_of(s.measured_pa_json, 1e-3, 4), n)
        moving = getattr(s, "target_theta_markers_json", None)
        here = json.loads(moving) if moving else target
        w.writerow([s.k, round(s.t_s, 4), s.error_norm, *command, *measured,
                    s.residual, s.markers_found, *theta, *here, *_fit(gain, n_gain),
                    *extra, *([record or ""] if own else [])])
    return buf.getvalue()


def _fit(values: list[float | None] | None, n: int) -> list[float | None]:
    """``values`` as exactly n cells (empty cells for a missing reading)."""
    values = values or []
    return [values[i] if i < len(values) else None for i in range(n)]


def read_csv_header(text: str) -> dict[str, Any]:
    """The ``# key: json`` lines at the top of an export, as a dict."""
    out: dict[str, Any] = {}
    for line in text.splitlines():
        if not line.startswith("# "):
            break
        key, _, value = line[2:].partition(": ")
        out[key] = json.loads(value)
    return out
