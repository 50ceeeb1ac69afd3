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
    (b"#01 " + b"X" * 100 + b"*00", "FRAME"),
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
    for bad in ("SET *1", "A#B", "X\n", "X" * 80):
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
