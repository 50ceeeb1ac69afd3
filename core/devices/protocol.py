"""The pressure board's line protocol (docs/protocol.md): framing and parsing, pure functions.

Shared by the host driver (serial_board.py) and the firmware emulator (emulator.py); the Arduino
sketch (firmware/softarm_board/softarm_board.ino) implements the same rules in C.

A frame is one ASCII line::

    #SS PAYLOAD*CC\\n

``SS`` is the sequence number (two hex digits; the host counts 01..FF and wraps, skipping 00,
which the board uses for unsolicited lines such as the READY banner). ``CC`` is the CRC-8
(polynomial 0x07, init 0, the SMBus CRC) of every byte between ``#`` and ``*``, as two hex
digits. Pressures travel in kPa with at most three decimals (1 Pa resolution); everything inside
the host is Pa.

A board has N channels (1..MAX_CHANNELS, fixed when the firmware is compiled; it says how many in
its banner). Commands and replies carry one value per channel, channel 1 first.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

__all__ = [
    "PROTOCOL_VERSION",
    "FIRMWARE_NAME",
    "FIRMWARE_VERSION",
    "MAX_LINE_BYTES",
    "MAX_CHANNELS",
    "MAX_SCALE_KPA",
    "max_words",
    "read_reply_bytes",
    "UNSOLICITED_SEQ",
    "ERROR_CODES",
    "STATES",
    "FrameError",
    "Frame",
    "crc8",
    "encode_frame",
    "parse_frame",
    "next_seq",
    "parse_decimal",
    "format_kpa",
    "kpa_to_pa",
    "ReadReply",
    "parse_read_reply",
    "Banner",
    "parse_banner",
]

# Version 3 (firmware 3.0.0): SETR, a SET whose reply is the READ line, so that a control
# period is one command on the wire instead of two (issue 22). Everything else is version 2's,
# and the host drives a version-2 board with SET and READ. Version 2 (firmware 2.0.0): N
# channels and 200-byte lines. Version 1 was the two-channel board with 80-byte lines; its
# frames are version 2's for N = 2, so the host still accepts a version-1 board that says it
# has two channels.
PROTOCOL_VERSION = 3
FIRMWARE_NAME = "softarm-board"
FIRMWARE_VERSION = "3.0.0"
# The most channels a board may have (core.params.MAX_MUSCLES: one channel per muscle).
MAX_CHANNELS = 8
# The most kPa a channel's full PWM range (255) or its monitor's full scale (1023 counts) may
# stand for (CFG refuses more): it keeps every number in a READ reply within 9 characters
# ("-1000.000"), so that the longest reply, for 8 channels, fits the line (read_reply_bytes).
MAX_SCALE_KPA = 1000.0
# Longest line either side may send, without the newline; longer input is discarded whole.
MAX_LINE_BYTES = 200
UNSOLICITED_SEQ = 0
ERROR_CODES = ("FRAME", "CRC", "CMD", "ARG", "RANGE", "STATE")
STATES = ("VENTED", "ARMED", "FAULT")

_DECIMAL = re.compile(r"-?[0-9]{1,6}(\.[0-9]{1,6})?")


class FrameError(ValueError):
    """A line that is not a valid frame. ``code`` is the protocol's error code (FRAME or CRC),
    ``text`` one hyphenated word (it goes on the wire in the ERR reply); ``seq`` is the sequence
    number when it could be read, else None."""

    def __init__(self, code: str, text: str, seq: int | None = None) -> None:
        super().__init__(f"{code}: {text}")
        self.code = code
        self.text = text
        self.seq = seq


@dataclass(frozen=True)
class Frame:
    seq: int
    payload: str

    @property
    def words(self) -> list[str]:
        return self.payload.split(" ")


def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8 = _crc8_table()


def crc8(data: bytes) -> int:
    """CRC-8/SMBus (poly 0x07, init 0, no reflection, no xorout); crc8(b"123456789") == 0xF4."""
    crc = 0
    for b in data:
        crc = _CRC8[crc ^ b]
    return crc


def encode_frame(seq: int, payload: str) -> bytes:
    """``#SS PAYLOAD*CC\\n`` for a payload of printable ASCII without ``#``, ``*`` or newline."""
    if not 0 <= seq <= 0xFF:
        raise ValueError(f"sequence number {seq} outside 0..255")
    body = f"{seq:02X} {payload}".encode("ascii")
    if any(b < 0x20 or b > 0x7E or b in (0x23, 0x2A) for b in body):
        raise ValueError(f"payload {payload!r} holds a byte the protocol forbids")
    if len(body) + 4 > MAX_LINE_BYTES:  # "#" body "*CC"
        raise ValueError(f"frame for {payload!r} exceeds {MAX_LINE_BYTES} bytes")
    return b"#" + body + b"*" + f"{crc8(body):02X}".encode("ascii") + b"\n"


def parse_frame(line: bytes) -> Frame:
    """Check and split one received line (with or without its ``\\n`` / ``\\r\\n``).

    Raises FrameError("FRAME", ...) for anything not shaped like a frame and FrameError("CRC", ...)
    when the checksum disagrees; never returns a frame it cannot trust.
    """
    line = line.rstrip(b"\r\n")
    if len(line) > MAX_LINE_BYTES:
        raise FrameError("FRAME", "too-long")
    if any(b < 0x20 or b > 0x7E for b in line):
        raise FrameError("FRAME", "non-printable")
    if len(line) < 8 or line[:1] != b"#" or line[-3:-2] != b"*" or line[3:4] != b" ":
        raise FrameError("FRAME", "shape")
    seq_text, crc_text = line[1:3], line[-2:]
    if not _is_hex2(seq_text):
        raise FrameError("FRAME", "bad-seq")
    seq = int(seq_text, 16)
    if not _is_hex2(crc_text):
        raise FrameError("FRAME", "bad-crc-field", seq)
    body = line[1:-3]
    if b"#" in body or b"*" in body:
        raise FrameError("FRAME", "stray-marker", seq)
    if crc8(body) != int(crc_text, 16):
        raise FrameError("CRC", "mismatch", seq)
    payload = body[3:].decode("ascii")
    if not payload or payload.startswith(" ") or payload.endswith(" ") or "  " in payload:
        raise FrameError("FRAME", "empty-word", seq)
    return Frame(seq, payload)


def _is_hex2(text: bytes) -> bool:
    # Upper case only: accepting both would let a case flip (one bit, 0x20) pass the CRC.
    return len(text) == 2 and all(c in b"0123456789ABCDEF" for c in text)


def max_words(channels: int) -> int:
    """Words a command may have on a board of ``channels`` channels (the command word included);
    a longer payload is refused ``ERR ARG too-many`` before the command is looked at. Eight, as
    in version 1, or where that is more, the command word, one per channel and one over (so that
    a SET one value too long is still answered ``want-N``)."""
    return max(8, channels + 2)


def read_reply_bytes(channels: int) -> int:
    """The longest READ reply frame for ``channels`` channels, newline excluded: ``#SS OK READ``,
    N setpoints of at most 8 characters (``1000.000``), N measurements of at most 9
    (``-1000.000``), ``VENTED``, the longest reason (``overpressure8``), a 32-bit uptime in ms
    (10 digits, the Uno's millis() wraps there), ``*CC``; single spaces between words. A SETR
    reply is as long: ``SETR`` has READ's four letters."""
    return 11 + channels * (1 + 8) + channels * (1 + 9) + 7 + 14 + 11 + 3


def next_seq(seq: int) -> int:
    """The host's next sequence number: 1..255, wrapping, never 0 (reserved for the board)."""
    return seq % 255 + 1


def parse_decimal(token: str) -> float:
    """A protocol number: optional minus, 1-6 digits, optional point and 1-6 digits. No
    exponents, no nan/inf, no plus sign; ValueError otherwise."""
    if not _DECIMAL.fullmatch(token):
        raise ValueError(f"not a protocol number: {token!r}")
    return float(token)


def format_kpa(pressure_pa: float) -> str:
    """Pa -> the wire's kPa text, rounded *down* to whole Pa so that no value grows in transit."""
    if not math.isfinite(pressure_pa):
        raise ValueError(f"pressure {pressure_pa!r} is not finite")
    pa = math.floor(pressure_pa + 1e-9)
    sign = "-" if pa < 0 else ""
    pa = abs(pa)
    return f"{sign}{pa // 1000}.{pa % 1000:03d}"


def kpa_to_pa(token: str) -> float:
    return parse_decimal(token) * 1e3


@dataclass(frozen=True)
class ReadReply:
    """``OK READ sp1 .. spN m1 .. mN STATE REASON UPTIME_MS``, in SI units."""

    setpoints_pa: tuple[float, ...]
    measured_pa: tuple[float, ...]
    state: str
    reason: str
    uptime_ms: int


def parse_read_reply(words: list[str], channels: int | None = None) -> ReadReply:
    """The words of a READ reply (or of a SETR reply, which carries the same fields) -> SI
    units. With ``channels`` the reply must carry exactly that many channels; without, the
    count follows from the length (2N + 5 words)."""
    n, odd = divmod(len(words) - 5, 2)
    if words[:1] != ["OK"] or words[1:2] not in (["READ"], ["SETR"]) or odd \
            or not 1 <= n <= MAX_CHANNELS:
        raise ValueError(f"not a READ reply: {' '.join(words)!r}")
    if channels is not None and n != channels:
        raise ValueError(f"READ reply for {n} channels from a {channels}-channel board")
    sp = tuple(kpa_to_pa(w) for w in words[2:2 + n])
    meas = tuple(kpa_to_pa(w) for w in words[2 + n:2 + 2 * n])
    state, reason, uptime = words[2 + 2 * n:]
    if state not in STATES:
        raise ValueError(f"unknown board state {state!r}")
    if not uptime.isdigit():
        raise ValueError(f"bad uptime {uptime!r}")
    return ReadReply(sp, meas, state, reason, int(uptime))


@dataclass(frozen=True)
class Banner:
    """``READY softarm-board FW_VERSION PROTO CHANNELS`` (unsolicited at boot, seq 00), also the
    body of the ``OK HELLO ...`` reply."""

    name: str
    firmware_version: str
    protocol_version: int
    channels: int


def parse_banner(words: list[str]) -> Banner:
    if words[:1] == ["READY"]:
        rest = words[1:]
    elif words[:2] == ["OK", "HELLO"]:
        rest = words[2:]
    else:
        raise ValueError(f"not a banner: {' '.join(words)!r}")
    if (len(rest) != 4 or not rest[2].isdigit() or not rest[3].isdigit()
            or len(rest[2]) > 3 or len(rest[3]) > 3):
        raise ValueError(f"malformed banner: {' '.join(words)!r}")
    return Banner(rest[0], rest[1], int(rest[2]), int(rest[3]))
