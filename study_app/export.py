"""Export of the answers as the contract CSVs of ../shared/DESIGN.md.

``rankings.csv``: participant, trial, identity, method, position, rank, rt_ms
``likert.csv``: participant, method, statement, score, rt_ms
``participants.csv``: participant, status, started_at, completed_at, age, gender
Further columns follow the named ones.  Practice and repeated trials and the
instructed-response item never enter rankings.csv / likert.csv; their
results are columns of participants.csv.
"""
from __future__ import annotations

from pathlib import Path

import pandas as pd
from sqlalchemy import and_, select
from sqlalchemy.engine import Engine

from caristudy_common import contract
from caristudy_common.errors import BadInput

from .constants import ATTENTION_STATEMENT, COMPLETED, LIKERT, RANKING
from .db import Database, check_schema, make_engine, read_transaction
from .models import answers, likert_values, participants, rank_values, trial_items, trials

RANKING_COLUMNS = list(contract.RANKINGS_COLUMNS)
LIKERT_COLUMNS = list(contract.LIKERT_COLUMNS)
PARTICIPANT_COLUMNS = list(contract.PARTICIPANTS_COLUMNS)
PARTICIPANT_EXTRA = ["study", "external_id", "prolific_pid", "prolific_study_id",
                     "prolific_session_id", "worker_id", "assignment_id", "hit_id",
                     "attention_passed", "retest_tau", "flags", "excluded_reason",
                     "duration_s", "answered", "n_pages", "completion_code"]
TABLES = ("rankings", "likert", "participants")


def _iso(value):
    return "" if value is None or pd.isna(value) else pd.Timestamp(value).strftime(
        "%Y-%m-%dT%H:%M:%SZ")


def _engine(db):
    if isinstance(db, (Engine, Database)):
        return db
    engine = make_engine(db)
    check_schema(engine)
    return engine


def load_tables(db, include_all: bool = False, study: str | None = None) -> dict:
    """The three export tables as DataFrames.

    Parameters
    ----------
    db : SQLAlchemy URL, SQLite file path, Engine or :class:`~study_app.db.Database`.
    include_all : also participants who are in progress, withdrawn or excluded.
    study : only this study slug (default: every study in the database).

    Returns
    -------
    dict with keys ``"rankings"``, ``"likert"``, ``"participants"``; each a
    DataFrame whose first columns are the contract's, in order.
    """
    if isinstance(db, (str, Path)) and "://" not in str(db) and not Path(db).is_file():
        raise BadInput(f"database file {str(db)!r} does not exist")
    engine = _engine(db)
    keep = []
    if not include_all:
        keep.append(participants.c.status == COMPLETED)
    if study is not None:
        keep.append(participants.c.study == study)
    p = participants.c
    with read_transaction(engine) as conn:
        prows = conn.execute(select(participants).where(*keep)
                             .order_by(p.study, p.seq)).mappings().all()
        rrows = conn.execute(
            select(p.public_id.label("participant"), trials.c.number.label("trial"),
                   trials.c.identity, trial_items.c.method, rank_values.c.position,
                   rank_values.c.rank, answers.c.rt_ms, p.study)
            .select_from(participants)
            .join(trials, trials.c.participant_id == p.id)
            .join(answers, answers.c.trial_id == trials.c.id)
            .join(rank_values, rank_values.c.answer_id == answers.c.id)
            .join(trial_items, and_(trial_items.c.trial_id == trials.c.id,
                                    trial_items.c.position == rank_values.c.position))
            .where(trials.c.kind == RANKING, *keep)
            .order_by(p.study, p.seq, trials.c.number, rank_values.c.position)).all()
        lrows = conn.execute(
            select(p.public_id.label("participant"), trials.c.method,
                   likert_values.c.statement, likert_values.c.score, answers.c.rt_ms,
                   p.study, trials.c.number.label("page"))
            .select_from(participants)
            .join(trials, trials.c.participant_id == p.id)
            .join(answers, answers.c.trial_id == trials.c.id)
            .join(likert_values, likert_values.c.answer_id == answers.c.id)
            .where(trials.c.kind == LIKERT, likert_values.c.statement != ATTENTION_STATEMENT,
                   *keep)
            .order_by(p.study, p.seq, trials.c.number, likert_values.c.statement)).all()
    rankings = pd.DataFrame(rrows, columns=RANKING_COLUMNS + ["study"])
    likert = pd.DataFrame(lrows, columns=LIKERT_COLUMNS + ["study", "page"])
    for df, cols in ((rankings, ["trial", "position", "rank", "rt_ms"]),
                     (likert, ["score", "rt_ms", "page"])):
        for c in cols:
            df[c] = df[c].astype("int64")
    people = []
    for r in prows:
        duration = ((r["completed_at"] - r["started_at"]).total_seconds()
                    if r["completed_at"] else None)
        people.append({
            "participant": r["public_id"], "status": r["status"],
            "started_at": _iso(r["started_at"]), "completed_at": _iso(r["completed_at"]),
            "age": r["age"], "gender": r["gender"] or "", "study": r["study"],
            **{c: r[c] or "" for c in PARTICIPANT_EXTRA[1:8]},
            "attention_passed": r["attention_passed"], "retest_tau": r["retest_tau"],
            "flags": r["flags"] or "", "excluded_reason": r["excluded_reason"] or "",
            "duration_s": duration, "answered": r["progress"], "n_pages": r["n_trials"],
            "completion_code": r["completion_code"] or ""})
    people_df = pd.DataFrame(people, columns=PARTICIPANT_COLUMNS + PARTICIPANT_EXTRA)
    people_df["age"] = people_df["age"].astype("Int64")
    people_df["attention_passed"] = people_df["attention_passed"].astype("boolean")
    people_df["retest_tau"] = people_df["retest_tau"].astype("Float64")
    people_df["duration_s"] = people_df["duration_s"].astype("Float64").round(1)
    return {"rankings": rankings, "likert": likert, "participants": people_df}


#: First characters that make a spreadsheet read a cell as a formula (OWASP
#: "CSV injection"); such cells are written with a leading single quote.
FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")


def _neutral(value):
    if not isinstance(value, str):
        return value
    if value.startswith(FORMULA_STARTS):
        value = "'" + value
    # a bare CR is not quoted by the csv writer (Python 3.11) and splits the row
    return value.replace("\r\n", "\n").replace("\r", "\n") if "\r" in value else value


def csv_safe(table: pd.DataFrame) -> pd.DataFrame:
    """``table`` with every text cell a spreadsheet would run as a formula
    prefixed by ``'`` (numbers, negative ones included, are left alone), and
    carriage returns inside cells written as line feeds (which are quoted)."""
    out = table.copy()
    for column in out.columns:
        if out[column].dtype == object or pd.api.types.is_string_dtype(out[column]):
            out[column] = out[column].map(_neutral)
    return out


def to_csv(table: pd.DataFrame, target=None):
    """Write ``table`` as CSV (to a path or buffer; a string when ``target`` is None),
    neutralised by :func:`csv_safe`: every CSV the study app writes goes through here."""
    return csv_safe(table).to_csv(target, index=False)


def write_csvs(tables: dict, out) -> dict:
    """Write ``tables`` (from :func:`load_tables`) as ``<name>.csv`` in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name in TABLES:
        paths[name] = out / f"{name}.csv"
        to_csv(tables[name], paths[name])
    return paths


def export(db, out, include_all: bool = False, study: str | None = None) -> dict:
    """Load the tables from ``db`` and write the three CSVs to ``out``."""
    return write_csvs(load_tables(db, include_all=include_all, study=study), out)
