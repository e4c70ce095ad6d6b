"""Database connection and schema migrations.

SQLite (the default) runs in WAL mode with ``synchronous=NORMAL``: a
committed transaction survives a crash of the server process (SIGKILL);
only a power loss can drop the last ones (``sqlite_synchronous="FULL"``
closes that gap at some cost).  Writes open their transaction with
``BEGIN IMMEDIATE`` so that two writers queue on the lock (``busy_timeout``)
instead of failing when a read transaction tries to become a write one.
PostgreSQL is selected by a ``postgresql://`` URL and uses psycopg 3.
"""
from __future__ import annotations

import contextlib
import os
import sqlite3
import threading
import time
from pathlib import Path
from urllib.parse import quote

try:
    import fcntl
except ImportError:  # not POSIX
    fcntl = None

from sqlalchemy import create_engine, event, inspect
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import ArgumentError

from caristudy_common.errors import BadInput

from .constants import (SQLITE_BUSY_TIMEOUT_S, SQLITE_CHECKPOINT_IDLE_S,
                        SQLITE_CHECKPOINT_INTERVAL_S, SQLITE_WAL_AUTOCHECKPOINT_PAGES)

MIGRATIONS = Path(__file__).resolve().parent / "migrations"
_IMMEDIATE = "caristudy_immediate"


def database_url(db) -> str:
    """Turn ``--db`` (a SQLAlchemy URL or a SQLite file path) into a URL."""
    text = str(db).strip()
    if not text:
        raise BadInput("database is empty: give a SQLAlchemy URL or a SQLite file path")
    if "://" not in text:
        path = Path(text).expanduser().resolve()
        if not path.parent.is_dir():
            raise BadInput(f"database folder {str(path.parent)!r} does not exist")
        return f"sqlite:///{path}"
    try:
        url = make_url(text)
    except ArgumentError:
        raise BadInput(f"database URL {text!r} is not a valid SQLAlchemy URL") from None
    if url.drivername in ("postgresql", "postgres"):
        # psycopg 3 is what the project installs (SQLAlchemy's default is psycopg2)
        url = url.set(drivername="postgresql+psycopg")
    return url.render_as_string(hide_password=False)


def make_engine(db, *, sqlite_synchronous: str = "NORMAL") -> Engine:
    """An engine for ``db`` with the pragmas and transaction mode described above."""
    url = database_url(db)
    if url.startswith("sqlite"):
        if ":memory:" in url or url in ("sqlite://", "sqlite:///"):
            raise BadInput("an in-memory SQLite database cannot be shared: give a file path")
        engine = create_engine(url, connect_args={"timeout": SQLITE_BUSY_TIMEOUT_S,
                                                  "check_same_thread": False},
                               pool_size=16, max_overflow=32)
        _sqlite_events(engine, sqlite_synchronous)
        return engine
    try:
        return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=20)
    except ModuleNotFoundError as exc:
        raise BadInput(f"database driver for {url.split(':')[0]!r} is not installed ({exc.name})") from None


def _sqlite_events(engine: Engine, synchronous: str) -> None:
    if synchronous.upper() not in ("OFF", "NORMAL", "FULL", "EXTRA"):
        raise BadInput(f"sqlite_synchronous {synchronous!r} must be NORMAL, FULL, EXTRA or OFF")

    @event.listens_for(engine, "connect")
    def _connect(dbapi_conn, _record):
        # take over transaction control from the sqlite3 module (see "begin" below)
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute(f"PRAGMA synchronous={synchronous.upper()}")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute(f"PRAGMA busy_timeout={int(SQLITE_BUSY_TIMEOUT_S * 1000)}")
        cur.execute(f"PRAGMA wal_autocheckpoint={SQLITE_WAL_AUTOCHECKPOINT_PAGES}")
        cur.close()

    @event.listens_for(engine, "begin")
    def _begin(conn):
        immediate = conn.get_execution_options().get(_IMMEDIATE, False)
        # straight on the DB-API connection: exec_driver_sql costs a statement's
        # full SQLAlchemy round (~0.1 ms) on every transaction
        conn.connection.dbapi_connection.execute("BEGIN IMMEDIATE" if immediate else "BEGIN")


class _WriteLock:
    """Queue the writers of one SQLite file on a kernel lock (``flock``).

    SQLite's own busy handler polls with sleeps of 1 to 100 ms, so under
    contention a writer sleeps long after the lock is free; ``flock`` hands
    the lock over at once.  One lock file next to the database serves all
    threads and processes; where ``fcntl`` is missing the busy handler stays.
    Each process that writes also runs a :class:`_Checkpointer`.
    """

    def __init__(self, path: str):
        self.path = path + "-writelock"
        self.thread_lock = threading.Lock()
        self.fd = None
        self.pid = None
        self.checkpointer = _Checkpointer(path)

    def __enter__(self):
        self.thread_lock.acquire()
        try:
            if fcntl is not None:
                if self.pid != os.getpid():  # opened again after a fork
                    self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
                    self.pid = os.getpid()
                fcntl.flock(self.fd, fcntl.LOCK_EX)
        except BaseException:
            self.thread_lock.release()
            raise
        return self

    def __exit__(self, *exc):
        try:
            if fcntl is not None:
                fcntl.flock(self.fd, fcntl.LOCK_UN)
        finally:
            self.thread_lock.release()
        self.checkpointer.wrote()


class _Checkpointer:
    """WAL checkpoints of one SQLite file in a background thread.

    Left to SQLite, the commit that fills the WAL past 1,000 pages copies
    them into the database and fsyncs both files while it holds the write
    lock, and every other writer waits (~20 ms here, the answer endpoint's
    p99).  This thread runs ``PRAGMA wal_checkpoint(PASSIVE)`` every
    ``SQLITE_CHECKPOINT_INTERVAL_S`` instead, on its own connection, beside
    the writers; it ends after ``SQLITE_CHECKPOINT_IDLE_S`` without writes
    (the next write starts it again), and if it cannot run, writers fall
    back to checkpointing themselves past ``SQLITE_WAL_AUTOCHECKPOINT_PAGES``.
    """

    def __init__(self, path: str):
        self.path = path
        self.lock = threading.Lock()
        self.thread = None
        self.pid = None
        self.writes = 0
        self.last_write = 0.0

    def wrote(self) -> None:
        self.writes += 1
        self.last_write = time.monotonic()
        if self.thread is None or self.pid != os.getpid():
            with self.lock:
                if self.thread is None or self.pid != os.getpid():  # none yet, or forked
                    self.pid = os.getpid()
                    self.thread = threading.Thread(target=self._run, daemon=True,
                                                   name=f"wal-checkpoint {self.path}")
                    self.thread.start()

    def _run(self) -> None:
        me = threading.current_thread()
        done = self.writes
        try:
            # mode=rw: never create a database that was removed meanwhile
            con = sqlite3.connect(f"file:{quote(self.path)}?mode=rw", uri=True,
                                  timeout=SQLITE_BUSY_TIMEOUT_S, check_same_thread=False)
        except sqlite3.Error:
            return  # left dead, not restarted: the writers' own checkpoints take over
        try:
            while True:
                time.sleep(SQLITE_CHECKPOINT_INTERVAL_S)
                with self.lock:
                    if time.monotonic() - self.last_write > SQLITE_CHECKPOINT_IDLE_S:
                        if self.thread is me:
                            self.thread = None
                        return
                if self.writes != done:
                    done = self.writes
                    try:
                        con.execute("PRAGMA wal_checkpoint(PASSIVE)")
                    except sqlite3.OperationalError:
                        pass  # busy (another process's checkpoint): the next round
        except sqlite3.Error:
            return  # left dead, as above
        finally:
            con.close()


_WRITE_LOCKS: dict = {}


def _write_lock(engine: Engine):
    if engine.dialect.name != "sqlite":
        return contextlib.nullcontext()
    path = engine.url.database
    lock = _WRITE_LOCKS.get(path)
    if lock is None:
        lock = _WRITE_LOCKS.setdefault(path, _WriteLock(path))
    return lock


_KEPT_LOCK = threading.Lock()


class _KeptConnections:
    """One long-lived SQLAlchemy connection per thread and per transaction
    kind, for SQLite engines.

    A pool checkout, the ``Connection`` around it and the check-in cost about
    40 us, as much as an answer's own statements: a server thread instead
    keeps its connection between transactions.  An idle SQLite connection
    holds no lock and cannot go stale.  Connections of threads that ended are
    closed when a new thread registers.  Kept on the engine itself (not in a
    weak mapping, whose values would keep the engine alive), so they go when
    the engine does.
    """

    def __init__(self, engine: Engine, inherited=None):
        self.engines = {False: engine, True: engine.execution_options(**{_IMMEDIATE: True})}
        self.by_thread: dict = {}
        self.lock = threading.Lock()
        self.pid = os.getpid()
        # a forked child never touches (nor closes) its parent's connections
        self.inherited = inherited

    @staticmethod
    def of(engine: Engine) -> "_KeptConnections":
        kept = engine.__dict__.get("_caristudy_kept")
        if kept is None or kept.pid != os.getpid():
            with _KEPT_LOCK:
                kept = engine.__dict__.get("_caristudy_kept")
                if kept is None or kept.pid != os.getpid():
                    kept = engine.__dict__["_caristudy_kept"] = _KeptConnections(engine, kept)
        return kept

    def get(self, immediate: bool):
        """The thread's connection, or None when it is busy (a nested transaction)."""
        key = (threading.get_ident(), immediate)
        entry = self.by_thread.get(key)
        if entry is not None and entry[0] is threading.current_thread():
            conn = entry[1]
            if not (conn.closed or conn.invalidated):
                return None if conn.in_transaction() else conn
        conn = self.engines[immediate].connect()
        with self.lock:
            for other, (thread, old) in list(self.by_thread.items()):
                if not thread.is_alive() or other == key:
                    del self.by_thread[other]
                    old.close()
            self.by_thread[key] = (threading.current_thread(), conn)
        return conn

    def drop(self, conn) -> None:
        """Forget (and close) a connection an error may have left in a bad state."""
        with self.lock:
            for key, (_, kept) in list(self.by_thread.items()):
                if kept is conn:
                    del self.by_thread[key]
        conn.close()


@contextlib.contextmanager
def _transaction(engine: Engine, immediate: bool):
    kept = _KeptConnections.of(engine) if engine.dialect.name == "sqlite" else None
    conn = kept.get(immediate) if kept is not None else None
    if conn is None:  # PostgreSQL, or nested in another transaction of this thread: the pool
        with (kept.engines[immediate] if kept else engine).connect() as conn, conn.begin():
            yield conn
        return
    try:
        with conn.begin():
            yield conn
    except BaseException:
        if conn.invalidated or conn.in_transaction() or \
                conn.connection.dbapi_connection.in_transaction:
            kept.drop(conn)
        raise


@contextlib.contextmanager
def write_transaction(engine: Engine):
    """A connection in a write transaction (``BEGIN IMMEDIATE`` on SQLite, after
    taking the write lock), committed on success and rolled back on any exception."""
    with _write_lock(engine), _transaction(engine, immediate=True) as conn:
        yield conn


@contextlib.contextmanager
def read_transaction(engine: Engine):
    with _transaction(engine, immediate=False) as conn:
        yield conn


def alembic_config(engine: Engine):
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.set_main_option("sqlalchemy.url", engine.url.render_as_string(hide_password=False)
                        .replace("%", "%%"))
    cfg.attributes["engine"] = engine
    return cfg


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Bring the schema up to ``revision`` with Alembic (idempotent)."""
    from alembic import command

    check_connection(engine)
    command.upgrade(alembic_config(engine), revision)


def current_revision(engine: Engine) -> str | None:
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def check_connection(engine: Engine) -> None:
    """Raise ``BadInput`` (one line) when the database cannot be reached."""
    from sqlalchemy.exc import OperationalError

    try:
        with engine.connect():
            pass
    except OperationalError as exc:
        reason = str(exc.orig).strip().splitlines()[0] if exc.orig else str(exc)
        raise BadInput(f"cannot open database {engine.url.render_as_string()}: {reason}") from None


def check_schema(engine: Engine) -> None:
    """Raise ``BadInput`` if the database has not been migrated to the current head."""
    from alembic.script import ScriptDirectory

    check_connection(engine)
    head = ScriptDirectory.from_config(alembic_config(engine)).get_current_head()
    if not inspect(engine).has_table("alembic_version") or current_revision(engine) != head:
        raise BadInput(f"database {engine.url.render_as_string()} is not at schema revision "
                       f"{head}: run `caristudy admin migrate --db ...` or start `caristudy serve`")
