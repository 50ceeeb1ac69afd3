"""Fakes for the board tests: a scripted transport in the manner of PyMeasure's
``expected_protocol`` and a helper that builds the real frames it expects."""

from __future__ import annotations

from core.devices import protocol as proto


def frame(seq: int, payload: str) -> bytes:
    return proto.encode_frame(seq, payload)


class ScriptedTransport:
    """A transport that expects exactly the scripted writes, in order, and answers each with its
    scripted reply bytes. ``assert_done()`` fails unless every exchange happened."""

    def __init__(self, script: list[tuple[bytes | None, bytes]]) -> None:
        # (expected write or None for "nothing sent, board speaks first", reply bytes)
        self.script = list(script)
        self.pending = bytearray()
        self.written: list[bytes] = []
        self.closed = False
        self._advance_unsolicited()

    def _advance_unsolicited(self) -> None:
        while self.script and self.script[0][0] is None:
            self.pending += self.script.pop(0)[1]

    def write(self, data: bytes) -> int:
        self.written.append(bytes(data))
        assert self.script, f"unexpected write {data!r}: the script is finished"
        expected, reply = self.script.pop(0)
        assert data == expected, f"wrote {data!r}, script expected {expected!r}"
        self.pending += reply
        self._advance_unsolicited()
        return len(data)

    def readline(self) -> bytes:
        if not self.pending:
            return b""
        line, sep, rest = bytes(self.pending).partition(b"\n")
        self.pending[:] = rest
        return line + sep

    def close(self) -> None:
        self.closed = True

    def assert_done(self) -> None:
        assert not self.script, f"exchanges never happened: {self.script!r}"


class FakeClock:
    """A clock that advances by ``step`` every time it is read, so timeouts expire fast and
    deterministically in scripted tests."""

    def __init__(self, step: float = 0.01) -> None:
        self.now = 0.0
        self.step = step

    def __call__(self) -> float:
        self.now += self.step
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds
