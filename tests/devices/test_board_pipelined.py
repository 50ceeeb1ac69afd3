"""The board exchange off the loop's critical path (issue 22): ``submit`` writes one period's
command and returns, ``collect`` takes its reply. A protocol-3 board answers a setpoint with the
reading (SETR, one command a period); an older board is driven with SET and READ written back to
back. A missing or bad reply is known at the period's end, and the link is judged down as the
synchronous exchange judges it (two commands in a row, or twice the timeout)."""

from __future__ import annotations

import time

import pytest

from core.devices import protocol as proto
from core.devices.base import BoardFault
from core.devices.emulator import BoardEmulator, EmulatorConfig, PtyBoardEmulator
from core.devices.serial_board import SerialBoard
from core.params import BoardParams
from tests.helpers.board_fakes import FakeClock, ScriptedTransport, frame

MAX = (30e3, 30e3)
CFG = "30.000 0.000 8.500000 0.000 0.048876"
PTY_PARAMS = dict(kind="serial", timeout_s=0.5, banner_timeout_s=1.0, watchdog_s=2.0)


def handshake(version: int) -> list[tuple[bytes | None, bytes]]:
    fw = {3: "3.0.0", 2: "2.0.0"}[version]
    return [
        (None, frame(0, f"READY softarm-board {fw} {version} 2")),
        (frame(1, "VENT"), frame(1, "OK VENT")),
        (frame(2, f"CFG 1 {CFG}"), frame(2, f"OK CFG 1 {CFG}")),
        (frame(3, f"CFG 2 {CFG}"), frame(3, f"OK CFG 2 {CFG}")),
        (frame(4, "ARM 500"), frame(4, "OK ARM 500")),
    ]


def scripted(version: int, script) -> tuple[SerialBoard, ScriptedTransport, FakeClock]:
    transport = ScriptedTransport(handshake(version) + script)
    clock = FakeClock()
    board = SerialBoard(transport, BoardParams(kind="serial"), MAX, clock=clock,
                        sleep=clock.sleep)
    board.arm()
    return board, transport, clock


def setr_reply(seq: int, a: str, b: str, ma: str = "0.000", mb: str = "0.000") -> bytes:
    return frame(seq, f"OK SETR {a} {b} {ma} {mb} ARMED - 1234")


def test_a_protocol_3_board_gets_one_setr_a_period_and_its_reply_is_the_reading():
    board, transport, clock = scripted(3, [
        (b"#05 SETR 12.500 0.000*CF\n", setr_reply(5, "12.500", "0.000", "11.900", "0.049")),
    ])
    assert board.pipelined
    board.submit((12500.0, 0.0))
    assert transport.written[-1] == b"#05 SETR 12.500 0.000*CF\n"  # one line: no READ
    reading = board.collect(clock.now + 1.0)
    transport.assert_done()
    assert reading.setpoints_pa == (12500.0, 0.0)
    assert reading.measured_pa == pytest.approx((11900.0, 49.0))
    assert board.status().detail["board_state"] == "ARMED"


def test_a_protocol_2_board_is_driven_with_set_and_read_back_to_back():
    board, transport, clock = scripted(2, [
        (frame(5, "SET 12.500 0.000"), frame(5, "OK SET 12.500 0.000")),
        (frame(6, "READ"), frame(6, "OK READ 12.500 0.000 11.900 0.049 ARMED - 1234")),
    ])
    assert not board.pipelined
    board.submit((12500.0, 0.0))
    reading = board.collect(clock.now + 1.0)
    transport.assert_done()
    assert reading.measured_pa == pytest.approx((11900.0, 49.0))


def test_one_missing_reply_is_a_period_without_a_reading_not_a_fault():
    board, transport, clock = scripted(3, [
        (frame(5, "SETR 1.000 0.000"), b""),  # lost on the way
        (frame(6, "SETR 2.000 0.000"), setr_reply(6, "2.000", "0.000")),
    ])
    board.submit((1000.0, 0.0))
    assert board.collect(clock.now + 0.05) is None  # known by the period's end
    board.submit((2000.0, 0.0))
    assert board.collect(clock.now + 0.05).setpoints_pa == (2000.0, 0.0)
    assert board.status().connected and board.counters["lost_replies"] == 1


def test_two_commands_in_a_row_unanswered_is_a_dead_link():
    board, transport, clock = scripted(3, [
        (frame(5, "SETR 1.000 0.000"), b""),
        (frame(6, "SETR 1.000 0.000"), b""),
        (frame(7, "SETR 1.000 0.000"), setr_reply(7, "1.000", "0.000")),
    ])
    for _ in range(2):
        board.submit((1000.0, 0.0))
        assert board.collect(clock.now + 0.05) is None
    board.submit((1000.0, 0.0))
    with pytest.raises(BoardFault, match="link: no reply to two commands in a row"):
        board.collect(clock.now + 0.05)
    assert not board.status().connected


def test_a_board_silent_for_twice_the_timeout_is_a_dead_link():
    board, transport, clock = scripted(3, [(frame(5, "SETR 1.000 0.000"), b"")])
    board.submit((1000.0, 0.0))
    assert board.collect(clock.now + 0.05) is None
    clock.now += 2 * board.params.timeout_s
    with pytest.raises(BoardFault, match="link: no reply to SETR"):
        board.collect(clock.now + 0.05)


def test_a_setr_reply_with_other_setpoints_latches_a_fault():
    board, transport, clock = scripted(3, [
        (frame(5, "SETR 1.000 0.000"), setr_reply(5, "1.000", "9.000")),
    ])
    board.submit((1000.0, 0.0))
    with pytest.raises(BoardFault, match="board applied"):
        board.collect(clock.now + 0.05)


def test_a_reply_that_comes_late_is_taken_by_the_next_period():
    board, transport, clock = scripted(3, [
        (frame(5, "SETR 1.000 0.000"), b""),
        (frame(6, "SETR 2.000 0.000"),
         setr_reply(5, "1.000", "0.000") + setr_reply(6, "2.000", "0.000")),
    ])
    board.submit((1000.0, 0.0))
    assert board.collect(clock.now + 0.05) is None
    board.submit((2000.0, 0.0))
    assert board.collect(clock.now + 0.05).setpoints_pa == (2000.0, 0.0)
    assert board.counters["lost_replies"] == 0


# -- over a pseudo-terminal, the emulator on the other side -----------------------------------

@pytest.mark.parametrize("version", [3, 2])
def test_pipelined_exchange_against_the_emulator(tmp_path, version):
    emulator = BoardEmulator(EmulatorConfig(time_constant_s=0.03, slew_rate_kpa_s=1000.0,
                                            seed=1, protocol_version=version))
    with PtyBoardEmulator(emulator, link_path=tmp_path / "ttyBOARD") as emu:
        board = SerialBoard.open(emu.path, BoardParams(**PTY_PARAMS), MAX)
        try:
            assert board.banner.protocol_version == version
            board.arm()
            before = emulator.counters["rx_lines"]
            readings = []
            for _ in range(20):
                board.submit((12500.0, 3000.0))
                got = board.collect(time.monotonic() + 0.5)
                if got is not None:
                    readings.append(got)
            lines = emulator.counters["rx_lines"] - before
            assert lines == (20 if version == 3 else 40)
            assert readings and readings[-1].setpoints_pa == (12500.0, 3000.0)
            emu.corrupt_replies(1)
            board.submit((1000.0, 0.0))
            board.collect(time.monotonic() + 0.5)  # that period's reply is bad: none, or the
            board.submit((1000.0, 0.0))            # READ's after a bad SET reply
            assert board.collect(time.monotonic() + 0.5).setpoints_pa == (1000.0, 0.0)
            assert board.status().connected and board.status().fault is None
        finally:
            board.close()


def test_an_old_board_answers_setr_with_an_error():
    emulator = BoardEmulator(EmulatorConfig(protocol_version=2))
    banner = emulator.boot(0.0)[0]
    assert b"READY softarm-board 2.0.0 2 2" in banner
    reply = emulator.handle_line(frame(1, "SETR 1.000 0.000").rstrip(b"\n"), 0.0)
    assert proto.parse_frame(reply).payload == "ERR CMD SETR"


def test_setr_is_set_answered_with_the_read_line():
    emulator = BoardEmulator(EmulatorConfig())
    emulator.boot(0.0)
    emulator.handle_line(frame(1, "ARM 500").rstrip(b"\n"), 0.0)
    setr = proto.parse_frame(emulator.handle_line(frame(2, "SETR 4.000 2.000").rstrip(b"\n"),
                                                  0.01)).words
    read = proto.parse_frame(emulator.handle_line(frame(3, "READ").rstrip(b"\n"), 0.01)).words
    assert setr[:2] == ["OK", "SETR"] and setr[2:4] == ["4.000", "2.000"]
    assert setr[2:] == read[2:]  # the same fields as READ's, measured at the same moment
    refused = proto.parse_frame(emulator.handle_line(frame(4, "SETR 99.000 0.000")
                                                     .rstrip(b"\n"), 0.02)).payload
    assert refused == "ERR RANGE ch1"


def test_a_write_is_not_timed_out_by_the_hosts_scheduling(tmp_path):
    """pyserial raises "Write timeout" when its bound has passed by the time the bytes are
    written, as on a host that kept the loop thread off the CPU for 0.5 s (a spurious fault on
    a loaded box): the driver gives the port's write a bound the scheduler does not reach, and
    judges silence by the replies."""
    emulator = BoardEmulator(EmulatorConfig(seed=1))
    with PtyBoardEmulator(emulator, link_path=tmp_path / "ttyBOARD") as emu:
        board = SerialBoard.open(emu.path, BoardParams(**PTY_PARAMS), MAX)
        try:
            assert board._transport.write_timeout >= 2.0
            emu.unplug()
            with pytest.raises(BoardFault):
                board.read()
            emu.replug()
            board.arm()  # reconnects: the new port gets the same bound
            assert board._transport.write_timeout >= 2.0
        finally:
            board.close()


def test_a_board_starved_with_its_rig_is_judged_on_the_rigs_clock():
    """The twin's board and plant share a process: while the twin's clock (its plant time)
    stands still the board is not late by the host's seconds; once the rig's clock too has
    run past twice the timeout without a reply, the link is down."""
    board, transport, clock = scripted(3, [(frame(5, "SETR 1.000 0.000"), b"")])
    rig = {"t": 50.0}
    board.link_clock = lambda: rig["t"]
    board.submit((1000.0, 0.0))
    clock.now += 5 * board.params.timeout_s  # host seconds; the rig did not move
    assert board.collect(clock.now + 0.05) is None and board.status().connected
    rig["t"] += 2.5 * board.params.timeout_s
    with pytest.raises(BoardFault, match="link: no reply to SETR"):
        board.collect(clock.now + 0.05)
