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
    Owned by a :class:`Database`, with its :class:`_Checkpointer`; ``close()``
    closes the file descriptor and stops the checkpoint thread.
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

    def close(self) -> None:
        self.checkpointer.stop()
        with self.thread_lock:
            if self.fd is not None and self.pid == os.getpid():
                os.close(self.fd)
            self.fd = self.pid = None


class _Checkpointer:
    """WAL checkpoints of one SQLite file in a background thread.

    Left to SQLite, the commit that fills the WAL past 1,000 pages copies
    them into the database and fsyncs both files while it holds the write
    lock, and every other writer waits (~20 ms here, the answer endpoint's
    p99).  This thread runs ``PRAGMA wal_checkpoint(PASSIVE)`` every
    ``SQLITE_CHECKPOINT_INTERVAL_S`` instead, on its own connection, beside
    the writers; it ends after ``SQLITE_CHECKPOINT_IDLE_S`` without writes
    (the next write starts it again) or at ``stop()``, and if it cannot run,
    writers fall back to checkpointing themselves past
    ``SQLITE_WAL_AUTOCHECKPOINT_PAGES``.
    """

    def __init__(self, path: str):
        self.path = path
        self.lock = threading.Lock()
        self.thread = None
        self.pid = None
        self.writes = 0
        self.last_write = 0.0
        self.stopping = threading.Event()

    def wrote(self) -> None:
        self.writes += 1
        self.last_write = time.monotonic()
        if self.thread is None or self.pid != os.getpid():
            with self.lock:
                if self.stopping.is_set():
                    return
                if self.thread is None or self.pid != os.getpid():  # none yet, or forked
                    self.pid = os.getpid()
                    self.thread = threading.Thread(target=self._run, daemon=True,
                                                   name=f"wal-checkpoint {self.path}")
                    self.thread.start()

    def stop(self, timeout: float = SQLITE_BUSY_TIMEOUT_S) -> None:
        """End the thread (after a last checkpoint) and start no other."""
        with self.lock:
            self.stopping.set()
            thread = self.thread if self.pid == os.getpid() else None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)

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
                stopping = self.stopping.wait(SQLITE_CHECKPOINT_INTERVAL_S)
                with self.lock:
                    idle = time.monotonic() - self.last_write > SQLITE_CHECKPOINT_IDLE_S
                    if (idle or stopping) and self.thread is me:
                        self.thread = None
                if self.writes != done:
                    done = self.writes
                    try:
                        con.execute("PRAGMA wal_checkpoint(PASSIVE)")
                    except sqlite3.OperationalError:
                        pass  # busy (another process's checkpoint): the next round
                if idle or stopping:
                    return
        except sqlite3.Error:
            return  # left dead, as above
        finally:
            con.close()


class _KeptConnections:
    """One long-lived SQLAlchemy connection per thread and per transaction
    kind, for SQLite engines.

    A pool checkout, the ``Connection`` around it and the check-in cost about
    40 us, as much as an answer's own statements: a server thread instead
    keeps its connection between transactions.  An idle SQLite connection
    holds no lock and cannot go stale.  Connections of threads that ended are
    closed when a new thread registers; ``close()`` closes them all.
    """

    def __init__(self, engine: Engine):
        self.engines = {False: engine, True: engine.execution_options(**{_IMMEDIATE: True})}
        self.by_thread: dict = {}
        self.lock = threading.Lock()
        self.pid = os.getpid()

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

    def close(self) -> None:
        with self.lock:
            kept, self.by_thread = list(self.by_thread.values()), {}
        if self.pid != os.getpid():
            return  # a forked child never touches (nor closes) its parent's connections
        for _, conn in kept:
            conn.close()


class Database:
    """An engine and what a process keeps for it: for SQLite the write lock,
    the checkpoint thread and the connections kept per thread.

    The app owns one (``app.extensions["caristudy"].db``); ``close()`` stops
    the checkpoint thread, closes the lock file and the kept connections and
    disposes of the engine's pool.  A forked process builds its own kept
    connections and lock descriptor on first use.
    """

    def __init__(self, engine: Engine):
        self.engine = engine
        self.sqlite = engine.dialect.name == "sqlite"
        self.write_lock = _WriteLock(engine.url.database) if self.sqlite else None
        self._kept = _KeptConnections(engine) if self.sqlite else None
        self._kept_lock = threading.Lock()
        self.closed = False

    @classmethod
    def open(cls, db, *, sqlite_synchronous: str = "NORMAL") -> "Database":
        return cls(make_engine(db, sqlite_synchronous=sqlite_synchronous))

    def kept(self) -> "_KeptConnections | None":
        kept = self._kept
        if kept is not None and kept.pid != os.getpid():
            with self._kept_lock:
                if self._kept.pid != os.getpid():  # forked: the parent's stay untouched
                    self._kept = _KeptConnections(self.engine)
                kept = self._kept
        return kept

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self.write_lock is not None:
            self.write_lock.close()
        if self._kept is not None:
            self._kept.close()
        self.engine.dispose()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _engine_of(target) -> Engine:
    return target.engine if isinstance(target, Database) else target


@contextlib.contextmanager
def _transaction(target, immediate: bool):
    kept = target.kept() if isinstance(target, Database) else None
    conn = kept.get(immediate) if kept is not None else None
    if conn is None:  # PostgreSQL, a bare engine, or nested in another transaction: the pool
        engine = _engine_of(target)
        if immediate and engine.dialect.name == "sqlite":
            engine = engine.execution_options(**{_IMMEDIATE: True})
        with engine.connect() as conn, conn.begin():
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
def write_transaction(target):
    """A connection in a write transaction (``BEGIN IMMEDIATE`` on SQLite, after
    taking the write lock), committed on success and rolled back on any exception.

    ``target`` is a :class:`Database` (kept connections, write lock,
    background checkpoints) or a bare engine (a one-off command: a pooled
    connection; SQLite's busy handler queues it behind the servers' writers).
    """
    lock = target.write_lock if isinstance(target, Database) else None
    with (lock or contextlib.nullcontext()), _transaction(target, immediate=True) as conn:
        yield conn


@contextlib.contextmanager
def read_transaction(target):
    """A connection in a read transaction; ``target`` as for :func:`write_transaction`."""
    with _transaction(target, immediate=False) as conn:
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
