"""The Arduino pressure board over a serial line (docs/protocol.md), behind PressureBoard.

``SerialBoard(transport, board_params, max_pressures_pa)`` takes any object with ``write(bytes)``
and ``readline() -> bytes`` (a pyserial port, a pseudo-terminal, a scripted fake), like
PyMeasure's ``Instrument(adapter)``. This is the only place where Pa become kPa and where the
channel limits are checked before anything is sent; the firmware checks them again.

Failure model: a write that fails, or a command unanswered after one retry, marks the link down
and raises BoardFault; ``status()`` then says ``connected=False`` with the reason, and every call
raises BoardFault until ``arm()`` (or ``reconnect()``) reopens the port with backoff, redoes the
handshake and re-arms. A fault the board latched itself (watchdog, overpressure) shows the same way
until ``arm()``. The board vents on its own when the host goes quiet, so a dead link is safe.

Channels: one per entry of ``max_pressures_pa`` (the rig's muscles, in order). The board's banner
must announce that many; a board built for another count is refused at the handshake.
"""

from __future__ import annotations

import contextlib
import functools
import math
import termios
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Protocol

from core.devices import protocol as proto
from core.devices.base import BoardFault, BoardReading, BoardStatus, PressureBoard, check_setpoints
from core.params import BoardParams, RigParams

__all__ = ["Transport", "SerialBoard", "open_serial", "probe_ports", "open_board",
           "BoardMismatch", "take_exclusive"]

_LINK_ERRORS = (OSError, ValueError, termios.error)
# pyserial's write raises "Write timeout" when its timeout has expired after the bytes were
# written, which a thread kept off the CPU for that long meets with a healthy port (seen on a
# loaded box with 0.5 s). A write blocks only when the port's buffer (4 KB on a pty, ~150
# commands) is full; silence is judged by the replies, so the write gets a long bound.
_WRITE_TIMEOUT_S = 2.0
# The firmware's ceiling on a channel's maximum (HARD_MAX_KPA in the sketch and the emulator).
_HARD_MAX_PA = 100e3
# Protocol versions this host speaks: 3 (SETR, a setpoint answered with the reading), 2, and 1
# (the two-channel board, whose frames are version 2's for two channels). Version 3 only adds
# a command, so older boards are driven with SET and READ.
_SUPPORTED_PROTOCOLS = (1, 2, proto.PROTOCOL_VERSION)


@dataclass(frozen=True)
class _Pending:
    """A pipelined command on the wire: its number, command word, the setpoints as sent (the
    reply must echo them) and when it was written."""

    seq: int
    command: str
    sent: list[str] | None
    written_s: float
    rig_written_s: float | None = None


class BoardMismatch(BoardFault):
    """The device on the port is not a board this rig can drive (another firmware, protocol or
    channel count); reconnecting will not help."""


class Transport(Protocol):
    """What the driver needs of a port. ``readline`` returns b"" (or a partial line) when its own
    short timeout passes without a newline."""

    def write(self, data: bytes) -> int | None: ...

    def readline(self) -> bytes: ...


def open_serial(port: str, params: BoardParams):  # -> serial.Serial
    """A pyserial port configured for the board. Opening an Uno pulses DTR and resets it: the
    handshake waits for its banner."""
    import serial  # pyserial; imported here so the module loads without it for the sim rig

    # A short read timeout: readline returns as soon as a line is complete, and the driver's own
    # deadline (params.timeout_s) decides when a reply is late.
    kwargs = dict(baudrate=params.baudrate, timeout=min(params.timeout_s, 0.02),
                  write_timeout=params.timeout_s)
    if "://" in port:  # a pyserial URL, e.g. socket://twin:7000 (the twin in another container)
        return serial.serial_for_url(port, **kwargs)
    # exclusive: flock on the port, so a second server (or `softarm board`) on the same board
    # fails to open it instead of interleaving commands with the running loop's. flock is
    # advisory: a plain open() (a terminal program, `cat`) ignores it and steals replies (83
    # bytes once, and the trial aborted: "link: read failed"). TIOCEXCL makes the tty itself
    # refuse every further open with EBUSY (processes without CAP_SYS_ADMIN) until closed.
    return _exclusive_serial_class()(port, exclusive=True, **kwargs)


@functools.cache
def _exclusive_serial_class():
    import serial

    class ExclusiveSerial(serial.Serial):
        """A pyserial port that holds its tty exclusively (TIOCEXCL) while open, and lets go
        (TIOCNXCL) before it closes: the flag is the tty's, and a pty's other side (the twin)
        keeps the tty open, so a flag left behind would refuse this server's own reopen."""

        def open(self) -> None:
            super().open()
            try:
                take_exclusive(self.fd)
            except OSError:
                super().close()
                raise

        def close(self) -> None:
            if self.is_open and self.fd is not None:
                with contextlib.suppress(OSError):
                    take_exclusive(self.fd, False)
            super().close()

    return ExclusiveSerial


def take_exclusive(fd: int, exclusive: bool = True) -> None:
    """TIOCEXCL on a terminal: no further open() of it succeeds (EBUSY, for processes without
    CAP_SYS_ADMIN) until TIOCNXCL (``exclusive=False``) or its last close. Not a terminal (a
    pipe, a socket): nothing to do."""
    import errno
    import fcntl

    try:
        fcntl.ioctl(fd, termios.TIOCEXCL if exclusive else termios.TIOCNXCL)
    except OSError as exc:
        if exc.errno not in (errno.ENOTTY, errno.EINVAL):
            raise


def _locked(method):
    """One exchange at a time: the loop thread and, say, a status route may share the board."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)

    return wrapper


class SerialBoard:
    """N channels on the Arduino, N = len(max_pressures_pa); see the module docstring for the
    failure model. Safe to call from several threads (one exchange at a time)."""

    def __init__(self, transport: Transport, board_params: BoardParams,
                 max_pressures_pa: tuple[float, ...], *,
                 reopen: Callable[[], Transport] | None = None,
                 port_name: str = "", handshake: bool = True,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        # A BoardParams built on its own may have empty per-channel tables: fill to the count.
        n = len(max_pressures_pa)
        if not 1 <= n <= proto.MAX_CHANNELS:
            raise ValueError(f"a board has 1 to {proto.MAX_CHANNELS} channels, got {n} limits")
        board_params = board_params.for_channels(n)
        self.params = board_params
        self.n_channels = n
        self.max_pressures_pa = tuple(float(v) for v in max_pressures_pa)
        p = board_params
        for i, top in enumerate(self.max_pressures_pa):
            # What the board's CFG would refuse, refused here with the reason in SI units.
            if not (math.isfinite(top) and 0 < top <= _HARD_MAX_PA):
                raise ValueError(f"channel {i + 1}: max {top!r} Pa outside (0, "
                                 f"{_HARD_MAX_PA:.0f}] Pa, the firmware's limit")
            top_pwm = p.pwm_zero[i] + top * p.pwm_per_pa[i]
            if top_pwm > 255 + 1e-9:
                raise ValueError(
                    f"channel {i + 1}: max {top:.0f} Pa needs PWM "
                    f"{top_pwm:.1f} > 255 with this calibration; lower the max or recalibrate")
            if 255 / p.pwm_per_pa[i] > proto.MAX_SCALE_KPA * 1e3 * (1 + 1e-9):
                raise ValueError(f"channel {i + 1}: pwm_per_pa {p.pwm_per_pa[i]:.4g} maps PWM "
                                 f"255 beyond {proto.MAX_SCALE_KPA:.0f} kPa (the protocol's "
                                 "limit)")
            if 1023 * p.monitor_pa_per_count[i] > proto.MAX_SCALE_KPA * 1e3 * (1 + 1e-9):
                raise ValueError(f"channel {i + 1}: monitor_pa_per_count "
                                 f"{p.monitor_pa_per_count[i]:.4g} puts the monitor's full "
                                 f"scale beyond {proto.MAX_SCALE_KPA:.0f} kPa")
        self._lock = threading.RLock()
        self._transport: Transport | None = _long_writes(transport)
        self._reopen = reopen
        self._clock, self._sleep = clock, sleep
        self._seq = 0
        self._rx = bytearray()
        self._armed = False
        self._link_ok = True
        self._fault: str | None = None
        # READY banners seen since the handshake: the board rebooted and lost its CFG.
        self._reboots_seen = 0
        self._configured_at_reboots = -1
        self.banner: proto.Banner | None = None
        # Pipelined commands (submit/collect) written and not yet answered, oldest first, and
        # replies to them that a synchronous exchange read on the way to its own.
        self._pending: list[_Pending] = []
        self._answered: dict[int, list[str]] = {}
        # The rig's own clock for the link's age rule, where the board lives in a process that
        # can be starved of CPU (the twin: its plant time, which slows with it); None: the
        # host's. Set by whoever knows the rig (the loop runner, for the twin).
        self.link_clock: Callable[[], float | None] | None = None
        self._lost_run = 0
        self.counters = {"commands": 0, "retries": 0, "bad_lines": 0, "stale_replies": 0,
                         "reconnects": 0, "lost_replies": 0}
        self.last_error = ""
        self.port_name = port_name
        self.last_board_state = ""
        if handshake:
            try:
                self._handshake()
            except BoardFault:
                self._close_transport()
                raise

    # -- construction -------------------------------------------------------------------------

    @classmethod
    def open(cls, port: str | None, board_params: BoardParams,
             max_pressures_pa: tuple[float, ...], *,
             candidates: Iterable[str] | None = None) -> SerialBoard:
        """Open ``port`` (or the first of ``candidates`` / the system's ports that answers with
        the banner of a ``len(max_pressures_pa)``-channel board when ``port`` is empty) and
        handshake. Raises BoardFault when none answers (BoardMismatch for a board that answers
        but is not one this rig can drive)."""
        if not port:
            port = probe_ports(board_params, candidates, channels=len(max_pressures_pa))

        def reopen() -> Transport:
            return open_serial(port, board_params)

        try:
            transport = reopen()
        except _LINK_ERRORS as exc:
            raise BoardFault(f"cannot open {port}: {exc}") from exc
        return cls(transport, board_params, max_pressures_pa, reopen=reopen, port_name=port)

    # -- PressureBoard ------------------------------------------------------------------------

    @_locked
    def arm(self) -> None:
        """Clear any fault (reconnecting first if the link is down) and arm at zero pressure,
        with the board's watchdog set to ``board_params.watchdog_s``."""
        if not self._link_ok:
            self.reconnect()
        elif self._reboots_seen != self._configured_at_reboots:
            # The board rebooted since it was configured: it runs on boot defaults (maximum,
            # PWM map) until it hears the rig's CFG again.
            self._configure()
        words = self._command(f"ARM {round(self.params.watchdog_s * 1000)}")
        self._expect_ok(words, "ARM")
        self._armed = True
        self._fault = None

    @_locked
    def set_pressures(self, pressures_pa: tuple[float, ...]) -> None:
        values = check_setpoints(pressures_pa, self.max_pressures_pa)
        self._check_usable()
        if not self._armed:
            raise BoardFault("not armed")
        sent = [proto.format_kpa(v) for v in values]
        words = self._command("SET " + " ".join(sent))
        self._expect_ok(words, "SET")
        if words[2:] != sent:
            self._latch(f"board echoed {words[2:]} for SET {sent}")
        if self._fault is not None:  # latched by an unsolicited line while we waited
            raise BoardFault(self._fault)

    @_locked
    def read(self) -> BoardReading:
        self._check_usable()
        words = self._command("READ")
        self._expect_ok(words, "READ")
        try:
            reply = proto.parse_read_reply(words, self.n_channels)
        except ValueError as exc:
            raise self._lose_link(f"unreadable READ reply: {exc}") from exc
        self.last_board_state = reply.state
        if reply.state == "FAULT":
            self._latch(f"board: {reply.reason}")
        if self._fault is not None:
            raise BoardFault(self._fault)
        if reply.state == "VENTED":
            self._armed = False
        return BoardReading(reply.setpoints_pa, reply.measured_pa, self._clock())

    @_locked
    def vent(self, timeout_s: float | None = None) -> None:
        """Every channel to zero, disarmed. Raises BoardFault when the link is down (the board's
        own watchdog then vents it within ``watchdog_s``). ``timeout_s``: wait at most that
        long for the board's acknowledgement, without a retry (the loop's vent on a fault: the
        VENT is on the wire at once, and a board that does not answer soon is not answering;
        the link is then down and the board's watchdog vents it)."""
        self._armed = False
        if not self._link_ok:
            raise BoardFault(f"cannot vent, link down ({self._fault}); the board's watchdog "
                             f"vents within {self.params.watchdog_s} s")
        self._expect_ok(self._command("VENT", timeout_s=timeout_s,
                                      tries=1 if timeout_s is not None else 2), "VENT")

    # -- pipelined exchange (the control loop) -------------------------------------------------

    @property
    def pipelined(self) -> bool:
        """Whether the board answers a setpoint with the reading (protocol 3's SETR): one
        command a period instead of SET and READ."""
        return self.banner is not None and self.banner.protocol_version >= 3

    @_locked
    def submit(self, pressures_pa: tuple[float, ...] | None) -> None:
        """Write this period's command and return at once: the setpoints (``None``: only a
        READ, in the states that command nothing). Its reply is ``collect``'s. On a protocol-3
        board one SETR line, whose reply carries the reading; on an older board SET and READ
        back to back (both in the board's 64-byte receive buffer, answered in order)."""
        values = None
        if pressures_pa is not None:
            values = check_setpoints(pressures_pa, self.max_pressures_pa)
        self._check_usable()
        if values is None:
            self._send_pipelined("READ", None)
            return
        if not self._armed:
            raise BoardFault("not armed")
        sent = [proto.format_kpa(v) for v in values]
        if self.pipelined:
            self._send_pipelined("SETR " + " ".join(sent), sent)
        else:
            self._send_pipelined("SET " + " ".join(sent), sent)
            self._send_pipelined("READ", None)

    def _send_pipelined(self, payload: str, sent: list[str] | None) -> None:
        if self._transport is None or not self._link_ok:
            raise BoardFault(f"link down ({self._fault})")
        self.counters["commands"] += 1
        self._seq = proto.next_seq(self._seq)
        # A number still pending from 255 commands ago would be ambiguous: it is long lost.
        self._pending = [p for p in self._pending if p.seq != self._seq]
        try:
            self._transport.write(proto.encode_frame(self._seq, payload))
        except _LINK_ERRORS as exc:
            raise self._lose_link(f"write failed: {exc}") from exc
        self._pending.append(_Pending(self._seq, payload.split(" ")[0], sent, self._clock(),
                                      self._rig_now()))

    def _rig_now(self) -> float | None:
        return self.link_clock() if self.link_clock is not None else None

    def collect(self, deadline_s: float) -> BoardReading | None:
        """The replies to what ``submit`` wrote, waiting until ``deadline_s`` (this object's
        clock) at most: the newest reading, or None when none came in time (a reply that comes
        later is still taken by a later call). Raises BoardFault for a refused command or a
        latched fault, and when the link is judged down: two commands in a row unanswered or
        answered corruptly (the synchronous exchange's one retry), or a command unanswered for
        twice ``timeout_s`` (the synchronous exchange's two waits).

        The lock is taken a line at a time, so that the e-stop's vent from another thread
        waits at most one line's read (the transport's short timeout), not the period."""
        reading = None
        with self._lock:
            self._check_usable()
        while True:
            with self._lock:
                if not self._pending:
                    break
                head = self._pending[0]
                words = self._answered.pop(head.seq, None)
                if words is None:
                    if self._next_pipelined_reply(deadline_s, once=True) is None \
                            and self._clock() >= deadline_s:
                        break
                    continue  # filed under its number; take them in order
                self._pending.pop(0)
                got = self._pipelined_reply(head, words)
                if got is not None:
                    reading = got
        with self._lock:
            if self._pending:
                oldest = self._pending[0]
                age = self._clock() - oldest.written_s
                rig_now = self._rig_now()
                if rig_now is not None and oldest.rig_written_s is not None:
                    # On the rig's clock: a board starved with its rig is not late.
                    age = min(age, rig_now - oldest.rig_written_s)
                if age > 2 * self.params.timeout_s:
                    raise self._lose_link(
                        f"no reply to {oldest.command} for {age:.2f} s")
            if self._fault is not None:
                raise BoardFault(self._fault)
        return reading

    def _next_pipelined_reply(self, deadline_s: float, once: bool = False
                              ) -> list[str] | None:
        """Read lines until one is a reply to a pending command, and file it under its
        number; None when nothing more came by the deadline (after one last look at the
        buffer), or with ``once`` after one read that brought no such reply."""
        while True:
            past = self._clock() >= deadline_s
            line = self._readline()
            if line is None:
                if past or once:
                    return None
                continue
            frame = self._frame(line)
            if frame is None:
                if once:
                    return None
                continue  # its command counts as lost when a newer one's reply comes
            if frame.seq == proto.UNSOLICITED_SEQ:
                if frame.words[0] == "ERR":
                    self.last_error = f"board: {' '.join(frame.words)}"
                if once:
                    return None
                continue
            index = next((i for i, p in enumerate(self._pending) if p.seq == frame.seq), None)
            if index is None:
                self.counters["stale_replies"] += 1
                if once:
                    return None
                continue
            # The board answers in order: commands before this one that got no reply lost it
            # (or their command was lost on the way); the newer command stands in for a retry.
            if index and self._count_lost(index):
                del self._pending[:index]
                raise self._lose_link("no reply to two commands in a row")
            del self._pending[:index]
            self._answered[frame.seq] = frame.words
            return frame.words

    def _count_lost(self, n: int) -> bool:
        """Count ``n`` lost replies; True when the link is to be judged down."""
        self.counters["lost_replies"] += n
        self._lost_run += n
        return self._lost_run >= 2

    def _pipelined_reply(self, cmd: _Pending, words: list[str]) -> BoardReading | None:
        if words[:2] == ["ERR", "CRC"]:
            self.last_error = "board saw a corrupted command"
            if self._count_lost(1):
                raise self._lose_link("the board saw two corrupted commands in a row")
            return None
        self._expect_ok(words, cmd.command)
        self._lost_run = 0
        if cmd.command == "SET":
            if words[2:] != cmd.sent:
                self._latch(f"board echoed {words[2:]} for SET {cmd.sent}")
            return None
        if cmd.command not in ("SETR", "READ"):
            return None
        try:
            reply = proto.parse_read_reply(words, self.n_channels)
        except ValueError as exc:
            raise self._lose_link(f"unreadable {cmd.command} reply: {exc}") from exc
        if cmd.sent is not None and [proto.format_kpa(v) for v in reply.setpoints_pa] \
                != cmd.sent:
            self._latch(f"board applied {words[2:2 + self.n_channels]} for SETR {cmd.sent}")
        self.last_board_state = reply.state
        if reply.state == "FAULT":
            self._latch(f"board: {reply.reason}")
        if reply.state == "VENTED":
            self._armed = False
        return BoardReading(reply.setpoints_pa, reply.measured_pa, self._clock())

    def status(self) -> BoardStatus:
        detail = {"kind": "serial", "port": self.port_name, "board_state": self.last_board_state,
                  "channels": self.n_channels, "last_error": self.last_error, **self.counters}
        if self.banner is not None:
            detail["firmware"] = f"{self.banner.name} {self.banner.firmware_version}"
        return BoardStatus(connected=self._link_ok, armed=self._armed and self._link_ok,
                           fault=self._fault, detail=detail)

    @_locked
    def close(self) -> None:
        with contextlib.suppress(BoardFault):
            if self._link_ok and self._transport is not None:
                self.vent()
        self._close_transport()
        self._link_ok = False
        self._armed = False
        self._fault = self._fault or "closed"

    # -- raw access for calibration (softarm board calibrate) ---------------------------------

    @_locked
    def set_pwm(self, duty: tuple[int, ...]) -> None:
        """Drive the regulators with raw PWM duties 0..255, one per channel (calibration only;
        armed; the board's overpressure trip still applies)."""
        duty = tuple(duty)
        if len(duty) != self.n_channels or not all(
                isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= 255 for d in duty):
            raise ValueError(f"PWM duties must be {self.n_channels} integers in [0, 255] (one "
                             f"per channel), got {duty!r}")
        self._check_usable()
        if not self._armed:
            raise BoardFault("not armed")
        self._expect_ok(self._command("PWM " + " ".join(str(d) for d in duty)), "PWM")

    # -- link ---------------------------------------------------------------------------------

    @_locked
    def reconnect(self, timeout_s: float | None = None) -> None:
        """Reopen the port with exponential backoff until it answers the handshake, or raise
        BoardFault after ``timeout_s`` (default ``board_params.reconnect_timeout_s``)."""
        if self._reopen is None:
            raise BoardFault(f"link down ({self._fault}) and no way to reopen it")
        deadline = self._clock() + (timeout_s or self.params.reconnect_timeout_s)
        backoff = 0.05
        while True:
            self._close_transport()
            try:
                self._transport = _long_writes(self._reopen())
                self._link_ok = True
                self._handshake()
                self.counters["reconnects"] += 1
                self._fault = None
                return
            except BoardMismatch:
                # Another board was plugged in: retrying cannot make it this rig's board. Let
                # go of its port (an exclusive lock) for whoever drives it next.
                self._close_transport()
                self._link_ok = False
                raise
            except (BoardFault, *_LINK_ERRORS) as exc:
                self._link_ok = False
                self.last_error = f"reconnect: {exc}"
            if self._clock() + backoff > deadline:
                self._fault = f"link: reconnect failed ({self.last_error})"
                raise BoardFault(self._fault)
            self._sleep(backoff)
            backoff = min(backoff * 2, 1.0)

    def _handshake(self) -> None:
        """Wait for the READY banner (an Uno resets when the port opens); if none comes, ask
        with HELLO (boards that do not reset). Then vent and send each channel's calibration."""
        self._rx.clear()
        self._forget_pipelined()
        self.banner = None
        deadline = self._clock() + self.params.banner_timeout_s
        while self.banner is None and self._clock() < deadline:
            line = self._readline()
            if line is None:
                continue
            with contextlib.suppress(proto.FrameError, ValueError):
                frame = proto.parse_frame(line)
                if frame.seq == proto.UNSOLICITED_SEQ and frame.words[0] == "READY":
                    self.banner = proto.parse_banner(frame.words)
        if self.banner is None:
            self.banner = self._parse_banner(self._command("HELLO"))
        self._check_banner(self.banner)
        self._configure()

    def _configure(self) -> None:
        """Vent and send each channel's CFG. An Uno's reset on open can come late, its READY
        arriving among these replies after the CFG lines it forgot: configure it again then
        (three tries), so that a board is never left on its boot defaults."""
        self._armed = False
        p = self.params
        for _ in range(3):
            seen = self._reboots_seen
            self._expect_ok(self._command("VENT"), "VENT")
            for i in range(self.n_channels):
                words = self._command(
                    f"CFG {i + 1} {proto.format_kpa(self.max_pressures_pa[i])} "
                    f"{p.pwm_zero[i]:.3f} {p.pwm_per_pa[i] * 1e3:.6f} "
                    f"{p.monitor_zero_counts[i]:.3f} {p.monitor_pa_per_count[i] / 1e3:.6f}")
                self._expect_ok(words, "CFG")
            if self._reboots_seen == seen:
                self._configured_at_reboots = seen
                if self._fault == "board: rebooted":
                    self._fault = None  # that reboot is configured away
                return
            self.last_error = "board rebooted during its configuration; configuring it again"
        raise self._lose_link("the board kept rebooting while it was being configured")

    def _check_banner(self, banner: proto.Banner) -> None:
        """Refuse anything but a softarm board of a protocol this host speaks with exactly one
        channel per muscle: a board with fewer channels would leave muscles undriven, one with
        more would hold channels this rig never commands (nor vents by name)."""
        if (banner.name != proto.FIRMWARE_NAME
                or banner.protocol_version not in _SUPPORTED_PROTOCOLS):
            raise self._mismatch(f"not a softarm board (protocol "
                                 f"{'/'.join(map(str, _SUPPORTED_PROTOCOLS))}): {banner}")
        if banner.protocol_version == 1 and banner.channels != 2:
            raise self._mismatch(f"a protocol-1 board must have 2 channels: {banner}")
        if banner.channels != self.n_channels:
            raise self._mismatch(
                f"the board on {self.port_name or 'the port'} has {banner.channels} channels "
                f"but the rig has {self.n_channels} muscles (one channel each): flash firmware "
                f"built with -DN_CHANNELS={self.n_channels} (firmware/README.md) or use a rig "
                f"file with {banner.channels} muscles")

    def _mismatch(self, reason: str) -> BoardMismatch:
        self._lose_link(reason)
        return BoardMismatch(self._fault)

    def _parse_banner(self, words: list[str]) -> proto.Banner:
        try:
            return proto.parse_banner(words)
        except ValueError as exc:
            raise self._lose_link(f"bad HELLO reply: {exc}") from exc

    def _command(self, payload: str, timeout_s: float | None = None,
                 tries: int = 2) -> list[str]:
        """Send one framed command and return the words of its reply (same sequence number).
        One retry on silence or corruption; then the link counts as dead."""
        if self._transport is None or not self._link_ok:
            raise BoardFault(f"link down ({self._fault})")
        self.counters["commands"] += 1
        for attempt in range(tries):
            if attempt:
                self.counters["retries"] += 1
            self._seq = proto.next_seq(self._seq)
            try:
                self._transport.write(proto.encode_frame(self._seq, payload))
            except _LINK_ERRORS as exc:
                raise self._lose_link(f"write failed: {exc}") from exc
            words = self._await_reply(self._seq, timeout_s)
            if words is not None:
                return words
        raise self._lose_link(f"no valid reply to {payload.split(' ')[0]}")

    def _await_reply(self, seq: int, timeout_s: float | None = None) -> list[str] | None:
        deadline = self._clock() + (self.params.timeout_s if timeout_s is None else timeout_s)
        late_lines = 0
        while True:
            past = self._clock() >= deadline
            line = self._readline()
            if line is None:
                # Past the deadline still one look: a host that was itself off the CPU past
                # the deadline finds a reply that came meanwhile waiting in the buffer.
                if past:
                    return None
                continue
            if past:
                late_lines += 1
                if late_lines > 16:  # a board that babbles is not answering
                    return None
            frame = self._frame(line)
            if frame is None:
                continue
            words = frame.words
            if frame.seq == proto.UNSOLICITED_SEQ:
                if words[0] == "ERR":
                    # The board could not even read our frame's number: resend now.
                    self.last_error = f"board: {' '.join(words)}"
                    return None
                continue
            if frame.seq != seq:
                if any(p.seq == frame.seq for p in self._pending):
                    self._answered[frame.seq] = words  # a pipelined command's; collect() has it
                else:
                    self.counters["stale_replies"] += 1
                continue
            if words[:2] == ["ERR", "CRC"]:
                self.last_error = "board saw a corrupted command"
                return None
            return words

    def _frame(self, line: bytes) -> proto.Frame | None:
        """A received line as a frame, or None (a corrupt line, counted). Unsolicited FAULT and
        READY lines latch the host's fault state here."""
        try:
            frame = proto.parse_frame(line)
        except proto.FrameError as exc:
            self.counters["bad_lines"] += 1
            self.last_error = f"bad line from board: {exc}"
            return None
        if frame.seq == proto.UNSOLICITED_SEQ:
            words = frame.words
            if words[0] == "FAULT":
                self._latch(f"board: {' '.join(words[1:])}")
            elif words[0] == "READY":
                # The board rebooted under us (brown-out, reset): it is vented and default.
                self._reboots_seen += 1
                self._latch("board: rebooted")
        return frame

    def _readline(self) -> bytes | None:
        """One complete line, or None when the transport's short timeout passed first."""
        assert self._transport is not None
        try:
            chunk = self._transport.readline()
        except _LINK_ERRORS as exc:
            raise self._lose_link(f"read failed: {exc}") from exc
        if chunk:
            self._rx += chunk
        if len(self._rx) > 4 * proto.MAX_LINE_BYTES and b"\n" not in self._rx:
            self._rx.clear()
            self.counters["bad_lines"] += 1
        if b"\n" not in self._rx:
            return None
        line, _, rest = bytes(self._rx).partition(b"\n")
        self._rx[:] = rest
        return line

    def _expect_ok(self, words: list[str], command: str) -> None:
        if words[:2] == ["OK", command]:
            return
        text = " ".join(words)
        self.last_error = f"board refused {command}: {text}"
        if words[:2] == ["ERR", "STATE"]:
            detail = words[2] if len(words) > 2 else ""
            if detail.startswith("FAULT-"):
                self._latch(f"board: {detail[6:]}")
                raise BoardFault(self._fault)
            self._armed = False
            raise BoardFault(f"not armed (board {detail.lower() or 'refused'})")
        raise BoardFault(self.last_error)

    def _latch(self, reason: str) -> None:
        self._fault = reason
        self._armed = False

    def _forget_pipelined(self) -> None:
        self._pending.clear()
        self._answered.clear()
        self._lost_run = 0

    def _lose_link(self, reason: str) -> BoardFault:
        self._forget_pipelined()
        self._link_ok = False
        self._armed = False
        self._fault = f"link: {reason}"
        self.last_error = reason
        return BoardFault(self._fault)

    def _check_usable(self) -> None:
        if not self._link_ok:
            raise BoardFault(f"link down ({self._fault})")
        if self._fault is not None:
            raise BoardFault(self._fault)

    def _close_transport(self) -> None:
        transport, self._transport = self._transport, None
        close = getattr(transport, "close", None)
        if close is not None:
            with contextlib.suppress(*_LINK_ERRORS):
                close()


def _long_writes(transport: Transport) -> Transport:
    """A pyserial port with the write bound above (_WRITE_TIMEOUT_S), at least its own."""
    current = getattr(transport, "write_timeout", None)
    if current is not None and current < _WRITE_TIMEOUT_S:
        transport.write_timeout = _WRITE_TIMEOUT_S  # type: ignore[attr-defined]
    return transport


def probe_ports(board_params: BoardParams, candidates: Iterable[str] | None = None, *,
                channels: int = 2) -> str:
    """The first serial port whose device answers with the banner of a softarm board with
    ``channels`` channels. ``candidates`` default to the system's ports, USB CDC (ttyACM) and
    USB serial (ttyUSB) first; a board with another channel count is listed among those tried,
    with the reason."""
    if candidates is None:
        from serial.tools import list_ports

        names = [p.device for p in list_ports.comports()]
        names.sort(key=lambda n: (0 if "ACM" in n else 1 if "USB" in n else 2, n))
    else:
        names = list(candidates)
    tried = []
    for name in names:
        try:
            board = SerialBoard(open_serial(name, board_params), board_params,
                                (1.0,) * channels, port_name=name)
        except (BoardFault, ValueError, *_LINK_ERRORS) as exc:
            tried.append(f"{name} ({exc})")
            continue
        board.close()
        return name
    raise BoardFault("no softarm board found" + (f"; tried {', '.join(tried)}" if tried
                                                 else " (no serial ports)"))


def open_board(rig: RigParams) -> PressureBoard:
    """The hardware rig's board: a SerialBoard on ``rig.board.port`` (probing when empty), one
    channel per muscle, each channel's limit the smaller of its muscle's and the regulator's
    maximum."""
    if rig.board.kind != "serial":
        raise ValueError(f"open_board needs board.kind = 'serial', got {rig.board.kind!r} "
                         "(the sim rig builds SimBoard around its plant)")
    return SerialBoard.open(rig.board.port or None, rig.board, rig.max_pressures_pa)
