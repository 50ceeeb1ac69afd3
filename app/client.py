"""A Python client of the lab server for notebooks and scripts.

    from app.client import LabClient
    lab = LabClient("http://127.0.0.1:8000", token)
    trial = lab.run_trial("p10", from_pressure_kpa=[10, 0], timeout_s=20, tags=["fig6"])
    df = lab.samples([trial["id"]])        # one row per loop period, the trial's record as columns
    [c["name"] for c in lab.controllers()]  # ['paper-p', 'paper-pd', 'tip-p', ...]
    lab.run_trial("tip-p", from_pressure_kpa=[15, 0], timeout_s=10,
                  controller={"name": "tip-p", "params": {"gain_pa_per_rad": 3e4}})

Only the standard library for HTTP (it runs from any lab machine that reaches the server);
pandas for ``samples``. Pressures are in kPa and angles in rad, as the API gives them.
"""

from __future__ import annotations

import io
import json
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from app.columns import flatten

# flatten: app.columns, re-exported
__all__ = ["LabClient", "LabError", "QueueClient", "RigStopped", "flatten", "frames_3d", "shape",
           "trajectory", "trial_item"]

# The trial's record copied onto each of its sample rows by ``samples``.
_TRIAL_COLUMNS = ("name", "status", "started_at", "rig_name", "rig_config_id",
                  "time_to_converge_s", "final_error", "note")


class LabError(RuntimeError):
    """The server answered with an error (``status``: the HTTP code, 0 when unreachable)."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(f"{status}: {message}" if status else message)
        self.status = status
        self.message = message


class RigStopped(LabError):
    """The rig is in ``estop`` or ``fault``: an operator pressed the e-stop, or the loop found
    a fault and vented. A script does not clear that on its own; an operator does (the
    dashboard, or ``LabClient.resume(clear=...)`` called on purpose). ``state`` and
    ``reason`` say what stopped it."""

    def __init__(self, state: str, reason: str | None) -> None:
        why = f" ({reason})" if reason else ""
        super().__init__(409, f"the rig is in {state}{why}; this script will not clear it. "
                         f"Clear it from the dashboard (or LabClient.resume(clear={state!r}) "
                         "once it is safe) and run again")
        self.state = state
        self.reason = reason


class LabClient:
    def __init__(self, url: str = "http://127.0.0.1:8000", token: str | None = None,
                 timeout_s: float = 30.0) -> None:
        self.url = url.rstrip("/")
        self.token = token
        self.timeout_s = timeout_s
        self._rig_configs: dict[int, dict | None] = {}
        self._n_muscles: int | None = None

    # -- HTTP ------------------------------------------------------------------------------------
    def request(self, method: str, path: str, body: Any = None,
                params: dict[str, Any] | None = None, raw: bool = False) -> Any:
        query = ""
        if params:
            pairs = [(k, str(v)) for k, v in params.items() if v is not None]
            query = "?" + urllib.parse.urlencode(pairs) if pairs else ""
        headers = {"Content-Type": "application/json"}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path + query, data=data, method=method,
                                     headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
                payload = resp.read()
        except urllib.error.HTTPError as exc:
            text = exc.read().decode(errors="replace")
            try:
                detail = json.loads(text).get("detail", text)
            except (json.JSONDecodeError, AttributeError):
                detail = text
            raise LabError(exc.code, f"{method} {path}: {detail}") from exc
        except urllib.error.URLError as exc:
            raise LabError(0, f"{method} {self.url}{path}: {exc.reason}") from exc
        if raw:
            return payload
        return json.loads(payload) if payload else None

    # -- the loop --------------------------------------------------------------------------------
    def state(self) -> dict:
        return self.request("GET", "/api/state")

    def health(self) -> dict:
        return self.request("GET", "/api/health")

    @property
    def n_muscles(self) -> int:
        """The rig's muscle count (asked once): the length of every pressure vector."""
        if self._n_muscles is None:
            self._n_muscles = int(self.health()["n_muscles"])
        return self._n_muscles

    def controller(self) -> dict:
        """The server's current controller settings (what a trial naming none runs with)."""
        return self.request("GET", "/api/controller")

    def controllers(self) -> list[dict]:
        """Every controller a trial can name (GET /api/controllers): ``name``, ``version``,
        ``description``, ``source`` (``built-in`` or ``entry point``, with its ``package``)
        and ``params``: one ``{"name", "type", "default", "minimum", "maximum", ...}`` per
        parameter. Choose one with ``controller={"name": ..., "params": {...}}``."""
        return self.request("GET", "/api/controllers")

    def controller_defaults(self) -> dict:
        """The rig's default controller settings (its rig file's, the paper's on the sim
        rig), as a trial's ``controller`` takes them: every field PUT /api/controller sets
        (``rate_hz`` is the rig's and not settable, so it is left out)."""
        body = self.request("GET", "/api/controller/defaults")
        return {k: v for k, v in body.items() if k != "rate_hz"}

    def set_pressure(self, *pressure_kpa: float) -> dict:
        """Open-loop setpoints, one per muscle in channel order: ``set_pressure(10, 0)`` on
        the two-muscle arm, ``set_pressure(0, 15, 15, 0)`` on a four-muscle one (a single
        sequence works too)."""
        if len(pressure_kpa) == 1 and isinstance(pressure_kpa[0], Iterable):
            pressure_kpa = tuple(pressure_kpa[0])
        return self.request("POST", "/api/pressure",
                            {"pressure_kpa": [float(v) for v in pressure_kpa]})

    def rest(self, rest_s: float = 2.0) -> None:
        """Back to zero pressure and let the arm hang. Raises RigStopped when the rig is in
        ``estop`` or ``fault``: resting never clears a stop (it used to resume, so a script
        re-armed a rig its operator had stopped)."""
        self.check_not_stopped()
        self.set_pressure([0.0] * self.n_muscles)
        time.sleep(rest_s)

    def check_not_stopped(self) -> None:
        """RigStopped when the rig is in ``estop`` or ``fault``; nothing otherwise."""
        snap = self.state()
        if snap["state"] in ("fault", "estop"):
            raise RigStopped(snap["state"], (snap.get("fault") or {}).get("reason"))

    def resume(self, clear: str) -> dict:
        """Clear an ``estop`` or a ``fault`` and re-arm the board: a deliberate act, so it
        names what it clears. The server refuses (409, nothing cleared) when the rig is in
        another state: a script that saw a fault does not clear an e-stop pressed since."""
        if clear not in ("estop", "fault"):
            raise ValueError(f"clear: 'estop' or 'fault', not {clear!r}")
        return self.request("POST", "/api/resume", {"clear": clear})

    # -- trials ----------------------------------------------------------------------------------
    def start_trial(self, name: str, *, target: dict | None = None,
                    from_pressure_kpa: Iterable[float] | None = None,
                    controller: dict | None = None, timeout_s: float | None = None,
                    tags: Iterable[str] | None = None, note: str | None = None) -> int:
        """Start a trial; returns its id. ``from_pressure_kpa`` is a shortcut for the target
        ``{"from_pressure_kpa": [...]}``. ``controller``: as ``run_trial``'s (a named one:
        ``{"name": "tip-p", "params": {...}}``)."""
        body: dict[str, Any] = {"name": name}
        if from_pressure_kpa is not None:
            if target is not None:
                raise ValueError("give target or from_pressure_kpa, not both")
            target = {"from_pressure_kpa": [float(v) for v in from_pressure_kpa]}
        for key, value in (("target", target), ("controller", controller),
                           ("timeout_s", timeout_s), ("note", note)):
            if value is not None:
                body[key] = value
        if tags is not None:
            body["tags"] = list(tags)
        return int(self.request("POST", "/api/trials", body)["id"])

    def wait(self, trial_id: int, poll_s: float = 0.2, timeout_s: float | None = None) -> dict:
        """Poll until the trial is no longer running; returns its record."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while (trial := self.trial(trial_id))["status"] == "running":
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"trial {trial_id} still running after {timeout_s:g} s")
            time.sleep(poll_s)
        return trial

    def run_trial(self, name: str, *, controller: dict | None = None, **kwargs: Any) -> dict:
        """``start_trial`` then ``wait``; returns the finished trial's record.

        ``controller``: this trial's controller settings (any fields of PUT /api/controller;
        those left out are the server's current ones). A script that means particular
        settings sends them, e.g. ``controller=lab.controller_defaults()`` for the rig's
        own: otherwise it runs with whatever the dashboard was last set to. The record's
        ``controller`` says what the trial ran with.

        A named controller (``controllers()`` lists them) is ``"name"`` and its ``"params"``
        beside those settings, which still set its stopping error, hold and pressure cap:
        ``controller={"name": "tip-p", "params": {"gain_pa_per_rad": 3e4}, "stop_error":
        0.05}``. Left out, the trial runs the paper's QP. An unknown name is a LabError 404,
        parameters it refuses a 409, both naming the field; the record's ``controller`` then
        has its ``name``, ``version`` and ``params``."""
        return self.wait(self.start_trial(name, controller=controller, **kwargs))

    def track(self, name: str, *, between: Iterable[Any] | None = None,
              frequency_hz: float | None = None, sequence: Iterable[Any] | None = None,
              hold_s: float | None = None, transition_s: float | None = None,
              and_back: bool = False, duration_s: float | None = None,
              lead_s: float | None = None,
              controller: dict | None = None, tags: Iterable[str] | None = None,
              note: str | None = None, wait: bool = True) -> dict | int:
        """A tracking trial: the arm follows a moving target until ``duration_s`` (it ends
        ``completed``; its record's ``tracking`` has the RMS error after the first cycle,
        the worst error and the lag). Either ``between`` two shapes at ``frequency_hz``
        (back and forth, for ``duration_s``), or a ``sequence`` of shapes (each once), each
        held ``hold_s`` and moved to the next over ``transition_s``, with ``and_back`` back
        through them to the first (``duration_s`` unset: one pass). A shape is a pressure
        vector (kPa, one per muscle), a saved target's name, or a target form
        (``{"theta_markers_rad": [...]}``). Returns the finished record (with ``wait``) or
        the trial's id."""
        body: dict[str, Any] = {"name": name, "target": {"trajectory": trajectory(
            between=between, frequency_hz=frequency_hz, sequence=sequence, hold_s=hold_s,
            transition_s=transition_s, and_back=and_back, duration_s=duration_s,
            lead_s=lead_s)}}
        for key, value in (("controller", controller), ("note", note)):
            if value is not None:
                body[key] = value
        if tags is not None:
            body["tags"] = list(tags)
        trial_id = int(self.request("POST", "/api/trials", body)["id"])
        return self.wait(trial_id) if wait else trial_id

    def stop_trial(self, trial_id: int) -> dict:
        return self.request("POST", f"/api/trials/{trial_id}/stop")

    def trial(self, trial_id: int) -> dict:
        return self.request("GET", f"/api/trials/{trial_id}")

    def trials(self, *, status: str | None = None, q: str | None = None,
               name: str | None = None, tag: str | None = None, since: str | None = None,
               rig: str | None = None, limit: int = 100, offset: int = 0) -> list[dict]:
        """Trials, newest first, filtered by the server (``q``: substring of name, tags or
        note; ``tag``: carrying exactly this tag; ``rig``: one rig's trials of a shared
        database)."""
        return self.request("GET", "/api/trials", params={
            "status": status, "q": q, "name": name, "tag": tag, "since": since, "rig": rig,
            "limit": limit, "offset": offset})

    def update_trial(self, trial_id: int, *, name: str | None = None,
                     tags: Iterable[str] | None = None, note: str | None = None) -> dict:
        body = {k: v for k, v in (("name", name), ("note", note)) if v is not None}
        if tags is not None:
            body["tags"] = list(tags)
        return self.request("PATCH", f"/api/trials/{trial_id}", body)

    def groups(self, by: str = "target", **filters: Any) -> list[dict]:
        return self.request("GET", "/api/trials/groups", params={"by": by, **filters})

    def diff(self, a: int, b: int) -> dict:
        return self.request("GET", "/api/trials/diff", params={"a": a, "b": b})

    def rig_config(self, rig_config_id: int | None) -> dict | None:
        """The stored rig parameters a trial ran with (None when the server has no such
        endpoint or record); fetched once per id."""
        if rig_config_id is None:
            return None
        if rig_config_id not in self._rig_configs:
            try:
                row = self.request("GET", f"/api/rig-configs/{rig_config_id}")
                self._rig_configs[rig_config_id] = row.get("params")
            except LabError as exc:
                if exc.status != 404:
                    raise
                self._rig_configs[rig_config_id] = None
        return self._rig_configs[rig_config_id]

    def samples(self, trial_ids: int | Iterable[int], *, rig_params: bool = True):
        """A pandas DataFrame of the samples of one or many trials: one row per loop period,
        ``command<i>_kpa`` and ``measured<i>_kpa`` per muscle (i = 1..N, channel order; the
        CSV export's columns), ``theta<i>_rad`` and ``target_theta<i>_rad`` per marker (the
        target that period: a tracking trial's moves),
        ``gain<k>`` per grid node (the QP's gain; absent before migration 0003), for a 3D
        trial (issue 38) per marker i its frame's rotation vector ``rx_i, ry_i, rz_i`` (rad,
        core/rod3d.py's world frame; ``frames_3d`` or ``core.rod3d.so3_exp`` turn them back
        into frames), its centre ``x_i, y_i, z_i`` (m), ``confidence_i`` and the target's
        ``target_rx_i, target_ry_i, target_rz_i`` (the CSV export's columns; a planar trial
        has none, and its ``theta<i>_rad`` are then the bend angles), and
        each trial's record as
        columns (``trial_id``, ``name``, ``status``, ``tags`` as one comma-joined string,
        ``target.*``, ``controller.*``, ``rig_name``, ``rig_config_id``, and with ``rig_params``
        the rig's parameters as ``rig.<section>.<name>``)."""
        try:
            import pandas as pd
        except ImportError:
            raise ImportError("LabClient.samples needs pandas: .venv/bin/pip install -e "
                              "'.[data]' (the server alone does not install it)") from None

        ids = [int(trial_ids)] if isinstance(trial_ids, int) else [int(t) for t in trial_ids]
        frames = []
        for tid in ids:
            trial = self.trial(tid)
            rows = self.request("GET", f"/api/trials/{tid}/samples")["samples"]
            target = (trial.get("target") or {}).get("theta_markers_rad") or []
            # A 3D trial (issue 38): its samples carry their markers' frames and centres.
            target_rot = (trial.get("target") or {}).get("rotvec_markers_rad") or None
            three_d = target_rot is not None or any(
                s.get("rotvec_markers_rad") or s.get("points_markers_m") for s in rows)
            meta: dict[str, Any] = {"trial_id": tid}
            meta.update({k: trial.get(k) for k in _TRIAL_COLUMNS})
            meta["tags"] = ",".join(trial.get("tags") or [])
            flatten("target", {k: v for k, v in (trial.get("target") or {}).items()
                               if k not in ("theta_markers_rad", "rotvec_markers_rad",
                                            "rotvec_grid_rad")}, meta)
            flatten("controller", trial.get("controller") or {}, meta)
            if trial.get("tracking"):  # a tracking trial's summary (RMS, worst, lag)
                flatten("tracking", trial["tracking"], meta)
            if rig_params:
                rig = self.rig_config(trial.get("rig_config_id"))
                if rig:
                    flatten("rig", rig, meta)
            records = []
            for s in rows:
                r = {"k": s["k"], "t_s": s["t_s"], "error_norm": s["error_norm"]}
                for name in ("command", "measured"):
                    for i, v in enumerate(s[f"{name}_kpa"] or []):
                        r[f"{name}{i + 1}_kpa"] = v
                r["residual"], r["markers_found"] = s["residual"], s["markers_found"]
                for i, v in enumerate(s["theta_markers_rad"] or [None] * len(target)):
                    r[f"theta{i + 1}_rad"] = v
                # A tracking trial's target moves: each sample carries its own.
                for i, v in enumerate(s.get("target_theta_markers_rad") or target):
                    r[f"target_theta{i + 1}_rad"] = v
                for i, v in enumerate(s.get("gain") or []):
                    r[f"gain{i + 1}"] = v
                if three_d:
                    r.update(_columns_3d(s, target_rot))
                records.append(r)
            df = pd.DataFrame.from_records(records)
            for k, v in meta.items():
                df[k] = [v] * len(df) if isinstance(v, list) else v
            frames.append(df)
        if not frames:
            return pd.DataFrame()
        return pd.concat(frames, ignore_index=True)

    def compare(self, trial_ids: Iterable[int], *, align: str = "start",
                shifts: dict[int, float] | None = None, rig: str | None = None):
        """2-6 trials on one time axis (GET /api/compare), as one pandas DataFrame: one row
        per trial and loop period, ``trial`` (its id) and ``t_aligned_s`` (the comparison's
        clock: the trial's own ``t_s`` less its ``shift_s``) first, then the samples'
        columns (``error_norm``, ``command<i>_kpa``, ``measured<i>_kpa``, ``theta<i>_rad``,
        ``target_theta<i>_rad``) and ``name``, ``status``, ``rig_name``, ``shift_s``.
        ``align``: start, target_change, convergence, event:<name> or auto (the shift that
        best aligns the marker angles with the first trial's); ``shifts``: trial id -> s,
        replacing the computed ones. ``df.attrs``: ``alignment`` (each trial's shift and how
        it was found), ``differing`` (the settings that differ: part -> rows of
        ``{"key", "values", "same"}``, values in the ids' order), ``events``, ``warnings``."""
        try:
            import pandas as pd
        except ImportError:
            raise ImportError("LabClient.compare needs pandas: .venv/bin/pip install -e "
                              "'.[data]' (the server alone does not install it)") from None

        params: dict[str, Any] = {"ids": ",".join(str(int(t)) for t in trial_ids),
                                  "align": align, "rig": rig}
        if shifts:
            params["shifts"] = ",".join(f"{int(k)}:{float(v):.6f}" for k, v in shifts.items())
        body = self.request("GET", "/api/compare", params=params)
        frames = []
        for t in body["trials"]:
            cols: dict[str, Any] = {"trial": t["id"], "t_aligned_s": t["t_aligned_s"],
                                    "t_s": t["t_s"], "error_norm": t["error_norm"]}
            for name in ("command_kpa", "measured_kpa"):
                stem = name[:-4]
                for i in range(len(t[name][0]) if t[name] else 0):
                    cols[f"{stem}{i + 1}_kpa"] = [row[i] for row in t[name]]
            for name, stem in (("theta_rad", "theta"), ("target_theta_rad", "target_theta")):
                for i in range(len(t[name][0]) if t[name] else 0):
                    cols[f"{stem}{i + 1}_rad"] = [row[i] for row in t[name]]
            df = pd.DataFrame(cols)
            for k in ("name", "status", "rig_name", "shift_s"):
                df[k] = t[k]
            frames.append(df)
        out = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
        out.attrs["alignment"] = body["align"]
        out.attrs["differing"] = {part: [r for r in rows if not r["same"]]
                                  for part, rows in body["settings"].items()}
        out.attrs["events"] = {t["id"]: t["events"] for t in body["trials"]}
        out.attrs["warnings"] = body["warnings"]
        return out

    def compare_mcap(self, trial_ids: Iterable[int], *, align: str = "start",
                     shifts: dict[int, float] | None = None) -> bytes:
        """The compared trials as one MCAP (GET /api/compare/export.mcap): each trial's
        channels under ``/trial_<id>``, on the comparison's clock."""
        params: dict[str, Any] = {"ids": ",".join(str(int(t)) for t in trial_ids),
                                  "align": align}
        if shifts:
            params["shifts"] = ",".join(f"{int(k)}:{float(v):.6f}" for k, v in shifts.items())
        return self.request("GET", "/api/compare/export.mcap", params=params, raw=True)

    def export_mcap(self, trial_id: int, dest: str | Path | None = None,
                    idle_timeout_s: float | None = None) -> bytes | Path:
        """The trial as MCAP (Foxglove): its bytes, or written to ``dest`` (a path) as they
        arrive, which is returned. The server streams it as it is written, so the timeout is
        how long the stream may go silent (``idle_timeout_s``, default the client's
        ``timeout_s``), never a bound on the whole download: a long trial on a loaded server
        takes as long as it takes while bytes keep coming (a 2-s trial once took 25.7 s at
        load 48 and hit the 30-s total this call used to have)."""
        path = f"/api/trials/{trial_id}/export.mcap"
        req = urllib.request.Request(self.url + path, method="GET", headers=(
            {"Authorization": f"Bearer {self.token}"} if self.token else {}))
        idle = self.timeout_s if idle_timeout_s is None else idle_timeout_s
        out = io.BytesIO() if dest is None else open(dest, "wb")  # noqa: SIM115 - closed below
        got = 0
        try:
            with urllib.request.urlopen(req, timeout=idle) as resp:
                while chunk := resp.read1(1 << 16):
                    out.write(chunk)
                    got += len(chunk)
        except urllib.error.HTTPError as exc:
            text = exc.read().decode(errors="replace")
            try:
                detail = json.loads(text).get("detail", text)
            except (json.JSONDecodeError, AttributeError):
                detail = text
            raise LabError(exc.code, f"GET {path}: {detail}") from exc
        except TimeoutError as exc:
            raise LabError(0, f"GET {path}: no bytes for {idle:g} s after {got} received "
                           "(a busy server; idle_timeout_s waits longer)") from exc
        except urllib.error.URLError as exc:
            raise LabError(0, f"GET {self.url}{path}: {exc.reason}") from exc
        finally:
            if dest is not None:
                out.close()
        return out.getvalue() if dest is None else Path(dest)

    # -- the experiment queue (server-side: it runs with no script connected) ----------------
    @property
    def queue(self) -> QueueClient:
        """The server's experiment queue (/api/queue): add trials, sweeps, waits and rests,
        reorder, run, pause. A queue paused by a fault or an e-stop waits for an operator;
        nothing here resumes it unless you call ``resume`` yourself."""
        return QueueClient(self)


def _columns_3d(s: dict, target_rot: list | None) -> dict[str, Any]:
    """A 3D sample's per-marker columns (the CSV export's names)."""
    out: dict[str, Any] = {}
    m = max(len(s.get("rotvec_markers_rad") or []), len(s.get("points_markers_m") or []),
            len(s.get("confidence") or []), len(target_rot or []))
    for key, stems in (("rotvec_markers_rad", ("rx", "ry", "rz")),
                       ("points_markers_m", ("x", "y", "z"))):
        values = s.get(key) or []
        for i in range(m):
            v = (values[i] if i < len(values) else None) or [None] * 3
            for stem, c in zip(stems, v, strict=True):
                out[f"{stem}_{i + 1}"] = c
    conf = s.get("confidence") or []
    for i in range(m):
        out[f"confidence_{i + 1}"] = conf[i] if i < len(conf) else None
    if target_rot:
        for i in range(m):
            v = (target_rot[i] if i < len(target_rot) else None) or [None] * 3
            for stem, c in zip(("rx", "ry", "rz"), v, strict=True):
                out[f"target_{stem}_{i + 1}"] = c
    return out


def frames_3d(row: Any, prefix: str = "") -> Any:
    """A 3D sample's marker frames (m, 3, 3) from a DataFrame row (or a dict) of
    ``LabClient.samples``: its ``rx_i, ry_i, rz_i`` (``prefix`` "target_": the target's)
    through Rodrigues' formula (core.rod3d.so3_exp's, numpy only); NaN for a marker without
    one."""
    import numpy as np

    m = 0
    while f"{prefix}rx_{m + 1}" in row:
        m += 1
    w = np.array([[row[f"{prefix}{c}_{i + 1}"] for c in ("rx", "ry", "rz")]
                  for i in range(m)], dtype=float).reshape(-1, 3)
    out = np.full((m, 3, 3), np.nan)
    for i, v in enumerate(w):
        if not np.all(np.isfinite(v)):
            continue
        th = float(np.linalg.norm(v))
        k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
        if th < 1e-4:
            a, b = 1.0 - th * th / 6.0, 0.5 - th * th / 24.0
        else:
            a, b = np.sin(th) / th, (1.0 - np.cos(th)) / (th * th)
        out[i] = np.eye(3) + a * k + b * (k @ k)
    return out


def shape(value: Any) -> dict:
    """One shape of a trajectory as the API's target form: a pressure vector (kPa), a saved
    target's name, or a form given as is (``{"theta_markers_rad": [...]}``)."""
    if isinstance(value, dict):
        return dict(value)
    if isinstance(value, str):
        return {"named": value}
    return {"from_pressure_kpa": [float(v) for v in value]}


def trajectory(*, between: Iterable[Any] | None = None, frequency_hz: float | None = None,
               sequence: Iterable[Any] | None = None, hold_s: float | None = None,
               transition_s: float | None = None, and_back: bool = False,
               duration_s: float | None = None, lead_s: float | None = None) -> dict:
    """The ``trajectory`` target form (POST /api/trials, queue items): ``between`` two shapes
    at ``frequency_hz`` for ``duration_s``, or a ``sequence`` of shapes (see LabClient.track)."""
    if (between is None) == (sequence is None):
        raise ValueError("give between (two shapes) or sequence (a list of shapes)")

    if between is not None:
        out: dict[str, Any] = {"kind": "periodic", "between": [shape(v) for v in between]}
        if frequency_hz is not None:
            out["frequency_hz"] = float(frequency_hz)
    else:
        out = {"kind": "sequence", "targets": [shape(v) for v in sequence or []]}
        for key, value in (("hold_s", hold_s), ("transition_s", transition_s)):
            if value is not None:
                out[key] = float(value)
        if and_back:
            out["and_back"] = True
    for key, value in (("duration_s", duration_s), ("lead_s", lead_s)):
        if value is not None:
            out[key] = float(value)
    return out


def trial_item(name: str, *, target: dict, controller: dict | None = None,
               timeout_s: float | None = None, tags: list[str] | None = None,
               note: str | None = None) -> dict:
    """A queue item for a closed-loop trial (the POST /api/trials body); ``controller`` as
    ``LabClient.run_trial``'s, a named one included (checked when the item is added: 404, 409)."""
    body: dict[str, Any] = {"name": name, "target": target}
    for k, v in (("controller", controller), ("timeout_s", timeout_s), ("tags", tags),
                 ("note", note)):
        if v is not None:
            body[k] = v
    return {"kind": "trial", "trial": body}


class QueueClient:
    def __init__(self, client: LabClient) -> None:
        self._c = client

    def state(self) -> dict:
        return self._c.request("GET", "/api/queue")

    def add(self, items: list[dict], *, position: int | None = None,
            campaign: str | None = None) -> dict:
        body: dict[str, Any] = {"items": items}
        if position is not None:
            body["position"] = position
        if campaign is not None:
            body["campaign"] = campaign
        return self._c.request("POST", "/api/queue/items", body)

    def move(self, item_id: int, position: int) -> dict:
        return self._c.request("POST", f"/api/queue/items/{item_id}/move",
                               {"position": position})

    def requeue(self, item_id: int) -> dict:
        return self._c.request("POST", f"/api/queue/items/{item_id}/requeue")

    def remove(self, item_id: int) -> None:
        self._c.request("DELETE", f"/api/queue/items/{item_id}")

    def clear(self, which: str = "queued") -> int:
        return self._c.request("DELETE", "/api/queue/items", params={"which": which})["removed"]

    def start(self) -> dict:
        return self._c.request("POST", "/api/queue/start")

    def resume(self, *, requeue_interrupted: bool = False) -> dict:
        """An operator's word that a paused queue may run again (refused, 409, while the rig
        is in fault or e-stop: that is cleared on the rig first); ``requeue_interrupted``
        queues the items a restart interrupted again first."""
        return self._c.request("POST", "/api/queue/resume",
                               {"requeue_interrupted": requeue_interrupted})

    def pause(self, *, now: bool = False) -> dict:
        return self._c.request("POST", "/api/queue/pause", {"now": now})

    def stop(self) -> dict:
        return self._c.request("POST", "/api/queue/stop")

    def set_loop(self, on: bool) -> dict:
        return self._c.request("PUT", "/api/queue/loop", {"loop": on})

    def wait(self, *, poll_s: float = 0.5, timeout_s: float | None = None) -> dict:
        """Until the queue is idle (all done) or paused (by anyone, a fault included);
        returns its state then."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            q = self.state()
            if q["state"] in ("idle", "paused"):
                return q
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"the queue is still {q['state']} after {timeout_s} s")
            time.sleep(poll_s)
