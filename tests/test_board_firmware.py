"""The real sketch, compiled for the Uno and run under simavr, against the real driver.

Skipped unless the tools are installed (apt: arduino-builder arduino-core-avr simavr
libsimavr-dev, and gcc). simavr's UART is a pty (/tmp/simavr-uart0); its clock runs faster than
the wall clock, so the firmware's watchdog trips early in wall-clock terms, never late.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import pytest
import serial
from board_contract import BoardContract, BoardKit

from core.devices import protocol as proto
from core.devices.emulator import BoardEmulator
from core.devices.serial_board import SerialBoard
from core.params import BoardParams

ROOT = Path(__file__).resolve().parent.parent
TOOLS = ("arduino-builder", "gcc", "simavr")
HAVE_TOOLS = all(shutil.which(t) for t in TOOLS) and Path("/usr/include/simavr/parts").is_dir()
pytestmark = pytest.mark.skipif(not HAVE_TOOLS, reason="needs arduino-builder, simavr, gcc")
LINK = "/tmp/simavr-uart0"
PARAMS = BoardParams(kind="serial", timeout_s=1.0, watchdog_s=1.0, banner_timeout_s=0.3)


@pytest.fixture(scope="session")
def firmware_build(tmp_path_factory):
    out = tmp_path_factory.mktemp("firmware")
    result = subprocess.run([str(ROOT / "firmware/sim/build.sh"), str(out)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    return out / "sketch" / "softarm_board.ino.elf", out / "harness"


@pytest.fixture
def simavr(firmware_build):
    elf, harness = firmware_build
    proc = subprocess.Popen([str(harness), str(elf)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 10
        for line in proc.stdout:
            if "now points to" in line or time.monotonic() > deadline:
                break
        time.sleep(0.1)  # let the boot banner go out before the host opens (and flushes)
        yield LINK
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
        board = SerialBoard.open(simavr, PARAMS, (30e3, 30e3))
        yield BoardKit(board, lambda: wait_for_unsolicited(board))
        board.close()


# Inputs whose replies must be byte-identical from the sketch and from the Python emulator.
SCRIPT = [
    b"garbage\n",
    proto.encode_frame(1, "SET 5 5"),
    proto.encode_frame(2, "HELLO"),
    proto.encode_frame(3, "ARM 5000"),
    proto.encode_frame(4, "SET 12.5 3"),
    proto.encode_frame(5, "SET 30.001 0"),
    proto.encode_frame(6, "SET nan 0"),
    proto.encode_frame(7, "SET 1e3 0"),
    proto.encode_frame(8, "SET 1 2 3"),
    proto.encode_frame(9, "FLY 1"),
    proto.encode_frame(10, "READ")[:-3] + b"00\n",
    b"#0b READ*00\n",
    b"#0C  READ*" + f"{proto.crc8(b'0C  READ'):02X}".encode() + b"\n",
    b"\x01\x02\xff\n",
    b"#" + b"A" * 120 + b"\n",
    proto.encode_frame(13, "PWM 100 256"),
    proto.encode_frame(14, "PWM 100 0"),
    proto.encode_frame(15, "CFG 1 10 0 8.5 0 0.048876"),
    proto.encode_frame(16, "VENT"),
    proto.encode_frame(17, "SET 1 1"),
    proto.encode_frame(18, "CFG 1 10 0 8.5 0 0.048876"),
    proto.encode_frame(19, "CFG 2 30 10 8.5 0 0.05"),
    proto.encode_frame(20, "CFG 3 30 0 8.5 0 0.05"),
    proto.encode_frame(21, "ARM 10"),
    proto.encode_frame(22, "ARM 5000"),
    proto.encode_frame(23, "SET 10.001 0"),
    proto.encode_frame(24, "SET 10 0.5"),
]


def test_the_sketch_answers_exactly_like_the_emulator(simavr):
    emulator = BoardEmulator()
    emulator.boot(0.0)
    expected = [emulator.feed(line, 0.001 * i) for i, line in enumerate(SCRIPT)]
    with serial.Serial(simavr, 115200, timeout=0.05) as port:
        for line, want in zip(SCRIPT, expected, strict=True):
            port.write(line)
            got = b""
            deadline = time.monotonic() + 2.0
            while got.count(b"\n") < len(want) and time.monotonic() < deadline:
                got += port.read(256)
            assert got == b"".join(want), f"for {line!r}"
