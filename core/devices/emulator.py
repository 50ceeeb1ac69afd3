"""A Python emulator of the board firmware (firmware/softarm_board/softarm_board.ino).

It is the protocol's executable specification (docs/protocol.md): ``BoardEmulator`` is the
firmware's state machine with time passed in, so tests can drive it without sleeping;
``PtyBoardEmulator`` serves it on a pseudo-terminal in a thread, so the real driver (pyserial)
talks to it exactly as it would to an Arduino, and ``unplug()`` / ``replug()`` imitate a USB cable.

The two QB3 regulators behind the board are emulated too: the PWM duty drives a "true" PWM -> kPa
map (which the rig's calibration may or may not know), a first-order lag with slew limit, and a
monitor signal read by a 10-bit ADC, so that ``softarm board calibrate`` has something to measure.

The channel count is the firmware's compile-time ``N_CHANNELS`` (``EmulatorConfig.n_channels``,
1..protocol.MAX_CHANNELS, default 2); channel k on the wire is ``channels[k - 1]`` here.
"""

from __future__ import annotations

import fcntl
import math
import os
import queue
import select
import socket
import struct
import termios
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from core.devices import protocol as proto

__all__ = ["EmulatorConfig", "RegulatorLink", "BoardEmulator", "PtyBoardEmulator",
           "TcpBoardEmulator", "emulator_config"]

# Compile-time limits of the firmware (the sketch has the same constants).
HARD_MAX_KPA = 100.0
OVERPRESSURE_MARGIN_KPA = 3.0
WATCHDOG_MIN_MS = 20
WATCHDOG_MAX_MS = 5000
ADC_COUNTS = 1023
PWM_TOP = 255


# The regulators' true maps when the config gives none: the firmware's boot defaults.
_TRUE_DEFAULTS = {"true_pwm_zero": 0.0, "true_pwm_per_kpa": 8.5,
                  "true_monitor_kpa_per_count": 50.0 / 1023}


@dataclass
class EmulatorConfig:
    """The emulated hardware: the regulators' *true* behaviour, not what the host believes.
    ``n_channels`` is the firmware's compile-time channel count; the per-channel tables, left
    empty, take the boot defaults for every channel, and otherwise need one value per channel."""

    n_channels: int = 2
    true_pwm_zero: tuple[float, ...] = ()
    true_pwm_per_kpa: tuple[float, ...] = ()
    true_monitor_kpa_per_count: tuple[float, ...] = ()
    supply_kpa: float = 60.0
    time_constant_s: float = 0.15
    slew_rate_kpa_s: float = 100.0
    monitor_noise_counts: float = 0.3
    boot_delay_s: float = 0.0
    seed: int = 0
    # The protocol the emulated firmware speaks: 3 (SETR), or 2 to stand in for a board flashed
    # before it (no SETR: ``ERR CMD SETR``), which the host must still drive.
    protocol_version: int = proto.PROTOCOL_VERSION

    def __post_init__(self) -> None:
        if not 1 <= self.n_channels <= proto.MAX_CHANNELS:
            raise ValueError(f"n_channels must lie in 1..{proto.MAX_CHANNELS}, "
                             f"got {self.n_channels}")
        for name, default in _TRUE_DEFAULTS.items():
            values = tuple(float(v) for v in getattr(self, name)) or (default,) * self.n_channels
            if len(values) != self.n_channels:
                raise ValueError(f"{name} needs {self.n_channels} values (one per channel), "
                                 f"got {len(values)}")
            setattr(self, name, values)


class RegulatorLink(Protocol):
    """Regulators outside the emulator (the digital twin's plant, core/twin.py): the board's
    PWM sets what they are told, their pressures feed its monitor ADC. Pa, one per channel
    (shape (N,), channel order = the rig's muscle order)."""

    def command_pa(self, pressures_pa: tuple[float, ...]) -> None: ...

    def pressures_pa(self) -> tuple[float, ...]: ...


def emulator_config(rig, miscalibrated: bool = False, seed: int = 0) -> EmulatorConfig:
    """The emulated hardware for a rig (core.params.RigParams): its regulator dynamics and,
    unless ``miscalibrated``, regulators that behave exactly as the rig's calibration says.
    One channel per muscle."""
    n = rig.n_muscles
    b = rig.board.for_channels(n)
    zero = tuple(b.pwm_zero)
    per_kpa = tuple(v * 1e3 for v in b.pwm_per_pa)
    if miscalibrated:
        # Off by a few duty counts and 10-15 % in slope, alternating between channels.
        zero = tuple(z + (6.0, 9.0)[i % 2] for i, z in enumerate(zero))
        per_kpa = tuple(k * (0.9, 0.85)[i % 2] for i, k in enumerate(per_kpa))
    return EmulatorConfig(
        n_channels=n,
        true_pwm_zero=zero,
        true_pwm_per_kpa=per_kpa,
        true_monitor_kpa_per_count=tuple(v / 1e3 for v in b.monitor_pa_per_count),
        time_constant_s=rig.regulator.time_constant_s,
        slew_rate_kpa_s=rig.regulator.slew_rate_pa_s / 1e3,
        seed=seed,
    )


@dataclass
class _Channel:
    # Configuration the host sent (CFG); boot values match the firmware's defaults.
    max_kpa: float = 30.0
    pwm_zero: float = 0.0
    pwm_per_kpa: float = 8.5
    monitor_zero_counts: float = 0.0
    monitor_kpa_per_count: float = 50.0 / 1023
    # State.
    setpoint_kpa: float = 0.0
    pwm: int = 0
    true_kpa: float = 0.0
    adc: int = 0


def _fmt(value: float, decimals: int = 3) -> str:
    text = f"{value:.{decimals}f}"
    return "0." + "0" * decimals if text.startswith("-") and float(text) == 0 else text


@dataclass
class BoardEmulator:
    """The firmware's state machine. Feed it received bytes and the time; it returns the lines it
    would send. States: VENTED (boot), ARMED, FAULT (latched until ARM)."""

    config: EmulatorConfig = field(default_factory=EmulatorConfig)
    # Set on the digital twin: the plant's regulators stand in for the emulated ones.
    regulators: RegulatorLink | None = None

    def __post_init__(self) -> None:
        self.n_channels = self.config.n_channels
        self.channels = [_Channel() for _ in range(self.n_channels)]
        self.state = "VENTED"
        self.reason = "-"
        self.watchdog_ms = 500
        self._rx = bytearray()
        self._overflow = False
        self._boot_s: float | None = None
        self._last_tick_s: float | None = None
        self._last_valid_s = 0.0
        self._rng = np.random.default_rng(self.config.seed)
        self.counters = {"rx_lines": 0, "errors": 0, "watchdog_trips": 0}

    # -- life cycle ---------------------------------------------------------------------------

    def boot(self, now_s: float) -> list[bytes]:
        """Power-on / reset: vented, disarmed, defaults; returns the READY banner."""
        self.__post_init__()
        self._boot_s = self._last_tick_s = self._last_valid_s = now_s
        return [proto.encode_frame(
            proto.UNSOLICITED_SEQ,
            f"READY {self._identity()}",
        )]

    def _identity(self) -> str:
        version = self.config.protocol_version
        firmware = proto.FIRMWARE_VERSION if version == proto.PROTOCOL_VERSION else f"{version}.0.0"
        return f"{proto.FIRMWARE_NAME} {firmware} {version} {self.n_channels}"

    def uptime_ms(self, now_s: float) -> int:
        """Milliseconds since boot, wrapping at 2^32 like the Uno's millis()."""
        boot_s = self._boot_s if self._boot_s is not None else now_s  # a boot at t = 0 counts
        return int(max(0.0, now_s - boot_s) * 1000) % 2**32

    # -- the loop -----------------------------------------------------------------------------

    def tick(self, now_s: float) -> list[bytes]:
        """Advance the regulators and check the watchdog and overpressure; unsolicited lines."""
        if self._last_tick_s is None:
            self._last_tick_s = now_s
        dt = max(0.0, now_s - self._last_tick_s)
        self._last_tick_s = now_s
        cfg = self.config
        targets_kpa = [min(max(0.0, (ch.pwm - cfg.true_pwm_zero[i]) / cfg.true_pwm_per_kpa[i]),
                           cfg.supply_kpa) for i, ch in enumerate(self.channels)]
        outside = None
        if self.regulators is not None:
            self.regulators.command_pa(tuple(t * 1e3 for t in targets_kpa))
            outside = self.regulators.pressures_pa()
            if len(outside) != self.n_channels:
                # A plant built for another rig: vent it before giving up (this stops the
                # emulator's thread, so the host sees a dead board and faults too).
                self._vent_outputs()
                self.regulators.command_pa((0.0,) * self.n_channels)
                raise ValueError(f"the regulators report {len(outside)} pressures for a "
                                 f"{self.n_channels}-channel board")
        for i, ch in enumerate(self.channels):
            target = targets_kpa[i]
            if outside is not None:
                ch.true_kpa = max(0.0, float(outside[i]) / 1e3)
            elif dt > 0:
                step = (target - ch.true_kpa) * (1.0 - math.exp(-dt / cfg.time_constant_s))
                limit = cfg.slew_rate_kpa_s * dt
                ch.true_kpa += max(-limit, min(limit, step))
            counts = ch.true_kpa / cfg.true_monitor_kpa_per_count[i]
            counts += cfg.monitor_noise_counts * self._rng.standard_normal()
            ch.adc = int(min(ADC_COUNTS, max(0, round(counts))))
        out: list[bytes] = []
        if self.state == "ARMED":
            for i, ch in enumerate(self.channels):
                if self._measured_kpa(ch) > ch.max_kpa + OVERPRESSURE_MARGIN_KPA:
                    out += self._trip(f"overpressure{i + 1}")
                    break
        if self.state == "ARMED" and (now_s - self._last_valid_s) * 1000 > self.watchdog_ms:
            self.counters["watchdog_trips"] += 1
            out += self._trip("watchdog")
        return out

    def _trip(self, reason: str) -> list[bytes]:
        self._vent_outputs()
        self.state, self.reason = "FAULT", reason
        return [proto.encode_frame(proto.UNSOLICITED_SEQ, f"FAULT {reason}")]

    def _vent_outputs(self) -> None:
        for ch in self.channels:
            ch.setpoint_kpa, ch.pwm = 0.0, 0

    @staticmethod
    def _measured_kpa(ch: _Channel) -> float:
        return (ch.adc - ch.monitor_zero_counts) * ch.monitor_kpa_per_count

    def feed(self, data: bytes, now_s: float) -> list[bytes]:
        """Bytes from the host -> reply lines. Partial lines wait for their newline; a line longer
        than MAX_LINE_BYTES is discarded whole and answered with ERR FRAME."""
        out: list[bytes] = []
        for b in data:
            if b == 0x0A:
                if self._overflow:
                    out.append(self._error(proto.UNSOLICITED_SEQ, "FRAME", "too-long"))
                elif self._rx.rstrip(b"\r"):
                    out.append(self.handle_line(bytes(self._rx), now_s))
                self._rx.clear()
                self._overflow = False
            elif not self._overflow:
                self._rx.append(b)
                if len(self._rx) > proto.MAX_LINE_BYTES + 1:
                    self._overflow = True
                    self._rx.clear()
        return out

    def handle_line(self, line: bytes, now_s: float) -> bytes:
        """One complete line (without newline) -> exactly one reply frame."""
        self.counters["rx_lines"] += 1
        try:
            frame = proto.parse_frame(line)
        except proto.FrameError as exc:
            seq = exc.seq if exc.seq is not None else proto.UNSOLICITED_SEQ
            return self._error(seq, exc.code, exc.text)
        words = frame.words
        if len(words) > proto.max_words(self.n_channels):
            return self._error(frame.seq, "ARG", "too-many")
        handler = _COMMANDS.get(words[0])
        if words[0] == "SETR" and self.config.protocol_version < 3:
            handler = None
        if handler is None:
            return self._error(frame.seq, "CMD", words[0][:12])
        try:
            reply = handler(self, words[1:], now_s)
        except _Refused as exc:
            return self._error(frame.seq, exc.code, exc.detail)
        self._last_valid_s = now_s
        return proto.encode_frame(frame.seq, reply)

    def _error(self, seq: int, code: str, detail: str) -> bytes:
        self.counters["errors"] += 1
        return proto.encode_frame(seq, f"ERR {code} {detail}"[: proto.MAX_LINE_BYTES - 6])

    # -- commands -----------------------------------------------------------------------------

    def _cmd_hello(self, args: list[str], now_s: float) -> str:
        _arity(args, 0)
        return f"OK HELLO {self._identity()}"

    def _cmd_cfg(self, args: list[str], now_s: float) -> str:
        _arity(args, 6)
        if self.state == "ARMED":
            raise _Refused("STATE", "ARMED")
        ch_index = _channel(args[0], self.n_channels)
        max_kpa, zero, per, mzero, mscale = (_number(a) for a in args[1:])
        if not 0 < max_kpa <= HARD_MAX_KPA:
            raise _Refused("RANGE", "max")
        # The full PWM range and the monitor's full scale stand for at most MAX_SCALE_KPA, so
        # that every number in a READ reply stays short enough for the line.
        if not (0 <= zero <= PWM_TOP and per > 0 and zero + max_kpa * per <= PWM_TOP
                and per * proto.MAX_SCALE_KPA >= PWM_TOP):
            raise _Refused("RANGE", "pwm-map")
        if not (0 <= mzero <= ADC_COUNTS and mscale > 0
                and mscale * ADC_COUNTS <= proto.MAX_SCALE_KPA):
            raise _Refused("RANGE", "monitor")
        ch = self.channels[ch_index]
        ch.max_kpa, ch.pwm_zero, ch.pwm_per_kpa = max_kpa, zero, per
        ch.monitor_zero_counts, ch.monitor_kpa_per_count = mzero, mscale
        return "OK CFG " + " ".join(args)

    def _cmd_arm(self, args: list[str], now_s: float) -> str:
        _arity(args, 1)
        if not args[0].isdigit() or not WATCHDOG_MIN_MS <= int(args[0]) <= WATCHDOG_MAX_MS:
            raise _Refused("ARG", "watchdog-ms")
        self.watchdog_ms = int(args[0])
        self._vent_outputs()
        self.state, self.reason = "ARMED", "-"
        return f"OK ARM {self.watchdog_ms}"

    def _cmd_set(self, args: list[str], now_s: float) -> str:
        _arity(args, self.n_channels)
        values = [_number(a) for a in args]
        self._require_armed()
        for i, (v, ch) in enumerate(zip(values, self.channels, strict=True)):
            if not 0 <= v <= ch.max_kpa:
                raise _Refused("RANGE", f"ch{i + 1}")
        for v, ch in zip(values, self.channels, strict=True):
            ch.setpoint_kpa = v
            ch.pwm = int(min(PWM_TOP, max(0, round(ch.pwm_zero + v * ch.pwm_per_kpa))))
        return "OK SET " + " ".join(_fmt(ch.setpoint_kpa) for ch in self.channels)

    def _cmd_setr(self, args: list[str], now_s: float) -> str:
        """SET, answered with READ's fields (protocol 3): one command a control period."""
        self._cmd_set(args, now_s)
        return "OK SETR " + self._cmd_read([], now_s)[len("OK READ "):]

    def _cmd_pwm(self, args: list[str], now_s: float) -> str:
        _arity(args, self.n_channels)
        if not all(a.isdigit() and int(a) <= PWM_TOP for a in args):
            raise _Refused("ARG", "duty")
        self._require_armed()
        for a, ch in zip(args, self.channels, strict=True):
            ch.pwm = int(a)
            ch.setpoint_kpa = max(0.0, (ch.pwm - ch.pwm_zero) / ch.pwm_per_kpa)
        return "OK PWM " + " ".join(str(ch.pwm) for ch in self.channels)

    def _cmd_read(self, args: list[str], now_s: float) -> str:
        _arity(args, 0)
        sp = " ".join(_fmt(ch.setpoint_kpa) for ch in self.channels)
        meas = " ".join(_fmt(self._measured_kpa(ch)) for ch in self.channels)
        return f"OK READ {sp} {meas} {self.state} {self.reason} {self.uptime_ms(now_s)}"

    def _cmd_vent(self, args: list[str], now_s: float) -> str:
        _arity(args, 0)
        self._vent_outputs()
        if self.state == "ARMED":
            self.state = "VENTED"
        return "OK VENT"

    def _require_armed(self) -> None:
        if self.state == "FAULT":
            raise _Refused("STATE", f"FAULT-{self.reason}")
        if self.state != "ARMED":
            raise _Refused("STATE", self.state)


class _Refused(Exception):
    def __init__(self, code: str, detail: str) -> None:
        super().__init__(code, detail)
        self.code, self.detail = code, detail


def _arity(args: list[str], n: int) -> None:
    if len(args) != n:
        raise _Refused("ARG", f"want-{n}")


def _number(token: str) -> float:
    try:
        return proto.parse_decimal(token)
    except ValueError:
        raise _Refused("ARG", "number") from None


def _channel(token: str, n_channels: int) -> int:
    # Exactly "1".."N": no leading zero or sign, as the sketch compares the text.
    if token not in {str(k) for k in range(1, n_channels + 1)}:
        raise _Refused("ARG", "channel")
    return int(token) - 1


_COMMANDS = {
    "HELLO": BoardEmulator._cmd_hello,
    "CFG": BoardEmulator._cmd_cfg,
    "ARM": BoardEmulator._cmd_arm,
    "SET": BoardEmulator._cmd_set,
    "SETR": BoardEmulator._cmd_setr,
    "PWM": BoardEmulator._cmd_pwm,
    "READ": BoardEmulator._cmd_read,
    "VENT": BoardEmulator._cmd_vent,
}


class PtyBoardEmulator:
    """Serve a BoardEmulator on a pseudo-terminal from a daemon thread.

    ``path`` is the slave device (``/dev/pts/N``); with ``link_path`` a symlink there is kept
    pointing at the current pty, so that after ``unplug()`` / ``replug()`` (a new pty, like a USB
    re-enumeration) the host can reopen the same name. Use as a context manager.
    """

    def __init__(self, emulator: BoardEmulator | None = None, *,
                 link_path: str | Path | None = None, poll_s: float = 0.002,
                 reset_on_open: bool = True,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.emulator = emulator or BoardEmulator()
        # The board's own time (its millis(): watchdog, regulators, uptime). The twin passes
        # its plant's clock, so that a twin starved of CPU slows its board with its arm.
        self.clock = clock
        self.reset_on_open = reset_on_open
        self.link_path = Path(link_path) if link_path is not None else None
        self.poll_s = poll_s
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_name = ""
        self._banner: list[bytes] = []
        self._booted_at = 0.0
        self.boots = 0
        self._corrupt = 0
        self._requests: queue.Queue[tuple[Callable[[], None], threading.Event]] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def path(self) -> str:
        """What a host should open: the symlink if there is one, else the pty's slave name."""
        return str(self.link_path) if self.link_path is not None else self._slave_name

    def start(self) -> PtyBoardEmulator:
        self._plug()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="board-emulator", daemon=True)
        self._thread.start()
        return self

    def unplug(self) -> None:
        """Close the pty: the host's next read or write fails, as when the cable is pulled."""
        self._in_thread(self._unplug)

    def replug(self) -> None:
        """A fresh pty and a freshly booted (vented) board, as after plugging the cable back."""
        self._in_thread(self._unplug)
        self._in_thread(self._plug)

    def inject(self, data: bytes) -> None:
        """Test hook: send raw bytes to the host (line noise, a partial line, a forged frame)."""
        def write() -> None:
            if self._master is not None:
                os.write(self._master, data)
        self._in_thread(write)

    def corrupt_replies(self, count: int = 1) -> None:
        """Test hook: flip one payload bit in each of the next ``count`` lines sent."""
        self._corrupt += count

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
            self._thread = None
        self._unplug()
        if self.link_path is not None:
            self.link_path.unlink(missing_ok=True)

    def __enter__(self) -> PtyBoardEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # File descriptors are opened and closed only on the serving thread, so it can never use a
    # number that was closed under it and reused (by the host's own port, say).
    def _in_thread(self, fn: Callable[[], None]) -> None:
        if self._thread is None or not self._thread.is_alive():
            fn()
            return
        done = threading.Event()
        self._requests.put((fn, done))
        if not done.wait(timeout=5):
            raise RuntimeError("board emulator thread did not answer")

    def _plug(self) -> None:
        master, slave = os.openpty()
        # Raw mode before anyone opens the slave: otherwise the line discipline echoes our own
        # banner back to us. Holding the slave open keeps the pty alive between host sessions.
        tty.setraw(slave)
        # Packet mode tells us when the host flushes its input, which pyserial does on open:
        # that stands in for the DTR pulse that resets an Uno when its port is opened.
        fcntl.ioctl(master, termios.TIOCPKT, struct.pack("i", 1))
        name = os.ttyname(slave)
        if self.link_path is not None:
            tmp = self.link_path.with_name(self.link_path.name + ".tmp")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(name)
            os.replace(tmp, self.link_path)
        self._master, self._slave, self._slave_name = master, slave, name
        self._reboot()

    def _reboot(self) -> None:
        now = self.clock()
        # Like an Uno's bootloader: deaf for boot_delay_s, then the banner.
        self._banner = self.emulator.boot(now)
        self._booted_at = now + self.emulator.config.boot_delay_s
        self.boots += 1

    def _unplug(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None

    def _serve(self) -> None:
        while not self._stop.is_set():
            while not self._requests.empty():
                fn, done = self._requests.get()
                try:
                    fn()
                finally:
                    done.set()
            if self._master is None:
                # Cable pulled: the board itself runs on, so its watchdog still vents it.
                self.emulator.tick(self.clock())
                time.sleep(self.poll_s)
            else:
                self._serve_once(self._master)

    def _serve_once(self, master: int) -> None:
        try:
            ready, _, _ = select.select([master], [], [], self.poll_s)
            packet = os.read(master, 4096) if ready else b""
        except OSError:
            time.sleep(self.poll_s)
            return
        data = b""
        if packet[:1] == b"\x00":
            data = packet[1:]
        elif packet and packet[0] & termios.TIOCPKT_FLUSHREAD and self.reset_on_open:
            self._reboot()
        now = self.clock()
        if now < self._booted_at:
            return
        out, self._banner = self._banner, []
        if data:
            out += self.emulator.feed(data, now)
        out += self.emulator.tick(now)
        if out and self._corrupt > 0:
            first = bytearray(out[0])
            first[5] ^= 0x01
            out[0] = bytes(first)
            self._corrupt -= 1
        if out:
            try:
                os.write(master, b"".join(out))
            except OSError:
                pass


class TcpBoardEmulator:
    """Serve a BoardEmulator on a TCP port (pyserial's ``socket://host:port``), one host at a
    time, for a twin in another container where a pty cannot reach. A new connection resets
    the board, as opening an Uno's port does; the board runs on (watchdog included) between
    connections."""

    def __init__(self, emulator: BoardEmulator, host: str, port: int,
                 poll_s: float = 0.002, clock: Callable[[], float] = time.monotonic) -> None:
        self.emulator = emulator
        self.clock = clock  # the board's own time, as PtyBoardEmulator's
        self.poll_s = poll_s
        self._server = socket.create_server((host, port), reuse_port=False)
        self._server.setblocking(False)
        self.address = self._server.getsockname()[:2]
        self._conn: socket.socket | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> TcpBoardEmulator:
        self._thread = threading.Thread(target=self._serve, name="board-emulator-tcp",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        for s in (self._conn, self._server):
            if s is not None:
                s.close()

    def _serve(self) -> None:
        while not self._stop.is_set():
            watch = [self._server] if self._conn is None else [self._conn, self._server]
            ready, _, _ = select.select(watch, [], [], self.poll_s)
            now = self.clock()
            out: list[bytes] = []
            if self._server in ready:
                conn, _addr = self._server.accept()
                if self._conn is not None:
                    self._conn.close()  # the newest host wins, as a replugged cable
                self._conn = conn
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                out += self.emulator.boot(now)
            elif self._conn is not None and self._conn in ready:
                try:
                    data = self._conn.recv(4096)
                except OSError:
                    data = b""
                if not data:
                    self._conn.close()
                    self._conn = None
                else:
                    out += self.emulator.feed(data, now)
            out += self.emulator.tick(now)
            if out and self._conn is not None:
                try:
                    self._conn.sendall(b"".join(out))
                except OSError:
                    self._conn.close()
                    self._conn = None
