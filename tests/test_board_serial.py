"""The serial board driver: exact bytes on a scripted transport, and the whole path against the
firmware emulator on a real pseudo-terminal (pyserial on one side, the emulator on the other)."""

from __future__ import annotations

import math
import time

import pytest
import serial
from board_fakes import FakeClock, ScriptedTransport, frame

from core.devices import protocol as proto
from core.devices.base import BoardFault
from core.devices.emulator import BoardEmulator, EmulatorConfig, PtyBoardEmulator
from core.devices.serial_board import SerialBoard, open_board, probe_ports
from core.params import BoardParams, RigParams

MAX = (30e3, 30e3)
BANNER = frame(0, "READY softarm-board 1.0.0 1 2")
CFG1 = b"#02 CFG 1 30.000 0.000 8.500000 0.000 0.048876*55\n"
CFG2 = b"#03 CFG 2 30.000 0.000 8.500000 0.000 0.048876*CD\n"


def handshake_script() -> list[tuple[bytes | None, bytes]]:
    return [
        (None, BANNER),
        (b"#01 VENT*72\n", frame(1, "OK VENT")),
        (CFG1, frame(2, "OK CFG 1 30.000 0.000 8.500000 0.000 0.048876")),
        (CFG2, frame(3, "OK CFG 2 30.000 0.000 8.500000 0.000 0.048876")),
    ]


def scripted_board(script, **params) -> tuple[SerialBoard, ScriptedTransport]:
    transport = ScriptedTransport(script)
    clock = FakeClock()
    board = SerialBoard(transport, BoardParams(kind="serial", **params), MAX,
                        clock=clock, sleep=clock.sleep)
    return board, transport


# -- exact bytes (scripted transport) ---------------------------------------------------------

def test_the_driver_sends_exactly_these_bytes_for_arm_and_set():
    board, transport = scripted_board(handshake_script() + [
        (b"#04 ARM 500*2E\n", frame(4, "OK ARM 500")),
        (b"#05 SET 12.500 0.000*25\n", frame(5, "OK SET 12.500 0.000")),
    ])
    board.arm()
    board.set_pressures((12500.0, 0.0))
    transport.assert_done()
    assert board.status().armed and board.status().fault is None


def test_set_rounds_down_to_whole_pa_never_up():
    board, transport = scripted_board(handshake_script() + [
        (frame(4, "ARM 500"), frame(4, "OK ARM 500")),
        (frame(5, "SET 29.999 0.001"), frame(5, "OK SET 29.999 0.001")),
    ])
    board.arm()
    board.set_pressures((29999.9999, 1.9))
    transport.assert_done()


def test_without_a_banner_the_driver_asks_hello():
    script = handshake_script()[1:]
    script = [(frame(1, "HELLO"), frame(1, "OK HELLO softarm-board 1.0.0 1 2"))] + [
        (frame(seq + 1, proto.parse_frame(w).payload), frame(seq + 1, proto.parse_frame(r).payload))
        for seq, (w, r) in enumerate(script, start=1)
    ]
    board, transport = scripted_board(script)
    transport.assert_done()
    assert board.banner.firmware_version == "1.0.0"


def test_a_silent_board_is_a_dead_link_after_one_retry():
    board, transport = scripted_board(handshake_script() + [
        (frame(4, "ARM 500"), b""),
        (frame(5, "ARM 500"), b""),
    ])
    with pytest.raises(BoardFault, match="no valid reply"):
        board.arm()
    transport.assert_done()
    status = board.status()
    assert not status.connected and not status.armed and "link" in status.fault
    with pytest.raises(BoardFault, match="link down"):
        board.read()


def test_a_board_refusing_the_set_is_a_fault_not_a_silent_success():
    board, transport = scripted_board(handshake_script() + [
        (frame(4, "ARM 500"), frame(4, "OK ARM 500")),
        (frame(5, "SET 1.000 1.000"), frame(5, "ERR STATE FAULT-watchdog")),
    ])
    board.arm()
    with pytest.raises(BoardFault, match="watchdog"):
        board.set_pressures((1000.0, 1000.0))
    assert board.status().fault == "board: watchdog" and not board.status().armed


def test_a_board_echoing_other_setpoints_latches_a_fault():
    board, _ = scripted_board(handshake_script() + [
        (frame(4, "ARM 500"), frame(4, "OK ARM 500")),
        (frame(5, "SET 1.000 1.000"), frame(5, "OK SET 1.000 9.000")),
    ])
    board.arm()
    with pytest.raises(BoardFault, match="echoed"):
        board.set_pressures((1000.0, 1000.0))
    assert not board.status().armed


def test_a_wrong_firmware_is_refused():
    transport = ScriptedTransport([(None, frame(0, "READY other-board 2.0 1 2"))])
    with pytest.raises(BoardFault, match="not a softarm board"):
        SerialBoard(transport, BoardParams(kind="serial"), MAX)
    assert transport.closed


def test_a_calibration_that_cannot_reach_the_maximum_is_refused():
    with pytest.raises(ValueError, match="PWM"):
        SerialBoard(ScriptedTransport([]), BoardParams(kind="serial", pwm_zero=(20.0, 0.0)), MAX,
                    handshake=False)


@pytest.mark.parametrize("bad", [(30001.0, 0.0), (-1.0, 0.0), (math.nan, 0.0), (0.0, math.inf),
                                 (1.0, 2.0, 3.0)])
def test_out_of_range_is_refused_before_anything_is_sent(bad):
    board, transport = scripted_board(handshake_script() + [
        (frame(4, "ARM 500"), frame(4, "OK ARM 500"))])
    board.arm()
    sent = len(transport.written)
    with pytest.raises(ValueError):
        board.set_pressures(bad)
    assert len(transport.written) == sent


# -- against the emulator on a pseudo-terminal --------------------------------------------------

PTY_PARAMS = dict(kind="serial", timeout_s=0.2, watchdog_s=1.0, banner_timeout_s=1.0,
                  reconnect_timeout_s=1.0)


@pytest.fixture
def emu(tmp_path):
    emulator = BoardEmulator(EmulatorConfig(time_constant_s=0.03, slew_rate_kpa_s=1000.0, seed=1))
    with PtyBoardEmulator(emulator, link_path=tmp_path / "ttyBOARD") as pty:
        yield pty


def open_on(emu, **overrides) -> SerialBoard:
    return SerialBoard.open(emu.path, BoardParams(**{**PTY_PARAMS, **overrides}), MAX)


@pytest.fixture
def board(emu):
    b = open_on(emu)
    yield b
    b.close()


def test_normal_exchange(board, emu):
    assert board.banner.name == "softarm-board" and emu.boots == 2  # booted, reset on open
    board.arm()
    board.set_pressures((12500.0, 3000.0))
    time.sleep(0.3)
    reading = board.read()
    assert reading.setpoints_pa == (12500.0, 3000.0)
    assert reading.measured_pa == pytest.approx((12500.0, 3000.0), abs=150.0)
    assert emu.emulator.channels[0].pwm == round(12.5 * 8.5)
    assert board.status().detail["board_state"] == "ARMED"


def test_garbage_from_the_board_is_skipped(board, emu):
    board.arm()
    emu.inject(b"\x00\xff\x7fnoise\r\n#zz not a frame*00\n" + frame(0x55, "OK READ stale") + b"\n")
    board.set_pressures((1000.0, 2000.0))
    assert board.read().setpoints_pa == (1000.0, 2000.0)
    assert board.counters["bad_lines"] >= 2


def test_a_partial_line_from_the_board_costs_one_retry(board, emu):
    board.arm()
    emu.inject(b"#4")  # the next reply is glued to this and arrives corrupted
    assert board.read().setpoints_pa == (0.0, 0.0)
    assert board.counters["retries"] == 1


def test_a_corrupted_reply_is_rejected_and_the_command_retried(board, emu):
    board.arm()
    emu.corrupt_replies(1)
    board.set_pressures((4000.0, 0.0))
    assert board.counters["retries"] == 1 and board.counters["bad_lines"] == 1
    assert board.read().setpoints_pa == (4000.0, 0.0)


def raw_exchange(port: serial.Serial, data: bytes, replies: int) -> list[proto.Frame]:
    port.write(data)
    out = []
    deadline = time.monotonic() + 2.0
    while len(out) < replies and time.monotonic() < deadline:
        line = port.readline()
        if line.endswith(b"\n"):
            out.append(proto.parse_frame(line))
    return out


def test_the_board_answers_malformed_input_with_errors(emu):
    with serial.Serial(emu.path, 115200, timeout=0.05) as port:
        port.readline()  # banner
        arm = proto.encode_frame(1, "ARM 1000")
        good = proto.encode_frame(2, "SET 9 9")
        bad_crc = good[:-3] + (b"00" if good[-3:-1] != b"00" else b"01") + b"\n"
        replies = raw_exchange(port, arm + b"\x01\x02garbage\n" + bad_crc
                               + proto.encode_frame(3, "SET 30.5 0"), 4)
        assert [(r.seq, r.words[:2]) for r in replies] == [
            (1, ["OK", "ARM"]), (0, ["ERR", "FRAME"]), (2, ["ERR", "CRC"]), (3, ["ERR", "RANGE"])]
        # A command split over two writes (a partial line) is still one command.
        read = proto.encode_frame(4, "READ")
        port.write(read[:5])
        time.sleep(0.05)
        (reply,) = raw_exchange(port, read[5:], 1)
        assert proto.parse_read_reply(reply.words).setpoints_pa == (0.0, 0.0)


def test_out_of_range_is_refused_and_nothing_reaches_the_board(board, emu):
    board.arm()
    board.set_pressures((5000.0, 5000.0))
    lines = emu.emulator.counters["rx_lines"]
    with pytest.raises(ValueError):
        board.set_pressures((30001.0, 0.0))
    assert emu.emulator.counters["rx_lines"] == lines
    assert board.read().setpoints_pa == (5000.0, 5000.0)


def test_watchdog_vents_and_latches_when_the_host_goes_quiet(emu):
    board = open_on(emu, watchdog_s=0.1)
    board.arm()
    board.set_pressures((20e3, 20e3))
    time.sleep(0.4)  # host silent for 4 watchdog periods
    assert [ch.pwm for ch in emu.emulator.channels] == [0, 0]
    with pytest.raises(BoardFault, match="watchdog"):
        board.read()
    status = board.status()
    assert status.connected and not status.armed and status.fault == "board: watchdog"
    with pytest.raises(BoardFault):
        board.set_pressures((1000.0, 1000.0))
    board.vent()
    assert board.status().fault == "board: watchdog"
    board.arm()
    board.set_pressures((1000.0, 1000.0))
    assert board.read().setpoints_pa == (1000.0, 1000.0)
    board.close()


def test_unplug_mid_trial_then_reconnect(board, emu):
    board.arm()
    with pytest.raises(BoardFault):
        for i in range(100):
            board.set_pressures((100.0 * i, 0.0))
            board.read()
            if i == 10:
                emu.unplug()
    assert i == 11 or i == 10
    status = board.status()
    assert not status.connected and not status.armed and status.fault.startswith("link")
    with pytest.raises(BoardFault, match="link down"):
        board.set_pressures((0.0, 0.0))
    with pytest.raises(BoardFault, match="watchdog"):
        board.vent()
    emu.replug()
    board.arm()  # reconnects, redoes the handshake, arms
    assert board.status().connected and board.status().fault is None
    assert board.read().setpoints_pa == (0.0, 0.0)  # the board came back vented
    board.set_pressures((2000.0, 1000.0))
    assert board.read().setpoints_pa == (2000.0, 1000.0)
    assert board.counters["reconnects"] == 1


def test_reconnect_gives_up_when_the_board_stays_away(emu):
    board = open_on(emu, reconnect_timeout_s=0.3)
    emu.unplug()
    with pytest.raises(BoardFault):
        board.read()
    with pytest.raises(BoardFault, match="reconnect failed"):
        board.arm()
    assert not board.status().connected


def test_a_board_that_reboots_under_the_host_is_a_fault(board, emu):
    board.arm()
    emu.inject(BANNER)
    with pytest.raises(BoardFault, match="rebooted"):
        board.read()
    board.arm()
    board.read()


def test_probe_finds_the_board_among_ports(emu):
    params = BoardParams(**PTY_PARAMS)
    assert probe_ports(params, ["/dev/nonexistent-softarm", emu.path]) == emu.path
    with pytest.raises(BoardFault, match="no softarm board"):
        probe_ports(params, ["/dev/nonexistent-softarm"])


def test_open_board_builds_the_hardware_rigs_board(emu):
    rig = RigParams(kind="hardware", board=BoardParams(**{**PTY_PARAMS, "port": emu.path}))
    board = open_board(rig)
    try:
        assert board.max_pressures_pa == (30e3, 30e3)
        board.arm()
        board.set_pressures((30e3, 0.0))
    finally:
        board.close()
    with pytest.raises(ValueError, match="serial"):
        open_board(RigParams())


def test_two_threads_share_the_board_without_mixing_replies(board):
    import threading

    board.arm()
    errors = []

    def reader():
        try:
            for _ in range(200):
                board.read()
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    worker = threading.Thread(target=reader)
    worker.start()
    for i in range(200):
        board.set_pressures((float(i), 0.0))
    worker.join()
    assert errors == []
    assert board.counters["retries"] == 0 and board.counters["stale_replies"] == 0
    assert board.read().setpoints_pa == (199.0, 0.0)


def test_a_second_open_of_the_same_port_is_refused(board, emu):
    # Exclusive open: a second server on the same board must not interleave its commands
    # with the running loop's (it aborted the running trial with "no valid reply to SET").
    with pytest.raises(BoardFault, match="cannot open"):
        open_on(emu)
    board.arm()  # the first keeps working
    board.set_pressures((1000.0, 0.0))
