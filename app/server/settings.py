"""The server's one configuration object (pydantic-settings, prefix ``SOFTARM_``).

Built once at start (``softarm serve`` fills it from its flags and the environment) and passed
down; nothing deeper reads the environment. Physical parameters live in the rig file instead.
"""

from __future__ import annotations

import ipaddress
import os
import secrets
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from app.server.resources import make_private_dir
from core.params import DEFAULT_RIG_PATH

__all__ = ["Settings", "is_loopback", "TOKEN_FILE", "stored_token"]

TOKEN_FILE = "token"


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and ``localhost``: the hosts on which reads need no token."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Settings(BaseSettings):
    """Everything the server needs besides the rig file."""

    model_config = SettingsConfigDict(env_prefix="SOFTARM_", extra="ignore")

    rig: Path = DEFAULT_RIG_PATH
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    # viser's own port; 0 picks a free one. ``viser = False`` runs without it (tests).
    viser: bool = True
    viser_port: int = Field(8080, ge=0, le=65535)
    # Where viser listens. Loopback by default: viser has no authentication (it is display
    # only). A container sets 0.0.0.0 so the port can be published, on the host's loopback
    # only (docker-compose.yml), which keeps the same reach as a server run on the host.
    viser_host: str = Field("127.0.0.1", min_length=1, max_length=255)
    viser_rate_hz: float = Field(15.0, ge=1.0, le=60.0)
    # Record each trial's 3D scene for its replay (GET /api/trials/{id}/replay); viser keeps
    # every message of the trial in the web process and serialises them at its end.
    viser_replays: bool = True
    # Default: a SQLite file under data/; replays sit next to it.
    db: Path = Path("data/softarm.db")
    # Any other database (``postgresql+psycopg://user:pw@host/db``): one database, many rigs.
    db_url: str | None = None
    # Where this rig's large blobs (replays, calibration files, frames) live; the records only
    # name them. Default: the SQLite file's folder.
    data_dir: Path | None = None
    # The name this rig's trials carry in the records (default: the rig file's ``name``); two
    # rigs sharing one database need different names.
    rig_name: str | None = Field(None, min_length=1, max_length=200)
    token: str | None = None
    # "vision": frames -> MarkerEstimator (the real pipeline, the default);
    # "truth": the sim plant's true shape plus noise (sim rig only; fast tests, no pixels).
    state_source: Literal["vision", "truth"] = "vision"
    truth_noise_rad: float = Field(0.005, ge=0.0, le=0.5)
    seed: int = 0
    # Sim rig only: run the digital twin as its own process (``softarm twin``), reached through
    # SerialBoard on a pty and the shared-memory camera exactly like hardware. False: the
    # in-process, lock-step sim (fast tests, fault injection on SimBoard / SimCamera).
    twin: bool = True
    # A twin that runs elsewhere (docker-compose.yml's ``twin`` service): its endpoints as
    # ``softarm twin`` prints them (JSON); the server then starts none and reaches that one.
    twin_endpoints: str | None = None
    # In-process sim only: sim seconds per wall second (the loop paces itself by wall clock).
    sim_speed: float = Field(1.0, gt=0.0, le=50.0)
    # Safety timings.
    camera_silence_s: float = Field(0.5, gt=0.0, le=10.0)
    # Consecutive invalid estimates held through (last command kept) before the fault.
    estimate_grace_periods: int = Field(2, ge=0, le=30)
    hold_s: float = Field(0.5, ge=0.0, le=60.0)
    default_timeout_s: float = Field(60.0, gt=0.0, le=3600.0)
    # Sample writer: at most this much of a trial's samples in memory.
    flush_s: float = Field(0.5, gt=0.0, le=1.0)
    # Python's GIL switch interval for the server process: shorter lets the loop thread win the
    # GIL back sooner from request threads (sys.setswitchinterval; 0 leaves Python's 5 ms).
    gil_switch_interval_s: float = Field(0.001, ge=0.0, le=0.1)
    # Once started, the objects made while starting (modules, app, rig: ~all of the heap) leave
    # the garbage collector's scans (gc.freeze, core/host.py): a full collection of them held
    # the GIL 160-335 ms, stopping the loop for 5-10 periods (bench/README.md, issue 22).
    gc_freeze: bool = True
    # The control loop and the rig's drivers in a process of their own, started and supervised
    # by the server (app/server/supervision/loop_client.py): no request thread, viser or garbage
    # collection of the web process can hold the loop's GIL (bench/README.md, issue 22).
    # The twin and the hardware rig; the in-process sim (twin false) runs the same loop as a
    # thread of this process, over an in-memory channel (app/server/supervision/links.py):
    # false does that on the twin and hardware too (tests that reach into the loop's devices).
    loop_process: bool = True
    # The web process judges the loop process by its periods (its heartbeat, stamped each
    # period in shared memory): none for this long (stopped, starved, deadlocked) is a fault
    # the web process acts on itself: it stops the loop process, vents the board through its
    # own handle and aborts the running trial (app/server/supervision/loop_client.py).
    loop_stall_s: float = Field(0.2, ge=0.05, le=10.0)
    # How long an e-stop waits for the loop process to confirm its vent before the web
    # process stops it and vents the board itself: the e-stop is answered with what was done.
    estop_confirm_s: float = Field(0.1, ge=0.02, le=2.0)
    # OpenCV's worker threads in the server process (cv2.setNumThreads; 0: OpenCV's own
    # choice, one per core). One: the estimate's calls run on the loop thread alone, instead
    # of splitting a millisecond's work with a worker that the twin or a request may have
    # preempted on a 2-core machine, where the split step waits for its slower half.
    opencv_threads: int = Field(1, ge=0, le=64)
    # The control-loop thread's nice value (Linux; 0 leaves it). Below 0 the loop wins the CPU
    # from the dashboard, the browser and other programs on a busy machine; that needs
    # CAP_SYS_NICE (root, or `setcap cap_sys_nice+ep` on the interpreter, or a limits.conf
    # nice entry); refused, the server says so in its log and runs on at 0.
    loop_nice: int = Field(0, ge=-20, le=19)
    # Real-time scheduling (Linux SCHED_FIFO, core/host.py): the control loop at this priority
    # and the digital twin, which stands in for hardware that has CPUs of its own, one below;
    # 0 leaves both to the ordinary scheduler. A real-time loop runs the moment its frame is in,
    # ahead of the browser and every ordinary job (bench/README.md, issue 22: on a quiet 2-core
    # box with Chromium, 20 websocket clients and 50 REST requests a second, the worst 20 s
    # window's step p99 went 51 -> 26 ms and missed periods 23 -> 4 a minute).
    # It needs CAP_SYS_NICE (root) or an rtprio limit; refused, the server says so in its log
    # and runs on as ordinary. 50 is the priority ros2_control's loop asks for.
    # Off by default (issue 36): as root it was on for every server, and a few servers (each a
    # real-time loop and twin) on a 2-core box took the CPU from the web processes and the
    # browser (an E-STOP click timed out after 120 s). core/host.py bounds each real-time
    # process to SOFTARM_RT_SHARE of a CPU, but that bound is per process, not per box: turn it
    # on for a machine that runs one rig (--rt-priority 50; docker-compose.yml does).
    rt_priority: int = Field(0, ge=0, le=90)
    # Camera frames recorded with each trial (app/server/records/frames.py): one in
    # ``frames_every`` new
    # frames (0: none), at most ``frames_max_mb`` per trial, under data_dir/frames/.
    frames_every: int = Field(1, ge=0, le=1000)
    frames_max_mb: float = Field(64.0, gt=0.0, le=10_000.0)
    # Per-websocket-client snapshot queue (newest kept).
    client_queue: int = Field(4, ge=1, le=256)
    # Open MJPEG camera streams: per client address and in all (429 beyond).
    camera_streams_per_client: int = Field(3, ge=1, le=64)
    camera_streams_max: int = Field(8, ge=1, le=256)
    # The largest request body taken (413 beyond, before it is read or parsed;
    # app/server/api/gate.py).
    max_body_bytes: int = Field(1 << 20, ge=1024, le=1 << 30)
    # A camera stream whose client has not taken a frame for this long is dropped (a client
    # that never reads would hold its slot for ever).
    stream_send_timeout_s: float = Field(10.0, gt=0.0, le=600.0)
    # A connection whose request head is not in this long after it opened is closed
    # (slow-loris; app/server/api/http_server.py).
    header_timeout_s: float = Field(10.0, gt=0.0, le=600.0)
    # Host names (besides loopback ones) a loopback-bound server answers to; any other Host
    # header or a foreign Origin is refused (DNS rebinding). Beyond loopback the token guards.
    allowed_hosts: list[str] = Field(default_factory=list)
    # The live loop in Foxglove (app/server/api/foxglove_live.py): a Foxglove WebSocket server
    # on this port (None: off, the default; 0: a free one, printed at start), on
    # ``foxglove_host``. The protocol has no authentication: loopback unless the operator
    # names another address.
    foxglove_port: int | None = Field(None, ge=0, le=65535)
    foxglove_host: str = Field("127.0.0.1", min_length=1, max_length=255)
    # How often the camera goes out to a Foxglove client that subscribes to it (JPEG each).
    foxglove_camera_hz: float = Field(10.0, ge=0.0, le=60.0)

    @field_validator("token")
    @classmethod
    def _token_ok(cls, v: str | None) -> str | None:
        if v is not None and (len(v) < 8 or not v.isprintable() or " " in v):
            raise ValueError("SOFTARM_TOKEN must be at least 8 printable characters, no spaces")
        return v or None

    @field_validator("db_url")
    @classmethod
    def _db_url_ok(cls, v: str | None) -> str | None:
        from app.server.records.db import check_database_url

        return check_database_url(v) if v else None

    @model_validator(mode="after")
    def _default_data_dir(self) -> Settings:
        if self.data_dir is None:
            self.data_dir = self.db.parent
        return self

    @property
    def database_url(self) -> str:
        return self.db_url or f"sqlite:///{self.db}"

    @property
    def reads_need_token(self) -> bool:
        return not is_loopback(self.host)

    def with_token(self) -> Settings:
        """A copy whose token is set: ``SOFTARM_TOKEN`` (or the setting) when given, else the
        one stored in the data directory, generated there once (owner-only) so a restart
        does not lock out an open dashboard."""
        if self.token:
            return self
        return self.model_copy(update={"token": stored_token(self.data_dir)})


def stored_token(data_dir: Path) -> str:
    """The token in ``data_dir/token``, created with mode 0600 when there is none."""
    path = data_dir / TOKEN_FILE
    try:
        text = path.read_text().strip()
    except FileNotFoundError:
        text = ""
    if len(text) >= 8 and text.isprintable() and " " not in text:
        if path.stat().st_mode & 0o077:
            os.chmod(path, 0o600)  # someone loosened it: the token is a password
        return text
    make_private_dir(data_dir)
    token = secrets.token_urlsafe(24)
    tmp = path.with_name(f".{TOKEN_FILE}.{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    os.replace(tmp, path)
    return token
