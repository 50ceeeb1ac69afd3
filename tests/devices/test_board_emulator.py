"""The firmware emulator's state machine, with time passed in (no sleeping): the protocol's
executable specification (docs/protocol.md)."""

from __future__ import annotations

import pytest

from core.devices import protocol as proto
from core.devices.emulator import BoardEmulator, EmulatorConfig, emulator_config
from tests.helpers.board_contract import rig_with_muscles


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


# -- N channels (the firmware's N_CHANNELS) ----------------------------------------------------

CHANNEL_COUNTS = [1, 2, 4, 6, 8]


def n_host(n: int) -> Host:
    return Host(EmulatorConfig(n_channels=n, monitor_noise_counts=0.0))


@pytest.mark.parametrize("n", CHANNEL_COUNTS)
def test_the_banner_and_hello_announce_the_channel_count(n):
    host = n_host(n)
    banner = proto.parse_banner(proto.parse_frame(host.banner[0]).words)
    assert (banner.protocol_version, banner.channels) == (proto.PROTOCOL_VERSION, n)
    assert proto.parse_banner(host.send("HELLO")) == banner
    assert len(host.read().setpoints_pa) == n


@pytest.mark.parametrize("n", CHANNEL_COUNTS)
def test_set_takes_one_value_per_channel_in_channel_order(n):
    host = n_host(n)
    host.send("ARM 500")
    values = [f"{k + 0.25:.3f}" for k in range(1, n + 1)]
    assert host.send("SET " + " ".join(values)) == ["OK", "SET", *values]
    assert host.read().setpoints_pa == tuple(1e3 * (k + 0.25) for k in range(1, n + 1))
    assert [ch.pwm for ch in host.board.channels] == [round((k + 0.25) * 8.5)
                                                      for k in range(1, n + 1)]


@pytest.mark.parametrize("n", CHANNEL_COUNTS)
def test_a_set_of_the_wrong_arity_is_refused_and_changes_nothing(n):
    host = n_host(n)
    host.send("ARM 500")
    host.send("SET " + " ".join(["1"] * n))
    for count in (0, n - 1, n + 1):
        if count == n - 1 == 0:
            continue  # "SET" alone is the count-0 case
        reply = host.send(("SET " + " ".join(["2"] * count)).strip())
        assert reply == ["ERR", "ARG", f"want-{n}"]
        assert host.send(("PWM " + " ".join(["2"] * count)).strip()) == ["ERR", "ARG",
                                                                          f"want-{n}"]
    assert host.read().setpoints_pa == (1000.0,) * n


@pytest.mark.parametrize("n", CHANNEL_COUNTS)
def test_each_channel_out_of_range_is_named_and_refuses_the_whole_set(n):
    host = n_host(n)
    for k in range(1, n + 1):  # a different maximum per channel
        assert host.send(f"CFG {k} {10 + k} 0 8.5 0 0.048876")[:2] == ["OK", "CFG"]
    host.send("ARM 500")
    host.send("SET " + " ".join(["1"] * n))
    for k in range(1, n + 1):
        at_max = ["0"] * n
        at_max[k - 1] = f"{10 + k}"
        assert host.send("SET " + " ".join(at_max))[:2] == ["OK", "SET"]
        for bad in (f"{10 + k}.001", "-0.001"):
            over = ["0.5"] * n
            over[k - 1] = bad
            assert host.send("SET " + " ".join(over)) == ["ERR", "RANGE", f"ch{k}"]
        assert host.read().setpoints_pa == tuple(1e3 * (10 + k) if i == k - 1 else 0.0
                                                 for i in range(n))


@pytest.mark.parametrize("n", CHANNEL_COUNTS)
def test_cfg_accepts_channels_one_to_n_only(n):
    host = n_host(n)
    for k in range(1, n + 1):
        assert host.send(f"CFG {k} 20 0 8.5 0 0.048876")[:2] == ["OK", "CFG"]
    assert all(ch.max_kpa == 20.0 for ch in host.board.channels)
    for bad in (str(n + 1), "0", "01", "-1", "1.0"):
        assert host.send(f"CFG {bad} 20 0 8.5 0 0.048876") == ["ERR", "ARG", "channel"]


@pytest.mark.parametrize("n", [1, 4, 6, 8])
def test_overpressure_names_the_channel_and_vents_them_all(n):
    host = n_host(n)
    host.send(f"CFG {n} 10 0 8.5 0 0.048876")  # the last channel limited to 10 kPa
    host.send("ARM 5000")
    host.send("PWM " + " ".join(["100"] * (n - 1) + ["255"]))
    for _ in range(30):
        host.tick(0.05)
        host.send("READ")
    reply = host.read()
    assert (reply.state, reply.reason) == ("FAULT", f"overpressure{n}")
    assert reply.setpoints_pa == (0.0,) * n
    assert [ch.pwm for ch in host.board.channels] == [0] * n


@pytest.mark.parametrize("n", [1, 6, 8])
def test_the_watchdog_vents_every_channel(n):
    host = n_host(n)
    host.send("ARM 100")
    host.send("SET " + " ".join(["20"] * n))
    assert [proto.parse_frame(u).words for u in host.tick(0.3)] == [["FAULT", "watchdog"]]
    assert [ch.pwm for ch in host.board.channels] == [0] * n


@pytest.mark.parametrize("n", [2, 8])
def test_more_words_than_any_command_takes_are_refused_first(n):
    host = n_host(n)
    limit = proto.max_words(n)
    assert limit == max(8, n + 2)
    assert host.send("FLY" + " 1" * (limit - 1)) == ["ERR", "CMD", "FLY"]
    assert host.send("FLY" + " 1" * limit) == ["ERR", "ARG", "too-many"]


def test_cfg_refuses_maps_whose_full_scale_exceeds_the_protocols():
    host = n_host(2)
    # PWM 255 would stand for 255 / 0.25 = 1020 kPa; the monitor's 1023 counts for 1023 kPa.
    assert host.send("CFG 1 30 0 0.25 0 0.048876") == ["ERR", "RANGE", "pwm-map"]
    assert host.send("CFG 1 30 0 0.255 0 0.048876")[:2] == ["OK", "CFG"]
    assert host.send("CFG 1 30 0 8.5 0 1") == ["ERR", "RANGE", "monitor"]
    assert host.send("CFG 1 30 0 8.5 0 0.977517")[:2] == ["OK", "CFG"]


def test_the_config_needs_one_true_map_per_channel():
    assert EmulatorConfig(n_channels=4).true_pwm_per_kpa == (8.5,) * 4
    with pytest.raises(ValueError, match="one per channel"):
        EmulatorConfig(n_channels=4, true_pwm_zero=(0.0, 0.0))
    for bad in (0, proto.MAX_CHANNELS + 1):
        with pytest.raises(ValueError, match="n_channels"):
            EmulatorConfig(n_channels=bad)


def test_a_rigs_emulator_has_one_channel_per_muscle():
    rig = rig_with_muscles(4)
    config = emulator_config(rig, miscalibrated=True)
    assert config.n_channels == 4 and len(config.true_pwm_zero) == 4
    assert config.true_pwm_zero == (6.0, 9.0, 6.0, 9.0)  # the rig's 0 + the miscalibration
    assert emulator_config(rig_with_muscles(2)).true_pwm_zero == (0.0, 0.0)


class Regulators:
    """A RegulatorLink (the twin's plant) reporting fixed pressures."""

    def __init__(self, pressures_pa):
        self.pressures = tuple(pressures_pa)
        self.commanded = None

    def command_pa(self, pressures_pa):
        self.commanded = tuple(pressures_pa)

    def pressures_pa(self):
        return self.pressures


def test_outside_regulators_take_and_give_one_pressure_per_channel():
    regs = Regulators([1e3, 2e3, 3e3, 4e3])
    board = BoardEmulator(EmulatorConfig(n_channels=4, monitor_noise_counts=0.0), regulators=regs)
    board.boot(0.0)
    board.feed(proto.encode_frame(1, "ARM 500"), 0.0)
    board.feed(proto.encode_frame(2, "SET 4 3 2 1"), 0.0)
    board.tick(0.01)
    assert regs.commanded == pytest.approx([4e3, 3e3, 2e3, 1e3], abs=1e3 / 8.5)
    reply = proto.parse_read_reply(proto.parse_frame(
        board.feed(proto.encode_frame(3, "READ"), 0.01)[0]).words)
    assert reply.measured_pa == pytest.approx([1e3, 2e3, 3e3, 4e3], abs=50.0)
    regs.pressures = (1e3, 2e3)  # a plant sized for another rig
    with pytest.raises(ValueError, match="2 pressures for a 4-channel board"):
        board.tick(0.02)
    assert regs.commanded == (0.0,) * 4  # vented on the way out
