"""`softarm board ...`: run the firmware emulator, probe for the board, calibrate PWM <-> kPa.

One board channel per muscle of the rig, in the rig's order (channel k drives muscles[k - 1]).
kPa appear here (printed tables, the emulator's true map) and on the wire only.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
import tomllib
from pathlib import Path

import numpy as np

from core.devices import protocol as proto
from core.devices.base import BoardFault
from core.devices.emulator import BoardEmulator, PtyBoardEmulator, emulator_config
from core.devices.serial_board import SerialBoard
from core.params import RigParams, load_rig, rig_from_dict

HARDWARE_RIG = Path(__file__).resolve().parents[2] / "rigs" / "hardware.toml"


def register(sub: argparse._SubParsersAction) -> None:
    """Add this group's subcommands."""
    board = sub.add_parser("board", help="the pressure board: emulate, probe, calibrate",
                           description="The Arduino pressure board (docs/protocol.md).")
    actions = board.add_subparsers(dest="board_command", metavar="ACTION")

    def usage(_: argparse.Namespace) -> int:
        board.print_help()
        return 2

    board.set_defaults(handler=usage)

    emulate = actions.add_parser(
        "emulate", help="serve the emulated firmware on a pseudo-terminal until Ctrl-C",
        description="Open a pty, print its path, and answer the board protocol on it exactly as "
                    "the Arduino would (watchdog, latch and reset-on-open included).")
    emulate.add_argument("--rig", default=None, help="rig file (regulator dynamics, calibration)")
    emulate.add_argument("--channels", type=int, default=None, metavar="N",
                         help=f"channels of the emulated board, 1..{proto.MAX_CHANNELS} (default: "
                              "the rig's muscle count; like the firmware's -DN_CHANNELS=N)")
    emulate.add_argument("--link", default=None,
                         help="also keep a symlink to the pty at this path (stable across replug)")
    emulate.add_argument("--boot-delay", type=float, default=0.0, metavar="S",
                         help="seconds deaf after each reset, like an Uno's bootloader")
    emulate.add_argument("--miscalibrated", action="store_true",
                         help="regulators whose true PWM map differs from the rig's (to try "
                              "`softarm board calibrate`)")
    emulate.add_argument("--seconds", type=float, default=None, help=argparse.SUPPRESS)
    emulate.set_defaults(handler=run_emulate)

    probe = actions.add_parser("probe", help="find the board, print its banner and one READ")
    probe.add_argument("--port", default="", help="serial port (default: the rig's, else probe)")
    probe.add_argument("--rig", default=None, help=f"rig file (default {HARDWARE_RIG.name})")
    probe.set_defaults(handler=run_probe)

    cal = actions.add_parser(
        "calibrate", help="measure each channel's PWM <-> kPa map and write it to the rig file",
        description="Step each channel's raw PWM duty, read the QB3 monitor, fit "
                    "pwm = pwm_zero + pwm_per_pa * pressure, and write [board] of the rig file.")
    cal.add_argument("--port", required=True, help="serial port of the board (or the emulator's)")
    cal.add_argument("--rig", default=None, help=f"rig file to start from (default "
                                                 f"{HARDWARE_RIG.name})")
    cal.add_argument("--out", default=None, help="rig file to write (default: --rig)")
    cal.add_argument("--channel", type=int, action="append", default=None, metavar="K",
                     help="calibrate channel K only (1-based, repeatable; default: every "
                          "channel); the others keep the rig file's values")
    cal.add_argument("--points", type=int, default=12, help="PWM steps per channel (>= 4)")
    cal.add_argument("--settle", type=float, default=0.8, metavar="S",
                     help="seconds to wait at each step (several regulator time constants)")
    cal.set_defaults(handler=run_calibrate)


def _serial_rig(path: str | None, port: str = "") -> RigParams:
    rig = load_rig(path if path is not None else HARDWARE_RIG)
    fields = {"kind": "serial", **({"port": port} if port else {})}
    return rig.replace(board=dataclasses.replace(rig.board, **fields))


# -- emulate ------------------------------------------------------------------------------------

def run_emulate(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig) if args.rig else load_rig()
    if args.boot_delay < 0:
        raise ValueError("--boot-delay must be >= 0")
    channels = rig.n_muscles if args.channels is None else args.channels
    if not 1 <= channels <= proto.MAX_CHANNELS:
        raise ValueError(f"--channels must lie in 1..{proto.MAX_CHANNELS}, got {channels}")
    if channels != rig.n_muscles:
        # A board for another rig: its true maps are the firmware's defaults, which are also
        # what a rig file without [board] tables assumes.
        print(f"(the rig has {rig.n_muscles} muscles; emulating a {channels}-channel board "
              "with the default PWM and monitor maps)", flush=True)
        rig = _rig_with_channels(rig, channels)
    config = emulator_config(rig, args.miscalibrated)
    config.boot_delay_s = args.boot_delay
    pty = PtyBoardEmulator(BoardEmulator(config), link_path=args.link)
    pty.start()
    try:
        print(pty.path, flush=True)
        print(f"({channels} channels)", flush=True)
        if args.link:
            print(f"(symlink {args.link} -> {pty._slave_name})", flush=True)
        print("serving the softarm board protocol; Ctrl-C to stop", flush=True)
        deadline = None if args.seconds is None else time.monotonic() + args.seconds
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        pty.stop()
    return 0


# -- probe --------------------------------------------------------------------------------------

def run_probe(args: argparse.Namespace) -> int:
    rig = _serial_rig(args.rig, args.port)
    try:
        board = SerialBoard.open(rig.board.port or None, rig.board, rig.max_pressures_pa)
    except BoardFault as exc:
        print(f"softarm board probe: {exc}")
        return 1
    try:
        reading = board.read()
        banner = board.banner
        print(f"port      {board.port_name}")
        print(f"firmware  {banner.name} {banner.firmware_version} (protocol "
              f"{banner.protocol_version}, {banner.channels} channels)")
        print(f"state     {board.status().detail['board_state']}")
        for i, name in enumerate(rig.muscle_names):
            print(f"channel {i + 1} setpoint {reading.setpoints_pa[i] / 1e3:7.3f} kPa   "
                  f"measured {reading.measured_pa[i] / 1e3:7.3f} kPa   "
                  f"max {board.max_pressures_pa[i] / 1e3:.3f} kPa   ({name})")
    finally:
        board.close()
    return 0


# -- calibrate ----------------------------------------------------------------------------------

def _hold(board: SerialBoard, seconds: float, samples: int = 4) -> np.ndarray:
    """Keep the watchdog fed while waiting, then average the last readings: (N,) Pa."""
    period = min(0.05, board.params.watchdog_s / 4)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        board.read()
        time.sleep(period)
    return np.mean([board.read().measured_pa for _ in range(samples)], axis=0)


def measure_channel(board: SerialBoard, channel: int, points: int, settle_s: float,
                    max_pa: float) -> tuple[np.ndarray, np.ndarray]:
    """Step channel index ``channel`` (0-based) through raw duties (every other channel at 0)
    until the measured pressure reaches ``max_pa``; returns (duties, measured pressures in Pa)."""
    n = board.n_channels
    duties, measured = [], []
    for duty in np.unique(np.linspace(0, 255, points).round().astype(int)):
        board.set_pwm(tuple(int(duty) if i == channel else 0 for i in range(n)))
        pressure = _hold(board, settle_s)[channel]
        duties.append(int(duty))
        measured.append(float(pressure))
        if pressure >= 0.95 * max_pa:
            break
    board.set_pwm((0,) * n)
    return np.array(duties, dtype=float), np.array(measured)


def fit_channel(duties: np.ndarray, measured_pa: np.ndarray, max_pa: float,
                floor_pa: float = 300.0) -> tuple[float, float, float]:
    """Least-squares pwm = pwm_zero + pwm_per_pa * P over the points above the regulator's dead
    zone (``floor_pa``) and below ``max_pa``; returns (pwm_zero, pwm_per_pa, rms residual Pa)."""
    keep = (measured_pa > floor_pa) & (measured_pa <= 1.02 * max_pa)
    if keep.sum() < 3:
        raise ValueError(f"only {int(keep.sum())} usable points (need 3): is the regulator "
                         "supplied and its monitor wired?")
    per_pa, zero = np.polyfit(measured_pa[keep], duties[keep], 1)
    if per_pa <= 0:
        raise ValueError("pressure falls as PWM rises: channel wiring reversed?")
    predicted_pa = (duties[keep] - zero) / per_pa
    rms = float(np.sqrt(np.mean((predicted_pa - measured_pa[keep]) ** 2)))
    return float(zero), float(per_pa), rms


def run_calibrate(args: argparse.Namespace) -> int:
    if args.points < 4:
        raise ValueError("--points must be at least 4")
    if args.settle <= 0:
        raise ValueError("--settle must be positive")
    rig_path = Path(args.rig) if args.rig else HARDWARE_RIG
    out_path = Path(args.out) if args.out else rig_path
    rig = _serial_rig(str(rig_path), args.port)
    n = rig.n_muscles
    chosen = sorted(set(args.channel)) if args.channel else list(range(1, n + 1))
    if not all(1 <= k <= n for k in chosen):
        raise ValueError(f"--channel must lie in 1..{n} (the rig has {n} muscles), got "
                         f"{args.channel}")
    limits = rig.max_pressures_pa
    try:
        board = SerialBoard.open(args.port, rig.board, limits)
    except BoardFault as exc:
        print(f"softarm board calibrate: {exc}")
        return 1
    # Channels not calibrated now keep the rig's values.
    zeros, slopes = list(rig.board.pwm_zero), list(rig.board.pwm_per_pa)
    try:
        board.arm()
        for k in chosen:
            ch = k - 1
            duties, measured = measure_channel(board, ch, args.points, args.settle, limits[ch])
            zero, per_pa, rms = fit_channel(duties, measured, limits[ch])
            if zero < 0:
                print(f"channel {k}: fitted pwm_zero {zero:.2f} < 0, using 0")
                zero = 0.0
            zeros[ch] = zero
            slopes[ch] = per_pa
            print(f"channel {k} ({rig.muscle_names[ch]}): pwm = {zero:.2f} + "
                  f"{per_pa * 1e3:.4f} * P[kPa]   ({len(duties)} steps, rms {rms:.0f} Pa)")
            for d, p in zip(duties, measured, strict=True):
                print(f"    duty {int(d):3d}  measured {p / 1e3:7.3f} kPa")
    except BoardFault as exc:
        print(f"softarm board calibrate: board fault: {exc}")
        return 1
    finally:
        try:
            board.vent()
        except BoardFault:
            pass
        board.close()
    write_calibration(rig_path, out_path, zeros, slopes)
    print(f"wrote [board] pwm_zero, pwm_per_pa ({n} channels; calibrated "
          f"{', '.join(map(str, chosen))}) to {out_path}")
    return 0


def _rig_with_channels(rig: RigParams, channels: int) -> RigParams:
    """``rig`` as far as the emulator reads it (regulator dynamics) with ``channels`` muscles
    like its first and the default board tables."""
    muscles = tuple(dataclasses.replace(rig.muscles[i % rig.n_muscles], name=f"muscle{i + 1}")
                    for i in range(channels))
    board = dataclasses.replace(rig.board, pwm_zero=(), pwm_per_pa=(), monitor_zero_counts=(),
                                monitor_pa_per_count=())
    return rig.replace(muscles=muscles, board=board)


def write_calibration(rig_path: Path, out_path: Path, zeros: list[float],
                      slopes: list[float]) -> None:
    """Put the fitted map into the rig file's [board] table (checked by loading it back)."""
    import tomli_w

    raw = tomllib.loads(rig_path.read_text())
    table = raw.setdefault("board", {})
    table["pwm_zero"] = [round(z, 3) for z in zeros]
    table["pwm_per_pa"] = [float(f"{s:.6g}") for s in slopes]
    rig = rig_from_dict(raw)
    for i, top in enumerate(rig.max_pressures_pa):
        # A tolerance: the default 255 / 30 kPa map reaches 255.00000000000003 in floats.
        if table["pwm_zero"][i] + top * table["pwm_per_pa"][i] > 255 + 1e-9:
            raise ValueError(f"channel {i + 1}: the measured map cannot reach {top / 1e3:.1f} kPa "
                             "within PWM 255; check the supply pressure or lower the maximum")
    text = tomli_w.dumps(raw)
    out_path.write_text("# Written by `softarm board calibrate`.\n" + text)
