"""The hot-path SQL statements of the participant protocol, run on the raw
DB-API cursor in the dialect's parameter style.

SQLAlchemy's per-statement overhead was most of an answer's server time, so
the statements an enrolment or an answer runs under the write lock skip it;
everything else goes through SQLAlchemy Core.
"""
from __future__ import annotations

import functools
import re
from datetime import datetime

from sqlalchemy import text


class RawSql:
    """One statement, written with ``:name`` (dict rows) or ``?`` (tuple rows,
    cheaper to bind in bulk) placeholders, translated once for psycopg."""

    def __init__(self, sql: str):
        self.sqlite = sql
        self.pyformat = re.sub(r":(\w+)", r"%(\1)s", sql).replace("?", "%s")

    def cursor(self, conn):
        cur = conn.connection.dbapi_connection.cursor()
        return cur, (self.sqlite if conn.dialect.name == "sqlite" else self.pyformat)

    def execute(self, conn, params):
        cur, sql = self.cursor(conn)
        cur.execute(sql, params)
        return cur

    def executemany(self, conn, rows):
        cur, sql = self.cursor(conn)
        cur.executemany(sql, rows)
        return cur


@functools.lru_cache(maxsize=64)
def insert_sql(table: str, columns: tuple, returning: str | None = None) -> RawSql:
    sql = (f"INSERT INTO {table} ({', '.join(columns)}) "
           f"VALUES ({', '.join(':' + c for c in columns)})")
    return RawSql(sql + (f" RETURNING {returning}" if returning else ""))


def db_time(conn, value: datetime):
    """``value`` as the raw driver wants it: the text format SQLAlchemy's
    SQLite DateTime reads back, or the datetime itself for psycopg."""
    return value.isoformat(" ", "microseconds") if conn.dialect.name == "sqlite" else value


#: the participant columns :func:`study_app.protocol` reads, in this order
PARTICIPANT_COLUMNS = ("id", "study", "public_id", "status", "progress", "n_trials",
                       "demographics_done", "completed_at", "age", "gender", "completion_code",
                       "refusals", "refusals_since", "last_seen_at", "condition", "pilot")
PARTICIPANT = RawSql(f"SELECT {', '.join(PARTICIPANT_COLUMNS)} FROM participants "
                     "WHERE token_hash = :h")
PARTICIPANT_LOCK = RawSql(PARTICIPANT.sqlite + " FOR UPDATE")
PARTICIPANT_BY_TOKEN = RawSql(
    f"SELECT {', '.join('p.' + c for c in PARTICIPANT_COLUMNS)} FROM participants p "
    "JOIN participant_tokens t ON t.participant_id = p.id WHERE t.token_hash = :h")
PARTICIPANT_BY_TOKEN_LOCK = RawSql(PARTICIPANT_BY_TOKEN.sqlite + " FOR UPDATE OF p")
ADD_TOKEN = RawSql("INSERT INTO participant_tokens (participant_id, token_hash, created_at, "
                   "user_agent) VALUES (:p, :h, :now, :ua)")
SEEN = RawSql("UPDATE participants SET last_seen_at = :now WHERE id = :id")
PRUNE_ENROLMENTS = RawSql("DELETE FROM enrolments WHERE address = :a AND at < :since")
PRUNE_ALL_ENROLMENTS = RawSql("DELETE FROM enrolments WHERE at < :since")
COUNT_ENROLMENTS = RawSql("SELECT count(*) FROM enrolments WHERE address = :a")
ADD_ENROLMENT = RawSql("INSERT INTO enrolments (address, at) VALUES (:a, :now)")
TRIALS = text("SELECT id, idx, kind, attention FROM trials WHERE participant_id = :p "
              "ORDER BY idx")
ITEMS = text("SELECT i.trial_id, i.position, i.image_id FROM trial_items i "
             "JOIN trials t ON t.id = i.trial_id WHERE t.participant_id = :p")
ANSWER = RawSql("INSERT INTO answers (trial_id, participant_id, submission_id, rt_ms, "
                "received_at) VALUES (:t, :p, :s, :rt, :now) RETURNING id")
RANK = RawSql("INSERT INTO rank_values (answer_id, position, rank) VALUES (:a, :k, :v)")
LIKERT = RawSql("INSERT INTO likert_values (answer_id, statement, score) VALUES (:a, :k, :v)")
BY_EXTERNAL = RawSql("SELECT id, public_id, recruiter_session FROM participants "
                     "WHERE study = :s AND external_id = :e")
NEXT_SEQ = RawSql("SELECT COALESCE(MAX(seq) + 1, 0) FROM participants WHERE study = :s")
TRIAL = RawSql("INSERT INTO trials (participant_id, idx, kind, number, identity, method, "
               "repeat_of, attention) VALUES (?, ?, ?, ?, ?, ?, ?, ?)")
TRIAL_IDS = RawSql("SELECT id FROM trials WHERE participant_id = :p ORDER BY idx")
ITEM = RawSql("INSERT INTO trial_items (trial_id, position, image_id, identity, method) "
              "VALUES (?, ?, ?, ?, ?)")
FINISH_RANKS = RawSql(
    "SELECT t.idx, t.kind, t.repeat_of, a.rt_ms, i.method, r.rank FROM trials t "
    "JOIN answers a ON a.trial_id = t.id JOIN rank_values r ON r.answer_id = a.id "
    "JOIN trial_items i ON i.trial_id = t.id AND i.position = r.position "
    "WHERE t.participant_id = :p AND t.kind IN (:k1, :k2)")
FINISH_LIKERT = RawSql("SELECT l.statement, l.score FROM likert_values l "
                       "JOIN answers a ON a.id = l.answer_id WHERE a.participant_id = :p")
DEMOGRAPHICS = RawSql("UPDATE participants SET age = :age, gender = :gender, "
                      "demographics_done = :done, last_seen_at = :now WHERE id = :id")
COMPLETE = RawSql("UPDATE participants SET progress = :new, last_seen_at = :now, "
                  "status = :status, completed_at = :now, completion_code = :code, "
                  "attention_passed = :attention, retest_tau = :tau, flags = :flags, "
                  "excluded_reason = :reason WHERE id = :id AND progress = :old")
PROGRESS = RawSql("UPDATE participants SET progress = :new, last_seen_at = :now "
                  "WHERE id = :id AND progress = :old")
