"""`softarm twin`: the digital twin as its own process, looking like hardware (core/twin.py).

Prints one JSON line on stdout once it is ready, the endpoints a server needs
(``{"board_port": "/dev/pts/N", "camera": "<shm name>", "truth": "<shm name>", "pid": N}``),
then serves until SIGTERM/SIGINT. ``softarm serve`` on a sim rig starts it as a child
(app/server/supervision/twin_supervisor.py) and passes ``--watch-stdin`` so that it also ends with
its parent.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    """Add this group's subcommands."""
    p = sub.add_parser("twin", help="run the digital twin (plant, camera, board) as hardware",
                       description="Run the sim rig's digital twin in real time: the board "
                       "firmware emulator on a pseudo-terminal and the camera frames in shared "
                       "memory, for `softarm serve` to reach like the real arm.")
    p.add_argument("--rig", type=Path, default=None, help="rig file (default rigs/sim.toml)")
    p.add_argument("--seed", type=int, default=0, help="camera and sensor noise seed")
    p.add_argument("--name", default=None,
                   help="shared-memory name prefix (default softarm-<pid>)")
    p.add_argument("--link", default=None, help="also keep a symlink to the board's pty here")
    p.add_argument("--board-tcp", default=None, metavar="HOST:PORT",
                   help="serve the board on TCP instead of a pty (a server in another "
                        "container opens socket://HOST:PORT)")
    p.add_argument("--rt-priority", type=int, default=0, metavar="1..90",
                   help="run the twin's threads in SCHED_FIFO at this priority (Linux; needs "
                        "CAP_SYS_NICE): hardware has CPUs of its own, a twin on a busy host "
                        "does not")
    p.add_argument("--rig-json", type=Path, default=None, help=argparse.SUPPRESS)
    p.add_argument("--watch-stdin", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(handler=run_twin)


def _rig(args: argparse.Namespace):
    from core.params import load_rig, rig_from_dict

    if args.rig_json is not None:
        try:
            raw = json.loads(args.rig_json.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"--rig-json {args.rig_json}: {exc}") from exc
        rig = rig_from_dict(raw)
    else:
        rig = load_rig(args.rig, planar=False)  # the twin runs 3D rigs too (core/plant3d.py)
    if rig.kind != "sim":
        raise ValueError(f"the twin needs a sim rig (kind = \"sim\"), got kind {rig.kind!r}")
    return rig


def run_twin(args: argparse.Namespace) -> int:
    from core.twin import Twin

    rig = _rig(args)
    # The emulator's thread answers the server's commands between the plant's steps and the
    # renders: give it the GIL back within half a millisecond (Python's default is 5 ms).
    sys.setswitchinterval(0.0005)
    if args.name is not None and not (args.name.replace("-", "").replace("_", "").isalnum()
                                      and len(args.name) <= 60):
        raise ValueError("--name: letters, digits, '-' and '_' only, at most 60 characters")
    if args.rt_priority:
        from core.host import set_process_realtime

        if not 1 <= args.rt_priority <= 90:
            raise ValueError(f"--rt-priority: 1..90, got {args.rt_priority}")
        # Before the twin's threads start: they inherit the policy.
        why = set_process_realtime(args.rt_priority)
        if why is not None:
            print(f"softarm twin: {why}; running at the default priority", file=sys.stderr,
                  flush=True)
    board_tcp = None
    if args.board_tcp is not None:
        host, _, port = args.board_tcp.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"--board-tcp: need HOST:PORT, got {args.board_tcp!r}")
        board_tcp = (host, int(port))
    twin = Twin(rig, args.seed, name=args.name, link_path=args.link, board_tcp=board_tcp)
    done = threading.Event()

    def on_signal(_signum, _frame) -> None:
        done.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    if args.watch_stdin:
        def watch() -> None:  # the parent holds our stdin: EOF means it is gone
            try:
                while sys.stdin.buffer.read(1):
                    pass
            except (OSError, ValueError):
                pass
            done.set()
        threading.Thread(target=watch, name="twin-parent-watch", daemon=True).start()
    try:
        endpoints = twin.start()
        # Its threads run the plant and the renders for as long as it lives: the startup heap
        # leaves the collector's scans (a full one would stop the emulator's replies).
        from core.host import freeze_startup_heap

        freeze_startup_heap()
        print(endpoints.to_json(), flush=True)
        print(f"softarm twin: board on {endpoints.board_port}, camera in shared memory "
              f"{endpoints.camera}, truth in {endpoints.truth}", file=sys.stderr, flush=True)
        while not done.wait(0.2):
            if not twin.alive:
                print("softarm twin: a twin thread died", file=sys.stderr, flush=True)
                return 1
    finally:
        twin.stop()
    return 0
