"""The serial board driver: exact bytes on a scripted transport, and the whole path against the
firmware emulator on a real pseudo-terminal (pyserial on one side, the emulator on the other)."""

from __future__ import annotations

import math
import time

import pytest
import serial

from core.devices import protocol as proto
from core.devices.base import BoardFault
from core.devices.emulator import BoardEmulator, EmulatorConfig, PtyBoardEmulator
from core.devices.serial_board import BoardMismatch, SerialBoard, open_board, probe_ports
from core.params import BoardParams, RigParams
from tests.helpers.board_fakes import FakeClock, ScriptedTransport, frame

MAX = (30e3, 30e3)
# Protocol 2 (firmware 2.0.0), two channels: the only bytes of the two-channel handshake that
# differ from protocol 1's "#00 READY softarm-board 1.0.0 1 2*C6".
BANNER = b"#00 READY softarm-board 2.0.0 2 2*F0\n"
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
    script = [(b"#01 HELLO*FA\n", frame(1, "OK HELLO softarm-board 2.0.0 2 2"))] + [
        (frame(seq + 1, proto.parse_frame(w).payload), frame(seq + 1, proto.parse_frame(r).payload))
        for seq, (w, r) in enumerate(script, start=1)
    ]
    board, transport = scripted_board(script)
    transport.assert_done()
    assert board.banner.firmware_version == "2.0.0"


def test_a_protocol_1_board_of_two_channels_is_still_driven():
    # Version 1's frames are version 2's for two channels: boards flashed before N channels work.
    v1 = [(None, frame(0, "READY softarm-board 1.0.0 1 2"))] + handshake_script()[1:] + [
        (b"#04 ARM 500*2E\n", frame(4, "OK ARM 500")),
        (b"#05 SET 12.500 0.000*25\n", frame(5, "OK SET 12.500 0.000")),
    ]
    board, transport = scripted_board(v1)
    board.arm()
    board.set_pressures((12500.0, 0.0))
    transport.assert_done()
    assert board.banner.protocol_version == 1


@pytest.mark.parametrize("banner, match", [
    ("READY softarm-board 2.0.0 2 4", "has 4 channels but the rig has 2 muscles"),
    ("READY softarm-board 2.0.0 2 1", "has 1 channels but the rig has 2 muscles"),
    ("READY softarm-board 1.0.0 1 4", "protocol-1 board must have 2 channels"),
    ("READY softarm-board 4.0.0 4 2", "not a softarm board"),
])
def test_a_board_of_another_channel_count_or_protocol_is_refused(banner, match):
    transport = ScriptedTransport([(None, frame(0, banner))])
    with pytest.raises(BoardMismatch, match=match):
        SerialBoard(transport, BoardParams(kind="serial"), MAX)
    assert transport.closed and transport.written == []  # not even a VENT or CFG was sent


# Four channels: the handshake configures each, SET and READ carry four values in channel order.
CFG4 = [frame(k + 1, f"CFG {k} 30.000 0.000 8.500000 0.000 0.048876") for k in range(1, 5)]


def four_channel_script() -> list[tuple[bytes | None, bytes]]:
    return [
        (None, b"#00 READY softarm-board 2.0.0 2 4*E2\n"),
        (b"#01 VENT*72\n", frame(1, "OK VENT")),
        *[(cfg, frame(k + 1, "OK " + proto.parse_frame(cfg).payload))
          for k, cfg in enumerate(CFG4, start=1)],
    ]


def test_four_channels_exact_bytes():
    assert CFG4[0] == CFG1 and CFG4[3] == b"#05 CFG 4 30.000 0.000 8.500000 0.000 0.048876*31\n"
    transport = ScriptedTransport(four_channel_script() + [
        (b"#06 ARM 500*DC\n", frame(6, "OK ARM 500")),
        (b"#07 SET 1.000 2.000 3.000 4.000*43\n", frame(7, "OK SET 1.000 2.000 3.000 4.000")),
        (frame(8, "READ"), frame(8, "OK READ 1.000 2.000 3.000 4.000 0.900 2.100 3.000 3.999 "
                                    "ARMED - 1234")),
        (frame(9, "PWM 0 10 200 255"), frame(9, "OK PWM 0 10 200 255")),
    ])
    clock = FakeClock()
    board = SerialBoard(transport, BoardParams(kind="serial"), (30e3,) * 4, clock=clock,
                        sleep=clock.sleep)
    board.arm()
    board.set_pressures((1e3, 2e3, 3e3, 4e3))
    reading = board.read()
    assert reading.setpoints_pa == (1e3, 2e3, 3e3, 4e3)
    assert reading.measured_pa == pytest.approx((900.0, 2100.0, 3000.0, 3999.0))
    board.set_pwm((0, 10, 200, 255))
    transport.assert_done()
    assert board.status().detail["channels"] == 4


@pytest.mark.parametrize("duty", [(0, 0), (0, 0, 0, 0, 0), (0, 0, 0, 256), (0, 0, 0, -1),
                                  (0, 0, 0, 1.5), (0, 0, 0, True)])
def test_pwm_duties_are_checked_per_channel_before_sending(duty):
    transport = ScriptedTransport(four_channel_script() + [
        (b"#06 ARM 500*DC\n", frame(6, "OK ARM 500"))])
    clock = FakeClock()
    board = SerialBoard(transport, BoardParams(kind="serial"), (30e3,) * 4, clock=clock,
                        sleep=clock.sleep)
    board.arm()
    with pytest.raises(ValueError, match="4 integers"):
        board.set_pwm(duty)
    transport.assert_done()


def test_a_read_reply_for_another_channel_count_drops_the_link():
    transport = ScriptedTransport(four_channel_script() + [
        (frame(6, "READ"), frame(6, "OK READ 1.000 2.000 0.900 2.100 ARMED - 1234"))])
    clock = FakeClock()
    board = SerialBoard(transport, BoardParams(kind="serial"), (30e3,) * 4, clock=clock,
                        sleep=clock.sleep)
    with pytest.raises(BoardFault, match="unreadable READ reply"):
        board.read()
    assert not board.status().connected


@pytest.mark.parametrize("n", [1, 3, 6, 8])
def test_set_sends_one_value_per_channel_never_above_its_maximum(n):
    tops = tuple(10e3 + 1e3 * k for k in range(n))
    script = [(None, frame(0, f"READY softarm-board 2.0.0 2 {n}")),
              (frame(1, "VENT"), frame(1, "OK VENT"))]
    for k in range(1, n + 1):
        cfg = frame(k + 1, f"CFG {k} {tops[k - 1] / 1e3:.3f} 0.000 8.500000 0.000 0.048876")
        script.append((cfg, frame(k + 1, "OK " + proto.parse_frame(cfg).payload)))
    seq = n + 2
    sent = " ".join(f"{t / 1e3:.3f}" for t in tops)
    script += [(frame(seq, "ARM 500"), frame(seq, "OK ARM 500")),
               (frame(seq + 1, f"SET {sent}"), frame(seq + 1, f"OK SET {sent}"))]
    transport = ScriptedTransport(script)
    clock = FakeClock()
    board = SerialBoard(transport, BoardParams(kind="serial"), tops, clock=clock,
                        sleep=clock.sleep)
    board.arm()
    board.set_pressures(tops)  # each at its own maximum: accepted, sent digit for digit
    for k in range(n):
        over = tuple(t + 1.0 if i == k else 0.0 for i, t in enumerate(tops))
        with pytest.raises(ValueError, match=f"channel {k + 1}"):
            board.set_pressures(over)
    for wrong in ((0.0,) * (n + 1), (0.0,) * (n - 1)):
        with pytest.raises(ValueError, match=f"need {n} pressures"):
            board.set_pressures(wrong)
    transport.assert_done()  # nothing else went out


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


@pytest.mark.parametrize("params, match", [
    (dict(pwm_per_pa=(0.25e-3, 8.5e-3)), "maps PWM 255 beyond 1000 kPa"),
    (dict(monitor_pa_per_count=(50e3 / 1023, 1000.0)), "full scale beyond 1000 kPa"),
    (dict(pwm_zero=(1.0, 2.0, 3.0)), "one value per channel"),
])
def test_a_calibration_the_board_would_refuse_is_refused_before_connecting(params, match):
    with pytest.raises(ValueError, match=match):
        SerialBoard(ScriptedTransport([]), BoardParams(kind="serial", **params), MAX,
                    handshake=False)


@pytest.mark.parametrize("limits", [(), (30e3,) * 9, (0.0, 30e3), (30e3, 100.001e3),
                                    (30e3, float("nan"))])
def test_channel_limits_outside_the_firmwares_are_refused(limits):
    with pytest.raises(ValueError):
        SerialBoard(ScriptedTransport([]), BoardParams(kind="serial"), limits, handshake=False)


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
    calls = []
    with pytest.raises(BoardFault):
        for i in range(100):
            calls.append(("set", i))
            board.set_pressures((100.0 * i, 0.0))
            calls.append(("read", i))
            board.read()
            if i == 10:
                emu.unplug()
    # The first exchange after the unplug is the one that fails: nothing before it, and the
    # loop learns at once (not some periods later).
    assert calls[-1] == ("set", 11), calls[-3:]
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
    emu.emulator.channels[0].max_kpa = 99.0  # stands for the configuration a reboot loses
    emu.inject(BANNER)
    with pytest.raises(BoardFault, match="rebooted"):
        board.read()
    board.arm()  # configures the board again before arming it
    assert emu.emulator.channels[0].max_kpa == 30.0
    board.read()


def test_a_reboot_during_the_handshake_configures_the_board_again():
    # An Uno's reset on open can come late: its READY arrives after the CFG lines it forgot.
    late_reset = handshake_script()
    late_reset[1] = (late_reset[1][0], late_reset[1][1] + BANNER)
    again = [(frame(4, "VENT"), frame(4, "OK VENT")),
             (frame(5, proto.parse_frame(CFG1).payload),
              frame(5, "OK CFG 1 30.000 0.000 8.500000 0.000 0.048876")),
             (frame(6, proto.parse_frame(CFG2).payload),
              frame(6, "OK CFG 2 30.000 0.000 8.500000 0.000 0.048876")),
             (frame(7, "READ"), frame(7, "OK READ 0.000 0.000 0.000 0.000 VENTED - 12"))]
    board, transport = scripted_board(late_reset + again)
    assert board.status().fault is None
    assert board.read().setpoints_pa == (0.0, 0.0)
    transport.assert_done()


def test_a_board_that_keeps_rebooting_is_a_dead_link():
    script = handshake_script()[:2]
    script[1] = (script[1][0], script[1][1] + BANNER)
    seq = 2
    for attempt in range(3):
        for payload in (proto.parse_frame(CFG1).payload, proto.parse_frame(CFG2).payload):
            script.append((frame(seq, payload), frame(seq, "OK " + payload)))
            seq += 1
        if attempt < 2:
            script.append((frame(seq, "VENT"), frame(seq, "OK VENT") + BANNER))
            seq += 1
    transport = ScriptedTransport(script)
    clock = FakeClock()
    with pytest.raises(BoardFault, match="kept rebooting"):
        SerialBoard(transport, BoardParams(kind="serial"), MAX, clock=clock, sleep=clock.sleep)
    transport.assert_done()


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


def test_a_board_with_another_channel_count_is_refused_on_the_pty(emu):
    # A two-channel board (the emulator, firmware N_CHANNELS=2) for a four-muscle rig.
    with pytest.raises(BoardMismatch, match="has 2 channels but the rig has 4 muscles.*"
                                            "-DN_CHANNELS=4"):
        SerialBoard.open(emu.path, BoardParams(**PTY_PARAMS), (30e3,) * 4)
    assert [ch.pwm for ch in emu.emulator.channels] == [0, 0]  # nothing was commanded


def test_reconnecting_to_a_board_of_another_count_fails_at_once(tmp_path):
    link = tmp_path / "ttyBOARD"
    with PtyBoardEmulator(BoardEmulator(EmulatorConfig(n_channels=4)), link_path=link) as emu:
        board = SerialBoard.open(emu.path, BoardParams(**PTY_PARAMS), (30e3,) * 4)
        board.arm()
        board.set_pressures((1e3, 2e3, 3e3, 4e3))
        emu.unplug()
        with pytest.raises(BoardFault):
            board.read()
    # Someone plugs in a two-channel board under the same name: no backoff loop, a clear refusal.
    with PtyBoardEmulator(BoardEmulator(EmulatorConfig(n_channels=2)), link_path=link):
        started = time.monotonic()
        with pytest.raises(BoardMismatch, match="has 2 channels but the rig has 4"):
            board.arm()
        assert time.monotonic() - started < PTY_PARAMS["reconnect_timeout_s"]
        assert not board.status().connected
        assert board._transport is None  # the other board's port is not held (nor locked)
        SerialBoard.open(str(link), BoardParams(**PTY_PARAMS), (30e3, 30e3)).close()


def test_probe_finds_only_a_board_with_the_rigs_channel_count(tmp_path):
    params = BoardParams(**PTY_PARAMS)
    with PtyBoardEmulator(BoardEmulator(EmulatorConfig(n_channels=2))) as two, \
            PtyBoardEmulator(BoardEmulator(EmulatorConfig(n_channels=4))) as four:
        assert probe_ports(params, [two.path, four.path], channels=4) == four.path
        with pytest.raises(BoardFault, match="has 2 channels but the rig has 4"):
            probe_ports(params, [two.path], channels=4)


@pytest.mark.parametrize("n", [4, 6])
def test_n_channels_over_the_pty(tmp_path, n):
    emulator = BoardEmulator(EmulatorConfig(n_channels=n, time_constant_s=0.03,
                                            slew_rate_kpa_s=1000.0, seed=1))
    with PtyBoardEmulator(emulator, link_path=tmp_path / "ttyBOARD") as pty:
        board = SerialBoard.open(pty.path, BoardParams(**PTY_PARAMS), (30e3,) * n)
        try:
            board.arm()
            command = tuple(2e3 * (k + 1) for k in range(n))
            board.set_pressures(command)
            time.sleep(0.3)
            reading = board.read()
            assert reading.setpoints_pa == command
            assert reading.measured_pa == pytest.approx(command, abs=150.0)
            assert [ch.pwm for ch in emulator.channels] == [round(2 * (k + 1) * 8.5)
                                                            for k in range(n)]
        finally:
            board.close()
        assert [ch.pwm for ch in emulator.channels] == [0] * n  # close vents every channel
