"""The server's parts wired together: database, rig, loop runner, recorder, telemetry, viser.

One ``Lab`` per process, built from the ``Settings`` and started in the FastAPI lifespan. The
routes reach it through ``app.server.api.deps``; they read from it and send commands to its runner.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import json
import logging
import math
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from sqlmodel import Session, select

from app.server.api.errors import Conflict, NotFound, Unprocessable
from app.server.api.schemas import ControllerSpec, TargetSpec, free_parameters
from app.server.records.db import (
    RecordsUnwritable,
    mark_interrupted,
    open_database,
    store_rig_config,
)
from app.server.records.recorder import Recorder
from app.server.resources import make_private_dir
from app.server.services.calibration_job import CalibrationService
from app.server.settings import Settings
from app.server.supervision.instance import (
    InstanceLock,
    StartupError,
    check_database_file,
    database_error_line,
)
from app.server.telemetry import TelemetryHub
from core.controller import QPController
from core.loop import Target, target_from_markers, target_from_pressures
from core.muscle_ring import load_rig3d
from core.params import ControllerParams, RigError, RigParams, rig_to_dict
from core.pressure import PressureError, PressureLimits
from core.rig import Rig
from core.rod3d import MuscleLayout3D, Statics3D
from core.statics import StaticShape, StaticsSolver
from core.target3d import sections_of

if TYPE_CHECKING:
    from app.server.supervision.loop_client import LoopClient

__all__ = ["Lab", "unprocessable", "target_statics"]

log = logging.getLogger("softarm.lab")


def unprocessable(field: str, message: str) -> Unprocessable:
    """The 422 for rig-dependent rules (same shape as validation errors)."""
    return Unprocessable(field, message)


def target_statics(rig: RigParams) -> StaticsSolver:
    """The statics behind targets from pressures and the shape preview: the shape the arm
    settles at, as the paper recorded its targets and core.experiments.plant_target computes
    them, i.e. the muscle law without the controller's slack past eps_max. On the two-muscle
    arm the two laws give the same shapes; where two sections bend opposite ways (an S on
    rigs/sim_2section.toml) the slack law lets gravity fold the joint between them, 0.41 rad
    away at 0/15/15/0 kPa, a shape the arm does not take and the loop could not reach."""
    return StaticsSolver(rig, slack_muscles=False)


class Lab:
    def __init__(self, settings: Settings, rig_params: RigParams | None = None) -> None:
        self.settings = settings
        # A rig whose muscles leave the plane is a 3D rig (issue 38): the loop controls it with
        # the paper's 3D forms from two cameras; the directions its muscles leave out of reach
        # are said as it loads (core.muscle_ring.load_rig3d).
        self.rig_params = rig_params or load_rig3d(settings.rig)
        # Fixed at start (a calibration swaps rig_params, not which rig this is): the name
        # every trial record carries, and the scope of the restart's interrupted marking.
        self.rig_name = settings.rig_name or self.rig_params.name
        self.hub = TelemetryHub(settings.client_queue)
        self.statics = target_statics(self.rig_params)
        self.three_d = not self.rig_params.planar
        # The 3D targets' statics (core/target3d.py): the arm's law, as target_statics.
        self.statics3d = (Statics3D(self.rig_params, MuscleLayout3D.from_rig(self.rig_params),
                                    slack_muscles=False) if self.three_d else None)
        self._statics_lock = threading.Lock()
        self.trial_lock = threading.Lock()
        # The e-stop's own threads (Lab.estop): never the event loop's, never a request's.
        self._estop_pool = concurrent.futures.ThreadPoolExecutor(
            max_workers=4, thread_name_prefix="softarm-estop")
        # Partial controller changes are read-merge-write: one at a time (service).
        self.controller_lock = threading.Lock()
        self._twin_lock = threading.Lock()
        self.controller_config: ControllerParams = self.rig_params.controller
        self.hold_s = settings.hold_s
        self.engine = None
        self._rig: Rig | None = None  # without devices: the loop owns them (``rig``)
        self.runner: LoopClient | None = None
        self.recorder: Recorder | None = None
        self.viz: Any = None
        self.frames: Any = None  # app.server.records.frames.FrameStore, when frames are recorded
        self.twin: Any = None  # app.server.supervision.twin_supervisor.TwinSupervisor on a sim rig
                               # with a twin
        self.rig_config_id: int | None = None
        self.interrupted_at_start = 0
        self.replay_dir = settings.data_dir / "replays"
        self.target_record: dict[str, Any] | None = None
        self.calibrations = CalibrationService(self)
        # Per-lab state of the web layer (e.g. the camera's encoder and stream slots).
        self.extras: dict[str, Any] = {}
        from app.server.records.playback import PlaybackCache

        self.playback = PlaybackCache(self)
        self.instance_lock: InstanceLock | None = None  # app/server/supervision/instance.py; taken
                                                        # in start()

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self, loop: asyncio.AbstractEventLoop | None) -> None:
        s = self.settings
        if s.gil_switch_interval_s > 0:
            sys.setswitchinterval(s.gil_switch_interval_s)
        if s.state_source == "vision":
            import cv2

            cv2.setNumThreads(s.opencv_threads if s.opencv_threads > 0 else -1)
        # One server per database: the lock comes before any record is read or written (a
        # second server must not mark the first one's running trial interrupted).
        if self.instance_lock is None:
            self.instance_lock = InstanceLock.acquire(s, self.rig_name)
        try:
            check_database_file(s)
            self.engine = open_database(s.database_url)
        except StartupError:
            self._release_lock()
            raise
        except Exception as exc:  # noqa: BLE001 - SQLAlchemy/Alembic: say it in one line
            self._release_lock()
            raise StartupError(database_error_line(s, exc)) from exc
        try:
            self.interrupted_at_start = mark_interrupted(self.engine, self.rig_name)
        except RecordsUnwritable as exc:  # a full disk: one line, as the CLI's preflight
            self._release_lock()
            raise StartupError(str(exc)) from exc
        self.rig_config_id = self._store_rig_config()
        self.hub.attach(loop)
        self.recorder = Recorder(self.engine, s.flush_s)
        self.recorder.start()
        self._start_loop()

    @property
    def loop_in_process_of_its_own(self) -> bool:
        """``loop_process`` on the twin and the hardware rig. The in-process sim (``twin``
        off) steps its plant in lock-step inside the loop, so its loop is a thread of this
        process; either way it is reached through the one protocol (app/loop/protocol.py)."""
        s = self.settings
        return s.loop_process and (self.rig_params.kind != "sim" or s.twin)

    @property
    def rig(self) -> Rig | None:
        """The rig as this process sees it: where the loop runs in this process, its own rig
        (tests read its devices; only the loop commands them); otherwise one without devices
        (its grid), the devices being the loop process's alone."""
        local = getattr(self.runner, "local", None)
        return local.rig if local is not None else self._rig

    def _start_loop(self) -> None:
        """The loop and the rig's drivers, in a process of their own or a thread of this one
        (app/server/supervision/links.py), reached through one client
        (app/server/supervision/loop_client.py). This process keeps the twin's supervision."""
        from app.loop.child import Boot
        from app.server.supervision.loop_client import LoopClient, LoopProcessError
        from app.server.supervision.twin_supervisor import TwinSupervisor
        from core.kinematics import make_grid

        s = self.settings
        endpoints = self._start_twin()
        self._rig = Rig(self.rig_params, make_grid(self.rig_params), None, None)
        estimator = None
        if s.state_source == "vision":
            from core.vision.estimators import estimator_for

            estimator = estimator_for(self.rig_params)
        boot = Boot(rig_params=self.rig_params, controller_config=self.controller_config,
                    seed=s.seed, endpoints=endpoints,
                    twin_pid=self.twin.pid if isinstance(self.twin, TwinSupervisor) else None,
                    state_source=s.state_source, truth_noise_rad=s.truth_noise_rad,
                    sim_speed=s.sim_speed, camera_silence_s=s.camera_silence_s,
                    estimate_grace_periods=s.estimate_grace_periods,
                    rt_priority=s.rt_priority, loop_nice=s.loop_nice, gc_freeze=s.gc_freeze,
                    opencv_threads=s.opencv_threads,
                    gil_switch_interval_s=s.gil_switch_interval_s,
                    log_level=logging.getLogger().getEffectiveLevel())
        self.runner = LoopClient(
            boot, self.hub, controller=QPController(self.rig_params, self.controller_config),
            recorder=self.recorder, estimator=estimator,
            in_process=not self.loop_in_process_of_its_own, stall_s=s.loop_stall_s,
            lock_step=self.rig_params.kind == "sim" and not s.twin,
            estop_confirm_s=s.estop_confirm_s)
        self._attach_listeners()
        if self.twin is not None and boot.twin_pid is None:
            # A twin this server did not start (twin_endpoints): its side channel's age,
            # judged here and reported to the loop.
            self.runner.health_checks.append(self.twin.fault)
        self._start_viewers()
        try:
            self.runner.start()
        except LoopProcessError as exc:
            raise StartupError(str(exc)) from exc

    def _attach_listeners(self) -> None:
        s = self.settings
        self.calibrations.attach(self.runner)
        # A database that cannot be written is a fault of the rig like a silent camera: the
        # trial cannot be recorded, so it must not go on (app/server/records/recorder.py).
        self.recorder.on_failure = self.runner.report_fault
        if s.frames_every > 0 and s.state_source == "vision":
            from app.server.records.frames import FrameStore

            self.frames = FrameStore(s.data_dir, every=s.frames_every,
                                     max_bytes=int(s.frames_max_mb * (1 << 20)))
            self.frames.attach(self.runner, self.recorder)
            self.frames.start()

    def _start_viewers(self) -> None:
        s = self.settings
        if s.viser:
            from app.server.viz import SceneView

            make_private_dir(self.replay_dir)
            # Loopback unless told (a container: settings.viser_host): viser has no
            # authentication (the dashboard links to it).
            self.viz = SceneView(self, host=s.viser_host, port=s.viser_port,
                                 rate_hz=s.viser_rate_hz, record=s.viser_replays)
            self.viz.start()
        if s.gc_freeze:
            # Before the loop starts: the freeze's own full collection took 135 ms, 4 missed
            # periods when the loop was already running.
            from core.host import freeze_startup_heap

            log.info("garbage collector: %d startup objects frozen", freeze_startup_heap())

    def estop(self, reason: str = "e-stop") -> concurrent.futures.Future:
        """Vent the board now; the future holds what was done (supervision's EStopOutcome:
        vented or not, by the loop or by this process, in words). On threads of its own, so
        that neither the event loop nor the request workers wait on it."""
        from app.server.supervision.loop_client import EStopOutcome

        runner = self.runner

        def act() -> EStopOutcome:
            if runner is None:
                return EStopOutcome(False, "web", "the control loop is not running")
            return runner.estop(reason)
        return self._estop_pool.submit(act)

    def stop(self) -> None:
        if self.runner is not None:
            self.runner.stop()
        if self.viz is not None:
            self.viz.stop()
        if self.frames is not None:
            self.frames.stop()
        if self.recorder is not None:
            self.recorder.stop()
        if self.twin is not None:
            self.twin.stop()
        if self.engine is not None:
            self.engine.dispose()
        self._release_lock()

    def _release_lock(self) -> None:
        if self.instance_lock is not None:
            self.instance_lock.release()
            self.instance_lock = None

    def _start_twin(self) -> Any:
        """On a sim rig with ``settings.twin``: the twin (started here, or the one given by
        ``twin_endpoints``) and its endpoints; None otherwise."""
        if self.rig_params.kind != "sim" or not self.settings.twin:
            return None
        from app.server.supervision.twin_supervisor import ExternalTwin, TwinSupervisor

        if self.settings.twin_endpoints:
            self.twin = ExternalTwin(self.settings.twin_endpoints)
        else:
            self.twin = TwinSupervisor(self.rig_params, self.settings.seed,
                                       rt_priority=max(0, self.settings.rt_priority - 1))
        return self.twin.start()

    def twin_dead(self) -> str | None:
        """Why the digital twin is not running (None while it runs, and without a twin)."""
        twin = self.twin
        return twin.fault() if twin is not None else None

    def problems(self) -> list[str]:
        """What keeps the lab from working though its loop runs (/api/health's
        ``problems``): a dead twin, a database that cannot be written."""
        out = []
        loop_dead = getattr(self.runner, "dead", None)  # the loop process died
        if loop_dead is not None:
            out.append(loop_dead)
        twin = self.twin_dead()
        if twin is not None:
            out.append(twin)
        failure = self.recorder.failure if self.recorder is not None else None
        if failure is not None:
            out.append(failure)
        return out

    def restart_twin(self) -> None:
        """Start a twin that died again, and swap the rig's devices (camera, board, true
        shape) for ones on the new twin, on the loop thread between two periods; the old ones
        are closed. The loop stays in fault: the operator's resume re-arms the new board.
        Only a twin this server started can be restarted (not one given by twin_endpoints)."""
        from app.server.supervision.twin_supervisor import TwinSupervisor

        twin, runner = self.twin, self.runner
        if not isinstance(twin, TwinSupervisor) or runner is None:
            raise RuntimeError("this server did not start the twin (twin_endpoints): start "
                               "it again where it runs")
        with self._twin_lock:
            if twin.fault() is None:
                return  # restarted meanwhile by a concurrent resume
            log.warning("restarting the digital twin (%s)", twin.fault())
            twin.stop()
            endpoints = twin.start()
            # The loop opens the new twin's devices (the single owner).
            try:
                runner.swap_twin(endpoints, twin.pid)
            except Exception as exc:
                twin.stop()
                twin.mark_dead(f"digital twin restarted but not reachable: {exc}")
                raise

    def apply_rig(self, rig_params: RigParams) -> None:
        """Swap the model the controller, the statics and the estimator use (a calibration);
        the physical rig (board, sim plant, camera) stays. Raises RunnerError (409) while a
        trial runs; nothing is swapped then."""
        runner = self.runner
        assert runner is not None
        # The loop thread's or the loop process's (which also updates its web-side copy).
        runner.apply_model(QPController(rig_params, self.controller_config), rig_params)
        with self._statics_lock:
            self.rig_params = rig_params
            self.statics = target_statics(rig_params)
        self.rig_config_id = self._store_rig_config()

    def _store_rig_config(self) -> int | None:
        params = rig_to_dict(self.rig_params)
        text = json.dumps(params, sort_keys=True, default=str)
        return store_rig_config(self.engine, self.rig_params.name, self.rig_params.kind, text)

    # -- rig-dependent validation and resolution ---------------------------------------------
    @property
    def n_markers(self) -> int:
        return len(self.rig_params.grid.marker_s_m)

    @property
    def n_muscles(self) -> int:
        """N: the length of every pressure vector this rig takes (channel i drives
        muscles[i])."""
        return self.rig_params.n_muscles

    @property
    def channel_max_pressures_kpa(self) -> tuple[float, ...]:
        """Each channel's highest pressure a request may name: its muscle's and the
        regulator's limit, whichever is lower (muscle = channel order)."""
        return tuple(p * 1e-3 for p in self.rig_params.max_pressures_pa)

    @property
    def max_pressure_kpa(self) -> float:
        """The highest pressure any channel accepts everywhere: the lowest channel's limit
        (the schema's one maximum for every entry; /api/health's ``muscles`` give each)."""
        return min(self.channel_max_pressures_kpa)

    def muscles_public(self) -> list[dict[str, Any]]:
        """The rig's muscles in channel order, as /api/health shows them."""
        tops = self.channel_max_pressures_kpa
        return [{"name": m.name, "side": m.side, "span_start_m": m.span_start_m,
                 "span_end_m": m.span_end_m, "offset_m": m.offset_m,
                 "max_pressure_kpa": round(top, 6),
                 # Its angle around the backbone (issue 38; +-90 on a planar rig).
                 "angle_deg": round(math.degrees(m.phi_rad), 6)}
                for m, top in zip(self.rig_params.muscles, tops, strict=True)]

    @property
    def period_s(self) -> float:
        """One loop period: the shortest timeout a request may name."""
        return 1.0 / float(self.rig_params.controller.rate_hz)

    def schema_limits(self) -> dict[str, Any]:
        """The rig's values for the ``x-rig-*`` markers of app/server/api/schemas.py (and the shape
        query's: ``two_muscles`` documents p1_kpa/p2_kpa, ``n_muscles_query`` pressure_kpa)."""
        # A tracking trial's rates any two in-range shapes can ask of the regulators' slew:
        # pi f |dP| and pi |dP| / 2T at the largest |dP| (core.trajectory check_trajectory),
        # rounded inward so the schema's figure always passes that check.
        slew = float(self.rig_params.regulator.slew_rate_pa_s)
        dp = max(self.rig_params.max_pressures_pa)
        tracking = {"tracking_max_frequency_hz": math.floor(slew / (math.pi * dp) * 1e6) / 1e6,
                    "tracking_min_transition_s": math.ceil(math.pi * dp / (2 * slew) * 1e6) / 1e6}
        return {**tracking, "max_pressure_kpa": self.max_pressure_kpa, "period_s": self.period_s,
                "n_markers": self.n_markers, "n_muscles": self.n_muscles,
                "n_sections": len(sections_of(self.rig_params)),
                "free_parameters": free_parameters(self.n_muscles),
                "two_muscles": self.n_muscles == 2, "n_muscles_query": self.n_muscles != 2}

    def check_pressures_kpa(self, field: str, values: list[float]) -> tuple[float, ...]:
        """A pressure vector from a request, kPa -> Pa: one entry per muscle (channel order),
        each within [0, its channel's maximum]. The one place the rig's length is checked
        (a 422 naming ``field``); entries are named by index."""
        try:
            return self.pressure_limits.check(values, scale=1e3)
        except PressureError as exc:
            if exc.index is None:
                n = self.n_muscles
                s = "s" if n != 1 else ""
                raise unprocessable(field, f"needs {n} value{s} (one per muscle: the rig has "
                                    f"{n} muscle{s}), got {len(values)}") from None
            raise unprocessable(f"{field}[{exc.index}]", f"{exc.value:g} kPa lies outside "
                                f"[0, {exc.top:g}] kPa") from None

    @property
    def pressure_limits(self) -> PressureLimits:
        """The rig's per-channel limits (core/pressure.py: the one check)."""
        return PressureLimits.of(self.rig_params.max_pressures_pa)

    @property
    def statics_lock(self) -> threading.Lock:
        """Held while the lab's statics solve (it keeps a warm start; a calibration swaps it)."""
        return self._statics_lock

    def shape(self, pressures_pa: tuple[float, ...]) -> StaticShape:
        with self._statics_lock:
            return self.statics.solve(pressures_pa)

    def resolve_target(self, spec: TargetSpec, field: str = "target"
                       ) -> tuple[Target, dict[str, Any]]:
        """A TargetSpec -> (Target, its JSON record). 422 for rig-dependent rules, 409 when
        a capture finds no valid estimate, 404 for an unknown name. A trajectory is not a
        static target (app/server/services/trajectories.py resolves it, for a trial)."""
        if getattr(spec, "trajectory", None) is not None:
            raise unprocessable(f"{field}.trajectory", "a moving target is followed by a "
                                "trial (POST /api/trials), not set as a static target")
        if self.three_d or spec.bends is not None:
            from app.server.services.targets3d import resolve_target3d

            return resolve_target3d(self, spec, field)
        # Marker targets go onto the model's grid (its clamp angle anchors theta(0)).
        grid = self.statics.model.grid
        if spec.from_pressure_kpa is not None:
            p = self.check_pressures_kpa(f"{field}.from_pressure_kpa", spec.from_pressure_kpa)
            with self._statics_lock:
                target = target_from_pressures(self.statics, p)
            record = {"source": "pressure", "pressure_kpa": list(spec.from_pressure_kpa)}
        elif spec.theta_markers_rad is not None:
            if len(spec.theta_markers_rad) != self.n_markers:
                raise unprocessable(f"{field}.theta_markers_rad",
                                    f"needs {self.n_markers} values, got "
                                    f"{len(spec.theta_markers_rad)}")
            target = target_from_markers(grid, spec.theta_markers_rad)
            record = {"source": "markers"}
        elif spec.capture:
            est = self.runner.latest_estimate if self.runner is not None else None
            if est is None or not est.valid or est.theta_markers_rad is None:
                raise Conflict(f"{field}.capture: no valid estimate to capture"
                               + (f" ({est.reason})" if est is not None else ""))
            target = target_from_markers(grid, est.theta_markers_rad, source="capture")
            record = {"source": "capture"}
        else:
            row = self.named_target_row(spec.named, field)
            theta = json.loads(row.theta_markers_json)
            if len(theta) != self.n_markers:
                raise unprocessable(f"{field}.named", "saved for a rig with another marker count")
            target = target_from_markers(grid, theta, source="named")
            record = {"source": "named", "name": row.name}
            if row.pressure_kpa_json:
                record["pressure_kpa"] = json.loads(row.pressure_kpa_json)
        record["theta_markers_rad"] = [round(float(v), 6) for v in target.theta_markers_rad]
        return target, record

    def named_target_row(self, name: str, field: str):
        """The saved target called ``name`` (app.server.records.db.NamedTarget); 404 naming
        ``field``.named when there is none."""
        from app.server.records.db import NamedTarget

        with Session(self.engine) as session:
            row = session.exec(select(NamedTarget).where(NamedTarget.name == name)).first()
        if row is None:
            raise NotFound(f"{field}.named: no target named {name!r}")
        return row

    def merged_controller(self, spec: ControllerSpec | None, field: str = "controller"
                          ) -> tuple[ControllerParams, float]:
        """The current configuration with ``spec``'s fields replaced; 422 on a broken rule."""
        config, hold = self.controller_config, self.hold_s
        if spec is None:
            return config, hold
        updates = spec.model_dump(exclude_none=True)
        # A named controller (issue 37) is the trial's choice, not the QP's configuration.
        updates.pop("name", None)
        updates.pop("params", None)
        if "hold_s" in updates:
            hold = float(updates.pop("hold_s"))
        if "p_max_kpa" in updates:
            p_max = float(updates.pop("p_max_kpa"))
            if p_max > self.max_pressure_kpa + 1e-9:
                raise unprocessable(f"{field}.p_max_kpa", f"{p_max:g} kPa exceeds the rig's "
                                    f"{self.max_pressure_kpa:g} kPa")
            updates["max_pressure_pa"] = p_max * 1e3
        try:
            config = dataclasses.replace(config, **updates)
        except RigError as exc:
            raise unprocessable(field, str(exc)) from exc
        return config, hold

    def controller_public(self, config: ControllerParams | None = None,
                          hold_s: float | None = None) -> dict[str, Any]:
        c = config or self.controller_config
        return {
            "mode": c.mode,
            "gain_lower_bound": c.gain_lower_bound,
            "k_theta": c.k_theta,
            "gain_upper_ratio": c.gain_upper_ratio,
            "regularization": c.regularization,
            "pressure_regularization": c.pressure_regularization,
            "p_max_kpa": c.max_pressure_pa * 1e-3,
            "stop_error": c.stop_error,
            "hold_s": self.hold_s if hold_s is None else hold_s,
            "rate_hz": c.rate_hz,
            "model_correction": c.model_correction,
        }

    def controller_defaults_public(self) -> dict[str, Any]:
        """The rig file's controller settings (with the server's default hold), whatever the
        dashboard or a script set since: what a script sends to run "the paper's" trials."""
        return self.controller_public(self.rig_params.controller, self.settings.hold_s)

    def frames_path(self, frames_dir: str | None) -> Path | None:
        """A trial's frames directory (Trial.frames_dir is relative to the data directory)."""
        return None if not frames_dir else self.settings.data_dir / frames_dir

    def replay_path(self, trial_id: int) -> Path:
        return self.replay_dir / f"trial_{trial_id}.viser"

    def points(self, theta_grid: np.ndarray) -> list[list[float]]:
        from core.kinematics import centreline

        return [[round(float(y), 5), round(float(z), 5)]
                for y, z in centreline(self.rig.grid, theta_grid)]
