"""SQLite storage details: WAL checkpoints in the background, off the write lock,
and the connections each thread keeps between transactions."""
from __future__ import annotations

import shutil
import sqlite3
import threading
import time

import pytest

from study_app import db


@pytest.fixture
def database(tmp_path, monkeypatch):
    """(path, Database) of a fresh study database whose checkpoints run every 50 ms."""
    monkeypatch.setattr(db, "SQLITE_CHECKPOINT_INTERVAL_S", 0.05)
    path = tmp_path / "study.db"
    database = db.Database.open(path)
    db.upgrade(database.engine)
    yield path, database
    database.close()


def _write_rows(engine, n, start=0):
    for i in range(start, start + n):
        with db.write_transaction(engine) as conn:
            conn.exec_driver_sql("INSERT INTO settings (key, value) VALUES (?, ?)", (f"k{i}", "v"))


def _wait(predicate, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def _rows_in_main_file(path, tmp_path):
    """Rows readable from the database file alone (without its WAL): what was checkpointed."""
    copy = tmp_path / "copy.db"
    shutil.copyfile(path, copy)
    con = sqlite3.connect(copy)
    try:
        return con.execute("SELECT count(*) FROM settings WHERE key LIKE 'k%'").fetchone()[0]
    except sqlite3.OperationalError:  # not even the schema is in the file yet
        return 0
    finally:
        con.close()


def test_writes_reach_the_database_file_through_the_background_checkpoint(database, tmp_path):
    path, engine = database
    _write_rows(engine, 30)
    # far below the writers' own threshold: only the background thread checkpoints
    assert db.SQLITE_WAL_AUTOCHECKPOINT_PAGES > 100
    assert _wait(lambda: _rows_in_main_file(path, tmp_path) == 30, timeout=10)
    with engine.engine.connect() as conn:
        assert conn.exec_driver_sql("pragma wal_autocheckpoint").scalar() == \
            db.SQLITE_WAL_AUTOCHECKPOINT_PAGES


def test_the_checkpoint_thread_stops_when_idle_and_restarts_with_the_next_write(
        database, tmp_path, monkeypatch):
    monkeypatch.setattr(db, "SQLITE_CHECKPOINT_IDLE_S", 0.2)
    path, engine = database
    checkpointer = engine.write_lock.checkpointer
    _write_rows(engine, 1)
    first = checkpointer.thread
    assert first is not None and first.is_alive()
    assert _wait(lambda: not first.is_alive(), timeout=10)
    assert checkpointer.thread is None
    _write_rows(engine, 5, start=1)
    assert checkpointer.thread is not None and checkpointer.thread is not first
    assert _wait(lambda: _rows_in_main_file(path, tmp_path) == 6, timeout=10)


def test_the_checkpoint_thread_never_recreates_a_removed_database(database, tmp_path):
    path, engine = database
    checkpointer = engine.write_lock.checkpointer
    _write_rows(engine, 1)
    engine.engine.dispose()
    for suffix in ("", "-wal", "-shm"):
        (tmp_path / f"study.db{suffix}").unlink(missing_ok=True)
    checkpointer.thread = None
    checkpointer.wrote()  # a new thread that finds no database
    assert _wait(lambda: not checkpointer.thread.is_alive(), timeout=10)
    assert not path.exists()


# ------------------------------------------------------- kept connections
def _dbapi(conn):
    return conn.connection.dbapi_connection


def test_a_thread_keeps_its_connections_between_transactions(database):
    _, engine = database
    with db.write_transaction(engine) as conn:
        first_write = _dbapi(conn)
    with db.write_transaction(engine) as conn:
        assert _dbapi(conn) is first_write
    with db.read_transaction(engine) as conn:
        first_read = _dbapi(conn)
        assert first_read is not first_write  # reads never hold BEGIN IMMEDIATE
        with db.read_transaction(engine) as inner:  # nested: a connection of its own
            assert _dbapi(inner) is not first_read
    with db.read_transaction(engine) as conn:
        assert _dbapi(conn) is first_read


def test_a_failed_transaction_is_rolled_back_and_the_next_one_works(database):
    _, engine = database
    _write_rows(engine, 1)
    with pytest.raises(RuntimeError):
        with db.write_transaction(engine) as conn:
            conn.exec_driver_sql("INSERT INTO settings (key, value) VALUES ('lost', 'v')")
            raise RuntimeError("the request failed half-way")
    with pytest.raises(Exception, match="UNIQUE"):
        with db.write_transaction(engine) as conn:
            conn.exec_driver_sql("INSERT INTO settings (key, value) VALUES ('k0', 'again')")
    _write_rows(engine, 1, start=1)
    with db.read_transaction(engine) as conn:
        keys = [k for (k,) in conn.exec_driver_sql("SELECT key FROM settings WHERE key LIKE 'k%' "
                                                   "OR key = 'lost' ORDER BY key")]
    assert keys == ["k0", "k1"]


def test_connections_of_threads_that_ended_are_closed(database):
    _, engine = database
    seen = []

    def work():
        with db.write_transaction(engine) as conn:
            seen.append(conn)

    first = threading.Thread(target=work)
    first.start()
    first.join()
    assert not seen[0].closed
    second = threading.Thread(target=work)
    second.start()
    second.join()
    assert seen[0].closed and not seen[1].closed


# ------------------------------------------------------- owned and closed
def test_close_stops_the_checkpoint_thread_and_closes_the_lock_file_and_connections(tmp_path):
    import os

    database = db.Database.open(tmp_path / "study.db")
    db.upgrade(database.engine)
    with db.write_transaction(database) as conn:
        kept = conn
    thread = database.write_lock.checkpointer.thread
    fd = database.write_lock.fd
    assert thread.is_alive() and not kept.closed
    os.fstat(fd)  # open
    database.close()
    assert not thread.is_alive()
    assert kept.closed
    with pytest.raises(OSError):
        os.fstat(fd)
    assert database.engine.pool.checkedout() == 0


def test_two_databases_on_one_file_share_nothing_in_process(tmp_path):
    first, second = db.Database.open(tmp_path / "a.db"), db.Database.open(tmp_path / "a.db")
    try:
        assert first.write_lock is not second.write_lock
        db.upgrade(first.engine)
        with db.write_transaction(first) as conn:
            conn.exec_driver_sql("INSERT INTO settings (key, value) VALUES ('a', '1')")
        first.close()
        with db.read_transaction(second) as conn:  # unaffected by the other's close
            assert conn.exec_driver_sql("SELECT value FROM settings WHERE key = 'a'").scalar() == "1"
    finally:
        first.close()
        second.close()
