"""Pressure board over a pseudo-terminal: SET+READ round trip and sustained command rate.

    .venv/bin/python bench/bench_board.py [--pairs 3000] [--seconds 5] [--channels 2]
                                          [--port /dev/ttyACM0]

The driver (pyserial) talks to the firmware emulator on a pty, so this measures the host side
(framing, CRC, pyserial, the emulator thread), not the Uno: a pty has no baud rate. The line
"wire budget" gives what 115200 baud allows for the same bytes on a real board. With ``--port``
the same measurement runs against a real board (it is armed and commanded to at most 3 kPa).
"""

from __future__ import annotations

import argparse
import contextlib
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from core.devices import protocol as proto  # noqa: E402
from core.devices.emulator import BoardEmulator, EmulatorConfig, PtyBoardEmulator  # noqa: E402
from core.devices.serial_board import SerialBoard  # noqa: E402
from core.params import BoardParams  # noqa: E402


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=3000, help="SET+READ pairs to time")
    parser.add_argument("--seconds", type=float, default=5.0, help="sustained-rate run length")
    parser.add_argument("--port", default="", help="a real board's port instead of the emulator")
    parser.add_argument("--channels", type=int, default=2,
                        help=f"channels of the board, 1..{proto.MAX_CHANNELS} (a real board's "
                             "must match)")
    args = parser.parse_args()
    n = args.channels
    if not 1 <= n <= proto.MAX_CHANNELS:
        parser.error(f"--channels must lie in 1..{proto.MAX_CHANNELS}")

    params = BoardParams(kind="serial", watchdog_s=0.5)
    with contextlib.ExitStack() as stack:
        if args.port:
            port = args.port
        else:
            emulator = BoardEmulator(EmulatorConfig(n_channels=n, seed=0))
            port = stack.enter_context(PtyBoardEmulator(emulator)).path
        board = SerialBoard.open(port, params, (30e3,) * n)
        stack.callback(board.close)
        board.arm()
        for _ in range(200):  # warm up
            board.set_pressures((1000.0,) * n)
            board.read()
        rtt = []
        for i in range(args.pairs):
            p = 100.0 * (i % 30)  # at most 3 kPa, also on a real arm
            t0 = time.perf_counter()
            board.set_pressures(tuple(p if k % 2 == 0 else 3000.0 - p for k in range(n)))
            board.read()
            rtt.append(time.perf_counter() - t0)
        commands = 0
        t0 = time.perf_counter()
        end = t0 + args.seconds
        while time.perf_counter() < end:
            board.set_pressures((2000.0,) * (n - 1) + (3000.0,))
            board.read()
            commands += 2
        rate = commands / (time.perf_counter() - t0)
        counters = dict(board.counters)
        board.vent()

    setpoints = " ".join(["12.500"] * (n - 1) + ["30.000"])
    measured = " ".join(["12.463"] * (n - 1) + ["29.961"])
    set_bytes = len(proto.encode_frame(0x42, f"SET {setpoints}"))
    set_reply = len(proto.encode_frame(0x42, f"OK SET {setpoints}"))
    read_bytes = len(proto.encode_frame(0x42, "READ"))
    read_reply = len(proto.encode_frame(0x42, f"OK READ {setpoints} {measured} ARMED - 4294967"))
    pair_bytes = set_bytes + set_reply + read_bytes + read_reply
    wire_pairs = 115200 / 10 / pair_bytes  # 8N1: 10 bits a byte, half duplex worst case
    print(f"machine          {platform.machine()} {platform.processor() or ''} "
          f"python {platform.python_version()}")
    print(f"channels         {n}")
    print(f"SET+READ rtt     median {statistics.median(rtt) * 1e3:.3f} ms   "
          f"p99 {percentile(rtt, 0.99) * 1e3:.3f} ms   max {max(rtt) * 1e3:.3f} ms   "
          f"(n = {len(rtt)})")
    print(f"sustained        {rate:.0f} commands/s over {args.seconds:.0f} s "
          f"(alternating SET and READ)")
    print(f"wire budget      {pair_bytes} bytes per SET+READ pair -> {wire_pairs:.0f} pairs/s = "
          f"{2 * wire_pairs:.0f} commands/s at 115200 baud (serialisation only)")
    print(f"driver counters  {counters}")
    return 0 if counters["retries"] == 0 and counters["bad_lines"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
