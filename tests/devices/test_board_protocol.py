"""The board's line protocol: framing, checksum, numbers (core/devices/protocol.py)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from core.devices import protocol as proto

payload_words = st.text(alphabet=st.characters(min_codepoint=0x21, max_codepoint=0x7E,
                                               blacklist_characters="#*"), min_size=1, max_size=8)
payloads = st.lists(payload_words, min_size=1, max_size=6).map(" ".join).filter(
    lambda p: len(p) <= proto.MAX_LINE_BYTES - 9)


def test_crc8_is_the_smbus_crc():
    # The catalogued check value of CRC-8/SMBUS (poly 0x07, init 0): an independent fixed point.
    assert proto.crc8(b"123456789") == 0xF4
    assert proto.crc8(b"") == 0


def test_a_set_frame_has_the_documented_shape():
    body = b"07 SET 12.500 0.000"
    assert proto.encode_frame(7, "SET 12.500 0.000") == (
        b"#" + body + b"*" + f"{proto.crc8(body):02X}".encode() + b"\n")


@given(st.integers(0, 255), payloads)
def test_encode_then_parse_gives_back_the_frame(seq, payload):
    frame = proto.parse_frame(proto.encode_frame(seq, payload))
    assert (frame.seq, frame.payload) == (seq, payload)


@given(st.integers(1, 255), payloads, st.data())
def test_any_single_bit_flip_is_rejected(seq, payload, data):
    line = bytearray(proto.encode_frame(seq, payload).rstrip(b"\n"))
    i = data.draw(st.integers(0, len(line) - 1))
    bit = data.draw(st.integers(0, 7))
    line[i] ^= 1 << bit
    with pytest.raises(proto.FrameError):
        proto.parse_frame(bytes(line))


@pytest.mark.parametrize("line, code", [
    (b"", "FRAME"),
    (b"hello", "FRAME"),
    (b"#01 READ", "FRAME"),
    (b"01 READ*AB", "FRAME"),
    (b"#0G READ*00", "FRAME"),
    (b"#01 READ*ZZ", "FRAME"),
    (b"#01 READ*00", "CRC"),
    (b"#01 RE\x00AD*00", "FRAME"),
    # Protocol 2's lines are 200 bytes at most (80 in protocol 1).
    (b"#01 " + b"X" * (proto.MAX_LINE_BYTES - 6) + b"*00", "FRAME"),
])
def test_malformed_lines_are_rejected_with_a_code(line, code):
    with pytest.raises(proto.FrameError) as info:
        proto.parse_frame(line)
    assert info.value.code == code


def test_a_wrong_checksum_keeps_the_sequence_number_for_the_error_reply():
    good = proto.encode_frame(0x2A, "READ")
    bad = good[:-3] + (b"00" if good[-3:-1] != b"00" else b"01") + b"\n"
    with pytest.raises(proto.FrameError) as info:
        proto.parse_frame(bad)
    assert (info.value.code, info.value.seq) == ("CRC", 0x2A)


def test_encode_refuses_forbidden_bytes_and_long_frames():
    for bad in ("SET *1", "A#B", "X\n", "X" * (proto.MAX_LINE_BYTES - 6)):
        with pytest.raises(ValueError):
            proto.encode_frame(1, bad)


def test_sequence_numbers_wrap_and_skip_the_boards_zero():
    assert proto.next_seq(0) == 1
    assert proto.next_seq(254) == 255
    assert proto.next_seq(255) == 1


@given(st.floats(0, 100e3))
def test_kpa_text_never_exceeds_the_pressure_it_encodes(pressure_pa):
    text = proto.format_kpa(pressure_pa)
    sent_pa = proto.kpa_to_pa(text)
    assert sent_pa <= pressure_pa + 1e-6
    assert pressure_pa - sent_pa < 1.0 + 1e-6


@pytest.mark.parametrize("token", ["nan", "inf", "1e3", "+1", "1.", ".5", "", "1.2.3", "0x10",
                                   "1234567"])
def test_protocol_numbers_are_plain_decimals(token):
    with pytest.raises(ValueError):
        proto.parse_decimal(token)


def test_read_reply_is_parsed_into_si_units():
    reply = proto.parse_read_reply("OK READ 12.500 0.000 12.345 0.049 ARMED - 1234".split())
    assert reply.setpoints_pa == (12500.0, 0.0)
    assert reply.measured_pa == pytest.approx((12345.0, 49.0))
    assert (reply.state, reply.reason, reply.uptime_ms) == ("ARMED", "-", 1234)
    with pytest.raises(ValueError):
        proto.parse_read_reply("OK READ 1 2 3 4 SLEEPY - 5".split())


def test_the_longest_payload_that_fits_the_line_is_accepted():
    payload = "X" * (proto.MAX_LINE_BYTES - 7)  # "#SS " + payload + "*CC" = the limit
    line = proto.encode_frame(1, payload)
    assert len(line) == proto.MAX_LINE_BYTES + 1
    assert proto.parse_frame(line).payload == payload


@pytest.mark.parametrize("n", [1, 2, 4, 6, 8])
def test_read_replies_of_n_channels_are_parsed_in_channel_order(n):
    sp = [f"{k}.000" for k in range(1, n + 1)]
    meas = [f"{k}.500" for k in range(1, n + 1)]
    words = ["OK", "READ", *sp, *meas, "ARMED", "-", "77"]
    reply = proto.parse_read_reply(words, n)
    assert reply.setpoints_pa == tuple(1e3 * k for k in range(1, n + 1))
    assert reply.measured_pa == pytest.approx([1e3 * k + 500 for k in range(1, n + 1)])
    assert proto.parse_read_reply(words) == reply  # the count follows from the length
    with pytest.raises(ValueError, match="channel"):
        proto.parse_read_reply(words, n + 1)
    with pytest.raises(ValueError):
        proto.parse_read_reply(words[:-1])  # an odd count of words is no READ reply


def test_the_longest_read_reply_fits_the_line():
    # The bound read_reply_bytes promises, against a reply the emulator really builds: 8
    # channels, every number as long as CFG allows ("1000.000" setpoints from raw PWM on a
    # 0.255 duty/kPa map, "-1000.000" from a monitor zero at 1023 counts), FAULT overpressure8
    # and a 10-digit uptime.
    from core.devices.emulator import BoardEmulator, EmulatorConfig

    n = proto.MAX_CHANNELS
    board = BoardEmulator(EmulatorConfig(n_channels=n, monitor_noise_counts=0.0))
    board.boot(0.0)
    for k in range(1, n + 1):
        reply = board.feed(proto.encode_frame(k, f"CFG {k} 100 0 0.255 1023 0.977517"), 0.0)
        assert proto.parse_frame(reply[0]).words[:2] == ["OK", "CFG"]
    board.feed(proto.encode_frame(10, "ARM 5000"), 0.0)
    board.feed(proto.encode_frame(11, "PWM " + " ".join(["255"] * n)), 0.0)
    board.state, board.reason = "FAULT", f"overpressure{n}"  # as a trip would leave it
    now = (2**32 - 1) / 1e3
    (line,) = board.feed(proto.encode_frame(12, "READ"), now)
    words = proto.parse_frame(line).words
    assert words[2:2 + n] == ["1000.000"] * n and words[2 + n:2 + 2 * n] == ["-1000.000"] * n
    assert len(line) - 1 == proto.read_reply_bytes(n) - 1  # "FAULT" is one shorter than "VENTED"
    assert proto.read_reply_bytes(n) <= proto.MAX_LINE_BYTES


def test_a_banner_names_its_channel_count():
    banner = proto.parse_banner("READY softarm-board 2.0.0 2 6".split())
    assert (banner.protocol_version, banner.channels) == (2, 6)
    assert proto.parse_banner("OK HELLO softarm-board 2.0.0 2 6".split()) == banner
    for bad in ("READY softarm-board 2.0.0 2", "READY softarm-board 2.0.0 2 x",
                "READY softarm-board 2.0.0 2 -1"):
        with pytest.raises(ValueError):
            proto.parse_banner(bad.split())
