"""One server per rig: an exclusive lock on the database before any record is touched, a check
of the database file that names what is wrong with it, and the ports checked free before
anything is printed.

The lock is taken twice: beside the real file (its path resolved, so a symlink meets it; the
file a refused second server reads the holder from) and on the file's identity, its device and
inode, in a private folder of this user's (``identity_lock_path``): a hard link is the same file
under another name, which no path resolves to, and a second server through one ran beside the
first with its own -wal, -shm and lock (issue 35), two write logs on one database.

``softarm serve`` runs ``preflight`` first (every failure is one line and exit 2); ``Lab.start``
takes the lock itself when nobody handed it one (tests, embedding), so a second server on the
same database never marks the first one's running trial ``interrupted``.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import socket
import stat
import tempfile
from datetime import UTC, datetime
from pathlib import Path

from app.server.resources import make_private_dir
from app.server.settings import Settings

__all__ = ["StartupError", "InstanceLock", "check_database_file", "open_checked",
           "bind_socket", "check_port_free", "lock_path", "identity_lock_path",
           "database_error_line"]

_SQLITE_MAGIC = b"SQLite format 3\x00"


class StartupError(ValueError):
    """The server cannot start; the message is the one line to show."""


def sqlite_path(settings: Settings) -> Path | None:
    url = settings.database_url
    if not url.startswith("sqlite:///"):
        return None
    p = url.removeprefix("sqlite:///")
    return None if p in ("", ":memory:") else Path(p)


def lock_path(settings: Settings, rig_name: str | None = None) -> Path:
    """One lock per rig and database (a database may hold several rigs' records, each served
    by its own server): ``<db>.<rig>.lock`` beside a SQLite file, else
    ``<data dir>/server-<rig>.lock``."""
    safe = re.sub(r"[^\w.-]+", "_", rig_name or settings.rig_name or "rig")
    db = sqlite_path(settings)
    if db is not None:
        # Beside the real file: the same database through a symlink (or a symlinked
        # folder) must meet the same lock, not start a second server.
        db = db.resolve()
        return db.with_name(f"{db.name}.{safe}.lock")
    return settings.data_dir / f"server-{safe}.lock"


def _locks_dir() -> Path:
    """This user's folder of identity locks (``$XDG_RUNTIME_DIR`` or the temporary folder):
    private, and refused when someone else made it (they could hold our locks)."""
    base = Path(os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir())
    d = base / f"softarm-locks-{os.getuid()}"
    try:
        d.mkdir(mode=0o700, exist_ok=True)
        st = os.lstat(d)
    except OSError as exc:
        raise StartupError(f"cannot create the lock folder {d}: {exc.strerror}") from exc
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise StartupError(f"the lock folder {d} is not a private folder of this user's "
                           "(remove it; the server makes it again)")
    return d


def identity_lock_path(db: Path, rig_name: str) -> Path:
    """The lock of database file ``db`` (which exists) by its identity: every name of the
    file (a hard link, a symlink, a bind mount's path) meets the same lock."""
    st = db.stat()
    safe = re.sub(r"[^\w.-]+", "_", rig_name or "rig")
    return _locks_dir() / f"sqlite-{st.st_dev}-{st.st_ino}.{safe}.lock"


def _lock_file(path: Path) -> tuple[int, bool]:
    """An fd of ``path`` and whether it holds ``flock(LOCK_EX | LOCK_NB)`` (False: another
    process holds it; the caller reads the holder from the fd and closes it)."""
    try:
        make_private_dir(path.parent)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    except OSError as exc:
        raise StartupError(f"cannot create the lock file {path}: {exc.strerror}") from exc
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return fd, False
    return fd, True


def _where(settings: Settings) -> str:
    from app.server.records.db import display_url  # the password masked

    return str(sqlite_path(settings) or display_url(settings.database_url))


class InstanceLock:
    """``flock(LOCK_EX | LOCK_NB)`` on the lock files (beside the real file, and on its
    identity), which name the holder (pid, port)."""

    def __init__(self, path: Path, fd: int, identity_fd: int = -1) -> None:
        self.path, self._fd, self._identity_fd = path, fd, identity_fd

    @classmethod
    def acquire(cls, settings: Settings, rig_name: str | None = None) -> InstanceLock:
        rig = rig_name or settings.rig_name or "?"
        path = lock_path(settings, rig_name)
        fds: list[int] = []
        try:
            for lock in cls._lock_paths(settings, path, rig):
                fd, held = _lock_file(lock)
                if not held:
                    holder = _read_holder(fd)
                    os.close(fd)
                    who = (f"pid {holder.get('pid', '?')}, port {holder.get('port', '?')}"
                           if holder else "another process")
                    how = "" if lock == path else " (the same file by another name)"
                    raise StartupError(f"another softarm server ({who}) serves rig {rig!r} on "
                                       f"{_where(settings)}{how}; stop it, or give this one "
                                       "another --db or --rig-name")
                fds.append(fd)
        except BaseException:
            for fd in fds:
                os.close(fd)
            raise
        lock = cls(path, fds[0], fds[1] if len(fds) > 1 else -1)
        lock.note(pid=os.getpid(), host=settings.host, port=settings.port,
                  started_at=datetime.now(UTC).isoformat())
        return lock

    @staticmethod
    def _lock_paths(settings: Settings, path: Path, rig: str) -> list[Path]:
        db = sqlite_path(settings)
        if db is None:
            return [path]
        # The file must exist to have an identity: an empty file is SQLite's empty database.
        # Made here, under the path's lock's folder, before anyone can link to it.
        real = db.resolve()
        if not real.exists():
            try:
                make_private_dir(real.parent)
                os.close(os.open(real, os.O_RDWR | os.O_CREAT, 0o600))
            except OSError:
                return [path]  # check_database_file names what is wrong with the folder
        if real.is_dir():
            return [path]  # check_database_file refuses it
        return [path, identity_lock_path(real, rig)]

    def note(self, **info: object) -> None:
        """Update what the lock files say about their holder (read by a refused server)."""
        current = _read_holder(self._fd)
        current.update(info)
        text = (json.dumps(current) + "\n").encode()
        for fd in (self._fd, self._identity_fd):
            if fd >= 0:
                os.ftruncate(fd, 0)
                os.pwrite(fd, text, 0)

    def release(self) -> None:
        for name in ("_identity_fd", "_fd"):
            fd = getattr(self, name)
            if fd < 0:
                continue
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
                fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
            setattr(self, name, -1)


def _read_holder(fd: int) -> dict:
    try:
        return json.loads(os.pread(fd, 4096, 0).decode() or "{}")
    except (OSError, ValueError):
        return {}


def check_database_file(settings: Settings) -> None:
    """One line naming the SQLite file and what is wrong with it (a directory, not SQLite,
    truncated, read-only), or nothing. Other databases are checked by connecting."""
    path = sqlite_path(settings)
    if path is None:
        return
    if not path.exists():
        parent = path.parent if str(path.parent) else Path(".")
        if parent.exists() and not os.access(parent, os.W_OK | os.X_OK):
            raise StartupError(f"database {path}: cannot be created (directory {parent} is "
                               "not writable)")
        return
    if path.is_dir():
        raise StartupError(f"database {path}: is a directory, not a SQLite file")
    st = path.stat()
    owner_cannot_write = not st.st_mode & stat.S_IWUSR and st.st_uid in (os.getuid(), 0)
    if owner_cannot_write or not os.access(path, os.W_OK):
        raise StartupError(f"database {path}: is read-only (mode {stat.S_IMODE(st.st_mode):04o}"
                           "); the server must write trial records")
    if not os.access(path, os.R_OK):
        raise StartupError(f"database {path}: cannot be read (permission denied)")
    if st.st_size == 0:
        return  # SQLite's own empty database
    with path.open("rb") as f:
        header = f.read(100)
    if len(header) < 100 or not header.startswith(_SQLITE_MAGIC):
        raise StartupError(f"database {path}: is not a SQLite database (its first bytes are "
                           "not 'SQLite format 3')")
    page_size = int.from_bytes(header[16:18], "big")
    page_size = 65536 if page_size == 1 else page_size
    pages = int.from_bytes(header[28:32], "big")
    valid_for = int.from_bytes(header[92:96], "big")
    change = int.from_bytes(header[24:28], "big")
    if pages and valid_for == change and st.st_size < pages * page_size \
            and not _complete_with_wal(path):
        raise StartupError(f"database {path}: is truncated ({st.st_size} bytes; its header "
                           f"says {pages * page_size})")


def _complete_with_wal(path: Path) -> bool:
    """Whether a main file shorter than its header says is whole with its write-ahead log: a
    checkpoint that could not grow the file (disk full, a file-size limit) leaves the header
    written and the pages in the WAL, which SQLite reads first. SQLite's own quick check
    decides (read-only: nothing is changed here)."""
    wal = path.with_name(path.name + "-wal")
    try:
        if wal.stat().st_size == 0:
            return False
    except OSError:
        return False
    import sqlite3

    try:
        conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5.0)
        try:
            rows = conn.execute("PRAGMA quick_check").fetchall()
        finally:
            conn.close()
    except sqlite3.Error:
        return False
    return rows == [("ok",)]


def database_error_line(settings: Settings, exc: BaseException) -> str:
    """An error from opening or migrating the database, as one line."""
    where = _where(settings)
    msg = str(getattr(exc, "orig", None) or exc).strip().splitlines()[0]
    return f"database {where}: cannot be opened ({type(exc).__name__}: {msg[:200]})"


def open_checked(settings: Settings, rig_name: str | None = None) -> None:
    """Open and migrate the database once (then close it), and make the write the start
    makes first (the trials the last server left running marked interrupted, db.py
    probe_writable: changed and changed back): whatever is wrong with it is one line here,
    not a traceback from inside the server's start (a full disk printed 96 lines from
    mark_interrupted)."""
    from app.server.records.db import RecordsUnwritable, open_database, probe_writable

    try:
        engine = open_database(settings.database_url)
    except Exception as exc:  # noqa: BLE001 - SQLAlchemy/Alembic errors of every kind
        raise StartupError(database_error_line(settings, exc)) from exc
    try:
        probe_writable(engine, rig_name or settings.rig_name)
    except RecordsUnwritable as exc:
        raise StartupError(f"database {_where(settings)}: {exc}") from exc
    except Exception as exc:  # noqa: BLE001
        raise StartupError(database_error_line(settings, exc)) from exc
    finally:
        engine.dispose()


def _family(host: str) -> socket.AddressFamily:
    return socket.AF_INET6 if ":" in host else socket.AF_INET


def bind_socket(host: str, port: int) -> socket.socket:
    """The HTTP socket, bound now (uvicorn serves on it), so a busy port fails before any URL
    or token is printed."""
    sock = socket.socket(_family(host), socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise StartupError(f"cannot listen on {host}:{port}: {exc.strerror} (another server? "
                           "--port picks another)") from exc
    sock.set_inheritable(True)
    return sock


def check_port_free(host: str, port: int, flag: str) -> None:
    """Fail when ``port`` is taken (0: any free port will do)."""
    if port == 0:
        return
    with socket.socket(_family(host), socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            raise StartupError(f"cannot listen on {host}:{port}: {exc.strerror} ({flag} picks "
                               "another; 0 picks a free one)") from exc
