"""The firmware emulator's state machine, with time passed in (no sleeping): the protocol's
executable specification (docs/protocol.md)."""

from __future__ import annotations

import pytest

from core.devices import protocol as proto
from core.devices.emulator import BoardEmulator, EmulatorConfig


class Host:
    """Drives a BoardEmulator the way the driver would, one framed command at a time."""

    def __init__(self, config: EmulatorConfig | None = None) -> None:
        self.board = BoardEmulator(config or EmulatorConfig(monitor_noise_counts=0.0))
        self.now = 0.0
        self.banner = self.board.boot(self.now)
        self.seq = 0

    def send(self, payload: str, advance_s: float = 0.001) -> list[str]:
        self.seq = proto.next_seq(self.seq)
        self.tick(advance_s)
        replies = self.board.feed(proto.encode_frame(self.seq, payload), self.now)
        assert len(replies) == 1
        frame = proto.parse_frame(replies[0])
        assert frame.seq == self.seq
        return frame.words

    def tick(self, seconds: float, step_s: float = 0.005) -> list[bytes]:
        out = []
        end = self.now + seconds
        while self.now < end - 1e-12:
            self.now = min(end, self.now + step_s)
            out += self.board.tick(self.now)
        return out

    def read(self) -> proto.ReadReply:
        return proto.parse_read_reply(self.send("READ"))


def test_boots_vented_with_a_banner():
    host = Host()
    banner = proto.parse_banner(proto.parse_frame(host.banner[0]).words)
    assert banner.name == proto.FIRMWARE_NAME and banner.channels == 2
    reply = host.read()
    assert reply.state == "VENTED" and reply.setpoints_pa == (0.0, 0.0)


def test_set_is_refused_until_armed():
    host = Host()
    assert host.send("SET 5 5") == ["ERR", "STATE", "VENTED"]
    assert host.send("ARM 500") == ["OK", "ARM", "500"]
    assert host.send("SET 5 2.25") == ["OK", "SET", "5.000", "2.250"]
    assert host.read().setpoints_pa == (5000.0, 2250.0)


def test_out_of_range_setpoints_are_refused_and_change_nothing():
    host = Host()
    host.send("ARM 500")
    host.send("SET 10 10")
    for bad in ("SET 30.001 0", "SET 0 -0.001", "SET 100 100"):
        assert host.send(bad)[:2] == ["ERR", "RANGE"]
    for bad in ("SET nan 0", "SET 1e3 0", "SET 1", "SET 1 2 3"):
        assert host.send(bad)[:2] == ["ERR", "ARG"]
    assert host.read().setpoints_pa == (10000.0, 10000.0)


def test_watchdog_vents_and_latches_until_arm():
    host = Host()
    host.send("ARM 100")
    host.send("SET 20 20")
    assert host.tick(0.09) == []  # commands keep it fed; 90 ms of silence is within 100 ms
    host.send("READ")
    unsolicited = host.tick(0.2)
    assert [proto.parse_frame(u).words for u in unsolicited] == [["FAULT", "watchdog"]]
    reply = host.read()
    assert (reply.state, reply.reason, reply.setpoints_pa) == ("FAULT", "watchdog", (0.0, 0.0))
    assert all(ch.pwm == 0 for ch in host.board.channels)
    assert host.send("SET 1 1") == ["ERR", "STATE", "FAULT-watchdog"]
    assert host.send("VENT") == ["OK", "VENT"]
    assert host.read().state == "FAULT"  # VENT does not clear the latch
    assert host.send("ARM 100")[:2] == ["OK", "ARM"]
    assert host.read().state == "ARMED"
    assert host.send("SET 1 1")[:2] == ["OK", "SET"]


def test_watchdog_sleeps_while_vented():
    host = Host()
    assert host.tick(2.0) == []
    assert host.read().state == "VENTED"


def test_refused_commands_do_not_feed_the_watchdog():
    host = Host()
    host.send("ARM 100")
    for _ in range(5):
        host.send("SET 99 99", advance_s=0.03)
    assert host.read().state == "FAULT"


def test_vent_zeroes_and_disarms():
    host = Host()
    host.send("ARM 500")
    host.send("SET 12 3")
    assert host.send("VENT") == ["OK", "VENT"]
    reply = host.read()
    assert reply.state == "VENTED" and reply.setpoints_pa == (0.0, 0.0)
    assert host.send("SET 1 1") == ["ERR", "STATE", "VENTED"]


def test_regulators_follow_the_setpoint_through_the_calibration():
    host = Host()
    host.send("ARM 5000")
    host.send("SET 20 5")
    host.tick(1.5)
    measured = host.read().measured_pa
    assert measured[0] == pytest.approx(20e3, abs=100)
    assert measured[1] == pytest.approx(5e3, abs=100)


def test_cfg_changes_the_limit_only_while_disarmed():
    host = Host()
    assert host.send("CFG 1 10 0 8.5 0 0.048876")[:2] == ["OK", "CFG"]
    host.send("ARM 500")
    assert host.send("SET 10.001 0")[:2] == ["ERR", "RANGE"]
    assert host.send("CFG 1 30 0 8.5 0 0.048876") == ["ERR", "STATE", "ARMED"]
    host.send("VENT")
    # A map that would need PWM above 255 at the maximum is refused.
    assert host.send("CFG 2 30 10 8.5 0 0.048876") == ["ERR", "RANGE", "pwm-map"]
    assert host.send("CFG 3 30 0 8.5 0 0.048876") == ["ERR", "ARG", "channel"]


def test_overpressure_trips_and_latches():
    host = Host()
    # Limit channel 1 to 10 kPa, then drive full duty (30 kPa through the true map).
    host.send("CFG 1 10 0 8.5 0 0.048876")
    host.send("ARM 5000")
    host.send("PWM 255 0")
    for _ in range(30):
        host.tick(0.05)
        host.send("READ")
    reply = host.read()
    assert (reply.state, reply.reason) == ("FAULT", "overpressure1")
    assert reply.setpoints_pa == (0.0, 0.0)


def test_partial_lines_wait_for_their_newline():
    host = Host()
    line = proto.encode_frame(9, "READ")
    assert host.board.feed(line[:4], 0.0) == []
    assert host.board.feed(line[4:-1], 0.0) == []
    (reply,) = host.board.feed(line[-1:], 0.0)
    assert proto.parse_frame(reply).words[:2] == ["OK", "READ"]


def test_garbage_gets_error_replies_and_does_not_break_the_next_frame():
    host = Host()
    noise = b"\x00\xff\x13garbage\r\n*#*\n" + b"A" * 300 + b"\n"
    replies = [proto.parse_frame(r) for r in host.board.feed(noise, 0.0)]
    assert [(r.seq, r.words[:2]) for r in replies] == [(0, ["ERR", "FRAME"])] * 3
    assert host.send("READ")[:2] == ["OK", "READ"]


def test_a_wrong_checksum_is_answered_with_err_crc_and_not_executed():
    host = Host()
    host.send("ARM 500")
    good = proto.encode_frame(0x31, "SET 9 9")
    bad = good[:-3] + (b"00" if good[-3:-1] != b"00" else b"01") + b"\n"
    (reply,) = host.board.feed(bad, host.now)
    assert proto.parse_frame(reply).words == ["ERR", "CRC", "mismatch"]
    assert proto.parse_frame(reply).seq == 0x31
    assert host.read().setpoints_pa == (0.0, 0.0)


def test_unknown_commands_are_refused():
    assert Host().send("FLY 1 2") == ["ERR", "CMD", "FLY"]
