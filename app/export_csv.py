"""A trial's samples as CSV: leading ``#`` lines carry the trial's record (target, controller
settings, rig, tags), then one row per loop period with the target's θ beside the estimate's.

Read it with ``pandas.read_csv(path, comment="#")``; the comment lines are ``# key: <json>``.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from typing import Any

__all__ = ["samples_csv", "SAMPLE_COLUMNS", "read_csv_header"]

SAMPLE_COLUMNS = ["k", "t_s", "error_norm", "command1_kpa", "command2_kpa", "measured1_kpa",
                  "measured2_kpa", "residual", "markers_found"]
HEADER_KEYS = ("id", "name", "status", "started_at", "rig_name", "rig_config_id", "tags",
               "note", "target", "controller", "timeout_s")


def _kpa(v: float | None) -> float | None:
    return None if v is None else round(v * 1e-3, 4)


def samples_csv(trial: dict[str, Any], samples: Sequence[Any], n_markers: int) -> str:
    """``trial``: the trial as the API shows it; ``samples``: app.db.Sample rows (Pa)."""
    buf = io.StringIO()
    for key in HEADER_KEYS:
        if key in trial:
            buf.write(f"# {key}: {json.dumps(trial[key], separators=(',', ':'))}\n")
    target = (trial.get("target") or {}).get("theta_markers_rad") or [None] * n_markers
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(SAMPLE_COLUMNS + [f"theta{i + 1}_rad" for i in range(n_markers)]
               + [f"target_theta{i + 1}_rad" for i in range(n_markers)])
    for s in samples:
        theta = json.loads(s.theta_markers_json) if s.theta_markers_json else [None] * n_markers
        w.writerow([s.k, round(s.t_s, 4), s.error_norm, _kpa(s.command1_pa),
                    _kpa(s.command2_pa), _kpa(s.measured1_pa), _kpa(s.measured2_pa),
                    s.residual, s.markers_found, *theta, *target])
    return buf.getvalue()


def read_csv_header(text: str) -> dict[str, Any]:
    """The ``# key: json`` lines at the top of an export, as a dict."""
    out: dict[str, Any] = {}
    for line in text.splitlines():
        if not line.startswith("# "):
            break
        key, _, value = line[2:].partition(": ")
        out[key] = json.loads(value)
    return out
