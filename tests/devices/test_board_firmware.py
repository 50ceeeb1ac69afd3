"""The real sketch, compiled for the Uno and the Mega and run under simavr, against the real
driver.

Built for the Uno as the default two-channel sketch, a four-channel one (``-DN_CHANNELS=4``)
and a six-channel one (the Uno's whole pin table), and for the Mega 2560 at eight channels (its
whole pin table, the protocol's most). Each build passes the board contract and answers a
script of lines byte for byte like the Python emulator of the same channel count.

Skipped unless the tools are installed (apt: arduino-builder arduino-core-avr simavr
libsimavr-dev, and gcc). simavr's UART is a pty; the tests open the pty the harness reports, not
simavr's fixed symlink /tmp/simavr-uart0, which another run on the same machine may repoint. The
harness paces the simulated clock so it is never ahead of the wall clock (unpaced it ran 5.6x
fast, and the script's 5 s watchdog tripped on a loaded CI box); a busy machine can only make
the firmware's watchdog trip late, never early.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import serial

from core.devices import protocol as proto
from core.devices.emulator import BoardEmulator, EmulatorConfig
from core.devices.serial_board import SerialBoard
from core.params import BoardParams
from tests.helpers.board_contract import BoardContract, BoardKit

ROOT = Path(__file__).resolve().parents[2]
TOOLS = ("arduino-builder", "gcc", "simavr")
HAVE_TOOLS = all(shutil.which(t) for t in TOOLS) and Path("/usr/include/simavr/parts").is_dir()
pytestmark = pytest.mark.skipif(not HAVE_TOOLS, reason="needs arduino-builder, simavr, gcc")
PARAMS = BoardParams(kind="serial", timeout_s=1.0, watchdog_s=1.0, banner_timeout_s=0.3)
# (board, channels) built: the default sketch, a two-section arm's, the Uno's most, the Mega's.
BUILDS = [("uno", 2), ("uno", 4), pytest.param(("uno", 6), marks=pytest.mark.slow),
          pytest.param(("mega", 8), marks=pytest.mark.slow)]
MCU = {"uno": "atmega328p", "mega": "atmega2560"}


@pytest.fixture(scope="session")
def firmware_builds(tmp_path_factory):
    """(board, N) -> (elf, harness): each build once per session, in its own directory
    (arduino-builder reuses what it finds in a build directory)."""
    root = tmp_path_factory.mktemp("firmware")
    built: dict[tuple[str, int], tuple[Path, Path]] = {}

    def build(board: str, n: int) -> tuple[Path, Path]:
        if (board, n) not in built:
            out = root / f"{board}{n}"
            result = subprocess.run([str(ROOT / "firmware/sim/build.sh"), str(out), str(n),
                                     board], capture_output=True, text=True, timeout=180)
            assert result.returncode == 0, result.stdout + result.stderr
            built[board, n] = (out / "sketch" / "softarm_board.ino.elf", out / "harness")
        return built[board, n]

    return build


@pytest.fixture(params=BUILDS, ids=lambda b: f"{b[0]}-{b[1]}ch")
def simavr(request, firmware_builds):
    board, n = request.param
    elf, harness = firmware_builds(board, n)
    proc = subprocess.Popen([str(harness), str(elf), MCU[board]], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 10
        pty = None
        for line in proc.stdout:
            # "uart_pty_connect: /tmp/simavr-uart0 now points to /dev/pts/N"
            found = re.search(r"now points to (\S+)", line)
            if found or time.monotonic() > deadline:
                pty = found.group(1) if found else None
                break
        assert pty, "the simavr harness did not report its pty"
        time.sleep(0.1)  # let the boot banner go out before the host opens (and flushes)
        yield pty, n
    finally:
        proc.terminate()
        proc.wait(timeout=5)


def wait_for_unsolicited(board: SerialBoard, timeout_s: float = 10.0) -> None:
    """Stay silent until the board speaks on its own (its watchdog's FAULT notice)."""
    port = board._transport
    deadline = time.monotonic() + timeout_s
    while port.in_waiting == 0 and time.monotonic() < deadline:
        time.sleep(0.02)


class TestFirmwareUnderSimavr(BoardContract):
    @pytest.fixture
    def kit(self, simavr):
        link, n = simavr
        board = SerialBoard.open(link, PARAMS, (30e3,) * n)
        yield BoardKit(board, lambda: wait_for_unsolicited(board), n)
        board.close()


def script(n: int) -> list[bytes]:
    """Lines whose replies must be byte-identical from the sketch and from the Python emulator,
    for a board of ``n`` channels: garbage, bad CRCs, line-length edges, arity, range and state
    errors per channel, CFG rules, and READ replies as long as the channel count makes them."""
    seq = iter(range(1, 256))

    def f(payload: str) -> bytes:
        return proto.encode_frame(next(seq), payload)

    def vec(*values: str) -> str:
        return " ".join(values)

    ones = ["1"] * n
    lines = [
        b"garbage\n",
        f("SET " + vec(*["5"] * n)),
        f("HELLO"),
        f("READ"),
        f("ARM 5000"),
        f("SET " + vec(*[f"{12.5 - k:.1f}" for k in range(n)])),
        f("READ"),
        f("SET " + vec("30.001", *["0"] * (n - 1))),
        f("SET " + vec(*["0"] * (n - 1), "30.001")),
        f("SET " + vec("nan", *["0"] * (n - 1))),
        f("SET " + vec("1e3", *["0"] * (n - 1))),
        f("SET " + vec(*ones, "3")),
        f(("SET " + vec(*ones[1:])).strip()),
        f("FLY 1"),
        f("READ")[:-3] + b"00\n",
        b"#0b READ*00\n",
        b"#0C  READ*" + f"{proto.crc8(b'0C  READ'):02X}".encode() + b"\n",
        b"\x01\x02\xff\n",
        # An executed command amid the refusals, which do not feed the watchdog: the run of
        # refusals from the READ above to the PWM below is otherwise a long unfed stretch.
        f("HELLO"),
        b"#" + b"A" * 250 + b"\n",
        # One byte over the limit, and exactly at it (a frame shape with a wrong CRC).
        b"#10 " + b"B" * (proto.MAX_LINE_BYTES - 6) + b"*00\n",
        b"#11 " + b"B" * (proto.MAX_LINE_BYTES - 7) + b"*00\n",
        b"#12 " + b"B" * (proto.MAX_LINE_BYTES - 7) + b"*00\r\n",
        f("FLY" + " 1" * proto.max_words(n)),
        f("PWM " + vec(*["100"] * (n - 1), "256")),
        f("PWM " + vec(*[str(100 + 10 * k) for k in range(n)])),
        f("READ"),
        f("CFG 1 10 0 8.5 0 0.048876"),
        f("VENT"),
        f("SET " + vec(*ones)),
        f("CFG 1 10 0 8.5 0 0.048876"),
        f(f"CFG {n} 30 10 8.5 0 0.05"),  # PWM 265 at the maximum
        f(f"CFG {n} 20 0 0.25 0 0.05"),  # PWM 255 would stand for 1020 kPa
        f(f"CFG {n} 20 0 8.5 0 1"),  # the monitor's full scale 1023 kPa
        f(f"CFG {n + 1} 30 0 8.5 0 0.05"),
        f("CFG 01 30 0 8.5 0 0.05"),
        # Monitors zeroed at 1023 counts: the ADC's 0 reads as -50 kPa, the longest numbers.
        *[f(f"CFG {k} 30 0 8.5 1023 0.048876") for k in range(2, n + 1)],
        f("READ"),
        f("ARM 10"),
        f("ARM 5000"),
        f("SET " + vec("10.001", *["0"] * (n - 1))),
        f("SET " + vec("10", *["0.5"] * (n - 1))),
        f("READ"),
        # Protocol 3's SETR: a SET answered with READ's fields, refused as SET is.
        f("SETR " + vec("9.5", *["0.25"] * (n - 1))),
        f("SETR " + vec("10.001", *["0"] * (n - 1))),
        f("SETR " + vec(*ones[1:])) if n > 1 else f("SETR"),
        f("VENT"),
        f("SETR " + vec(*ones)),
        f("READ"),
    ]
    return lines


def without_uptime(replies: bytes) -> list[list[str]]:
    """The replies' words, the READ uptime left out (simavr's clock is not the emulator's)."""
    out = []
    for line in replies.splitlines(keepends=True):
        words = proto.parse_frame(line).words
        out.append(words[:-1] if words[:2] in (["OK", "READ"], ["OK", "SETR"]) else words)
    return out


def test_the_sketch_answers_exactly_like_the_emulator(simavr):
    link, n = simavr
    emulator = BoardEmulator(EmulatorConfig(n_channels=n, monitor_noise_counts=0.0))
    emulator.boot(0.0)
    lines = script(n)
    expected = [b"".join(emulator.feed(line, 0.001 * i)) for i, line in enumerate(lines)]
    reads = 0
    with serial.Serial(link, 115200, timeout=0.05) as port:
        for line, want in zip(lines, expected, strict=True):
            port.write(line)
            got = b""
            # Generous: the reply ends the wait, and on a loaded box simavr has been seen to
            # take over 2 s, after which the late reply was read as the next line's answer
            # ("ERR ARG watchdog" where "ERR ARG duty" was due).
            deadline = time.monotonic() + 10.0
            while got.count(b"\n") < want.count(b"\n") and time.monotonic() < deadline:
                got += port.read(256)
            if b" OK READ " in want or b" OK SETR " in want:
                # Everything but the uptime (and so the CRC) byte for byte.
                assert without_uptime(got) == without_uptime(want), f"for {line!r}"
                reads += 1
            else:
                assert got == want, f"for {line!r}"
    assert reads == 7
    # The last READ: setpoints and monitors, n of each, vented by the VENT before it.
    words = without_uptime(want)[0]
    assert len(words) == 2 + 2 * n + 2 and words[-2:] == ["VENTED", "-"]


def test_the_simulated_clock_is_never_ahead_of_the_wall_clock(simavr):
    """The sketch's uptime may lag real time on a loaded machine but never lead it: unpaced,
    simavr ran 5.6x fast and a 5 s watchdog tripped in a second of a slow CI run."""
    link, _ = simavr

    def uptime_ms(port: serial.Serial, seq: int) -> int:
        port.reset_input_buffer()
        port.write(proto.encode_frame(seq, "READ"))
        got, deadline = b"", time.monotonic() + 10.0

        def whole_reply() -> bytes | None:
            # Only a line that has arrived whole (its newline read): on a loaded box the reply
            # can be half-read when " OK READ " is already in the buffer (seen in CI).
            return next((x for x in got.splitlines(keepends=True)
                         if b" OK READ " in x and x.endswith(b"\n")), None)

        while whole_reply() is None and time.monotonic() < deadline:
            got += port.read(256)
        line = whole_reply()
        assert line is not None, f"no whole READ reply in 10 s: {got!r}"
        return int(proto.parse_frame(line).words[-1])

    with serial.Serial(link, 115200, timeout=0.05) as port:
        wall0 = time.monotonic()
        first = uptime_ms(port, 1)
        time.sleep(1.0)
        second = uptime_ms(port, 2)
        wall_ms = (time.monotonic() - wall0) * 1000.0
    # Both READs fall inside the wall interval. The harness keeps the simulated clock from
    # getting ahead of the wall clock since its start, not from catching up: a sketch that was
    # behind at the first READ (a loaded box: 15 ms, once in CI) may gain on the wall between
    # the two. So 5 % of slack, plus the 1 ms uptime resolution; the unpaced harness ran 5.6x.
    assert 0 < second - first <= 1.05 * wall_ms + 5.0, (second - first, wall_ms)
