"""The board's serial port is taken exclusively (issue 23): besides pyserial's advisory flock,
TIOCEXCL on the tty, so that a plain open() of the port (a terminal program, ``cat``) fails
with EBUSY instead of stealing the board's replies; and it is let go on close, so the server's
own reopen (after a lost link) is not refused. Root passes TIOCEXCL (CAP_SYS_ADMIN): the
second open is made by a child that drops to an unprivileged user."""

from __future__ import annotations

import errno
import os

import pytest

from core.devices.serial_board import open_serial
from core.params import load_rig


def _open_as_nobody(path: str) -> int:
    """0 when an unprivileged process can open ``path``, else the errno it got."""
    pid = os.fork()
    if pid == 0:  # the child: only os calls, then _exit
        code = 255
        try:
            if os.getuid() == 0:
                os.setgid(65534)
                os.setuid(65534)
            fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            os.close(fd)
            code = 0
        except OSError as exc:
            code = exc.errno or 254
        finally:
            os._exit(code)
    return os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])


@pytest.fixture
def pty_path():
    master, slave = os.openpty()
    path = os.ttyname(slave)
    os.chmod(path, 0o666)  # so that the unprivileged child may open it at all
    try:
        yield path
    finally:
        os.close(slave)
        os.close(master)


def test_a_second_open_of_the_port_fails_with_ebusy(pty_path):
    params = load_rig().board
    assert _open_as_nobody(pty_path) == 0
    port = open_serial(pty_path, params)
    try:
        assert _open_as_nobody(pty_path) == errno.EBUSY
    finally:
        port.close()
    # Let go on close: the pty's other side keeps the tty open, and the flag is the tty's.
    assert _open_as_nobody(pty_path) == 0
    again = open_serial(pty_path, params)
    again.close()
