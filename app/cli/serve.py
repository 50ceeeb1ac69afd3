"""`softarm serve`: the lab server (FastAPI + loop thread + viser) on one rig."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    """Add this group's subcommands."""
    p = sub.add_parser("serve", help="run the lab server (REST, websocket, dashboard, viser)",
                       description="Run the lab server on a rig. Every setting also comes from "
                       "a SOFTARM_* environment variable, the flag winning: SOFTARM_PORT, "
                       "SOFTARM_VISER_PORT, SOFTARM_HOST, SOFTARM_DB, SOFTARM_RT_PRIORITY, "
                       "SOFTARM_TWIN, SOFTARM_TOKEN (the access token), ...")
    p.add_argument("--rig", type=Path, default=None, help="rig file (default rigs/sim.toml)")
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None,
                   help="HTTP port (default 8000, or SOFTARM_PORT; 0 picks a free one)")
    p.add_argument("--viser-port", type=int, default=None,
                   help="viser port (default 8080, or SOFTARM_VISER_PORT; 0 picks a free one)")
    p.add_argument("--viser-host", default=None,
                   help="viser's bind address (default 127.0.0.1: it has no authentication; "
                   "a container gives 0.0.0.0 and publishes the port on the host's loopback)")
    p.add_argument("--no-viser", action="store_true", help="run without the viser 3D view")
    p.add_argument("--db", type=Path, default=None, help="SQLite file (default data/softarm.db)")
    p.add_argument("--db-url", default=None,
                   help="another database instead of the SQLite file, e.g. "
                   "postgresql+psycopg://user:pw@host/softarm (also SOFTARM_DB_URL); "
                   "one database may hold several rigs' records")
    p.add_argument("--data-dir", type=Path, default=None,
                   help="where replays and other large files go (default: the --db folder)")
    p.add_argument("--rig-name", default=None,
                   help="the name this rig's trials carry (default: the rig file's name); "
                   "rigs sharing a database need different names")
    p.add_argument("--state", choices=("vision", "truth"), default=None,
                   help="state source: camera + vision (default) or the sim's truth")
    p.add_argument("--rt-priority", type=int, default=None, metavar="0..90",
                   help="run the control loop real-time (Linux SCHED_FIFO at this priority, "
                   "the sim rig's twin one below), ahead of a browser or a build beside it, "
                   "each process held to SOFTARM_RT_SHARE of a CPU (0.5) so the dashboard and "
                   "its e-stop still get the CPU; needs root or CAP_SYS_NICE, else it runs as "
                   "ordinary, and the start log says which (default 0, the ordinary "
                   "scheduler, or SOFTARM_RT_PRIORITY; 50 on a machine that runs one rig)")
    p.add_argument("--foxglove-port", type=int, default=None, metavar="PORT",
                   help="also serve the live loop to Foxglove (a Foxglove WebSocket server on "
                   "this port, loopback only unless SOFTARM_FOXGLOVE_HOST names another; "
                   "0: a free port; default: off)")
    p.set_defaults(handler=_serve)


def _serve(args: argparse.Namespace) -> int:
    import uvicorn
    from pydantic import ValidationError

    from app.server.api.http_server import server_config
    from app.server.api.main import create_app
    from app.server.records.db import display_url
    from app.server.settings import Settings
    from app.server.supervision.instance import (
        InstanceLock,
        StartupError,
        bind_socket,
        check_database_file,
        check_port_free,
        open_checked,
    )

    overrides = {k: v for k, v in {
        "rig": args.rig, "host": args.host, "port": args.port, "viser_port": args.viser_port,
        "viser_host": args.viser_host,
        "db": args.db, "db_url": args.db_url, "data_dir": args.data_dir,
        "rig_name": args.rig_name, "state_source": args.state,
        "rt_priority": args.rt_priority,
        "foxglove_port": args.foxglove_port,
    }.items() if v is not None}
    if args.no_viser:
        overrides["viser"] = False
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        first = exc.errors()[0]
        msg = str(first["msg"]).removeprefix("Value error, ")
        raise ValueError(f"{'.'.join(map(str, first['loc']))}: {msg}") from exc
    # Everything that can refuse comes before anything is printed (URLs, the token) and
    # before any record is touched: the database's lock, its file, the ports.
    from core.params import load_rig

    name = settings.rig_name or load_rig(settings.rig, planar=False).name
    lock = InstanceLock.acquire(settings, name)
    try:
        check_database_file(settings)
        open_checked(settings)
        # Both ports checked before either is named: one at a time, a second busy port was
        # found only after the first was fixed.
        busy = []
        sock = None
        if settings.viser:
            try:
                check_port_free(settings.viser_host, settings.viser_port, "--viser-port")
            except StartupError as exc:
                busy.append(str(exc))
        try:
            sock = bind_socket(settings.host, settings.port)
        except StartupError as exc:
            busy.insert(0, str(exc))
        if busy:
            if sock is not None:
                sock.close()
            raise StartupError("; ".join(busy))
    except StartupError:
        lock.release()
        raise
    port = sock.getsockname()[1]  # --port 0: the one the system picked
    lock.note(port=port)
    settings = settings.with_token()
    shown_host = "127.0.0.1" if settings.host in ("0.0.0.0", "::") else settings.host

    # The SQLite file by its absolute path (a relative one says nothing about where it is).
    database = (display_url(settings.database_url) if settings.db_url
                else f"{Path(settings.db).resolve()} (SQLite)")

    def announce(lab) -> None:
        print(f"softarm: rig {lab.rig_name} ({lab.rig_params.kind}, {lab.n_muscles} muscles), "
              f"database {database}", file=sys.stderr)
        print(f"softarm: dashboard  http://{shown_host}:{port}/?token={settings.token}",
              file=sys.stderr, flush=True)
        if lab.viz is not None:
            where = ("loopback only" if settings.viser_host in ("127.0.0.1", "localhost", "::1")
                     else f"listening on {settings.viser_host}, no authentication")
            print(f"softarm: 3D view    {lab.viz.url} (display only, {where}; "
                  "embedded in the dashboard)", file=sys.stderr, flush=True)
        print(f"softarm: scheduling {_scheduling(lab, settings)}", file=sys.stderr, flush=True)

    app = create_app(settings, on_started=announce, instance_lock=lock)
    config = server_config(app, settings, workers=1, log_level="warning")
    server = uvicorn.Server(config)
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
        if server.started:
            # The lab's shutdown (lifespan) has run: the loop vented the board, a running
            # trial was ended "aborted", the twin stopped. Ctrl-C printed nothing before.
            print("softarm: vented, stopped", file=sys.stderr, flush=True)
    return 0 if server.started else 1


def _scheduling(lab, settings) -> str:
    """The scheduling the loop (and the twin) were granted, read from /proc: asked for is not
    granted (without CAP_SYS_NICE SCHED_FIFO is refused and the loop runs as ordinary)."""
    import os

    from core.host import RT_SHARE_DEFAULT, process_scheduling

    loop_pid = getattr(lab.runner, "pid", None) or os.getpid()
    where = "loop process" if loop_pid != os.getpid() else "loop (in the server)"
    parts = [f"{where} {process_scheduling(loop_pid)}"]
    twin = getattr(getattr(lab, "twin", None), "proc", None)
    if twin is not None:
        parts.append(f"twin {process_scheduling(twin.pid)}")
    text = "; ".join(parts)
    if settings.rt_priority <= 0:
        return f"{text} (rt_priority 0, the default; --rt-priority 50 for real-time)"
    if "SCHED_FIFO" not in text:
        return (f"{text}: SCHED_FIFO {settings.rt_priority} was refused (needs root or "
                "CAP_SYS_NICE; --rt-priority 0 says so quietly)")
    share = os.environ.get("SOFTARM_RT_SHARE") or RT_SHARE_DEFAULT
    return f"{text}; each held to {share} of a CPU (SOFTARM_RT_SHARE)"
