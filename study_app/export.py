"""Export of the answers as the contract CSVs of ../shared/DESIGN.md.

``rankings.csv``: participant, trial, identity, method, position, rank, rt_ms
``likert.csv``: participant, method, statement, score, rt_ms
``participants.csv``: participant, status, started_at, completed_at, age, gender
Further columns follow the named ones.  Practice and repeated trials and the
instructed-response item never enter rankings.csv / likert.csv; their
results are columns of participants.csv.

``datapackage.json`` beside them is a Frictionless Data Package
(docs/own_study_interfaces.md): a table schema for each CSV and, under
``design``, the study's methods (the stimulus set's methods.json entries),
statements, scale and the study file's digest.  The server records each
study's design in the database when it starts (:func:`record_designs`), so
that the export, which reads only the database, can write it.
"""
from __future__ import annotations

import json
from datetime import datetime, timedelta, timezone
from importlib import metadata
from pathlib import Path

import pandas as pd
from sqlalchemy import and_, select
from sqlalchemy.engine import Engine

from caristudy_common import contract
from caristudy_common.errors import BadInput

from .constants import (ALL_STATUSES, ATTENTION_STATEMENT, COMPLETED, IN_PROGRESS, LIKERT,
                        RANKING, TIMED_OUT)
from .db import Database, check_schema, make_engine, read_transaction
from .settings import TIMEOUT_SETTING, set_setting_if_changed
from .versions import recorded_versions
from .models import (answers, likert_values, participants, rank_values, settings, trial_items,
                     trials)

RANKING_COLUMNS = list(contract.RANKINGS_COLUMNS)
LIKERT_COLUMNS = list(contract.LIKERT_COLUMNS)
PARTICIPANT_COLUMNS = list(contract.PARTICIPANTS_COLUMNS)
PARTICIPANT_EXTRA = ["study", "external_id", "prolific_pid", "prolific_study_id",
                     "prolific_session_id", "worker_id", "assignment_id", "hit_id",
                     "attention_passed", "retest_tau", "flags", "excluded_reason",
                     "duration_s", "answered", "n_pages", "completion_code"]
TABLES = ("rankings", "likert", "participants")
#: what follows the named columns of every CSV: the design version the
#: participant took, then (studies with [[conditions]]) the condition
VERSION_COLUMN, CONDITION_COLUMN, PILOT_COLUMN = "study_version", "condition", "pilot"
#: written when the study has them
OPTIONAL_TABLES = ("pairwise",)


def _iso(value):
    return "" if value is None or pd.isna(value) else pd.Timestamp(value).strftime(
        "%Y-%m-%dT%H:%M:%SZ")


def _engine(db):
    if isinstance(db, (Engine, Database)):
        return db
    engine = make_engine(db)
    check_schema(engine)
    return engine


def load_tables(db, include_all: bool = False, study: str | None = None,
                include_pilot: bool = False, now=None) -> dict:
    """The three export tables as DataFrames.

    Parameters
    ----------
    db : SQLAlchemy URL, SQLite file path, Engine or :class:`~study_app.db.Database`.
    include_all : also participants who are in progress, withdrawn, excluded
        or timed out.
    study : only this study slug (default: every study in the database).
    include_pilot : also the admins' pilot walks through the study (``pilot``
        is true in participants.csv).
    now : the time (naive UTC) a session in progress is judged timed out at
        (default: now); a study's time-out is the one the server last started with.

    Every table has ``study_version`` after the contract's columns, then
    ``condition`` when a study exported has conditions; participants.csv
    then has ``pilot``.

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
    if not include_pilot:
        keep.append(participants.c.pilot.is_(False))
    p = participants.c
    with read_transaction(engine) as conn:
        prows = conn.execute(select(participants).where(*keep)
                             .order_by(p.study, p.seq)).mappings().all()
        prows = _with_time_outs(conn, prows, now)
        rrows = conn.execute(
            select(p.public_id.label("participant"), trials.c.number.label("trial"),
                   trials.c.identity, trial_items.c.method, rank_values.c.position,
                   rank_values.c.rank, answers.c.rt_ms, p.study_version, p.condition,
                   p.study)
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
                   p.study_version, p.condition, p.study, trials.c.number.label("page"))
            .select_from(participants)
            .join(trials, trials.c.participant_id == p.id)
            .join(answers, answers.c.trial_id == trials.c.id)
            .join(likert_values, likert_values.c.answer_id == answers.c.id)
            .where(trials.c.kind == LIKERT, likert_values.c.statement != ATTENTION_STATEMENT,
                   *keep)
            .order_by(p.study, p.seq, trials.c.number, likert_values.c.statement)).all()
        pairwise = pairwise_table(conn, include_all, study)
    lead = [VERSION_COLUMN, CONDITION_COLUMN]
    rankings = pd.DataFrame(rrows, columns=RANKING_COLUMNS + lead + ["study"])
    likert = pd.DataFrame(lrows, columns=LIKERT_COLUMNS + lead + ["study", "page"])
    for df, cols in ((rankings, ["trial", "position", "rank", "rt_ms", VERSION_COLUMN]),
                     (likert, ["score", "rt_ms", "page", VERSION_COLUMN])):
        for c in cols:
            df[c] = df[c].astype("int64")
    people_df = _people(prows)
    if not (any(r["condition"] for r in prows) or _has_conditions(engine, study)):
        rankings, likert, people_df = (df.drop(columns=CONDITION_COLUMN)
                                       for df in (rankings, likert, people_df))
    else:
        for df in (rankings, likert):
            df[CONDITION_COLUMN] = df[CONDITION_COLUMN].fillna("")
    out = {"rankings": rankings, "likert": likert, "participants": people_df}
    if len(pairwise):
        out["pairwise"] = _pairwise_of(pairwise, people_df)
    return out


def _pairwise_of(pairwise: pd.DataFrame, people: pd.DataFrame) -> pd.DataFrame:
    """``pairwise`` restricted to the exported ``people`` (so pilots stay out unless
    asked for), with their ``study_version`` (and ``condition``) after the
    contract's columns, as in the other tables."""
    lead = [c for c in (VERSION_COLUMN, CONDITION_COLUMN) if c in people.columns]
    keys = ["participant", "study"]
    df = pairwise.merge(people[keys + lead], on=keys, how="inner", validate="many_to_one")
    named = list(pairwise.columns[:7])
    return df[named + lead + [c for c in pairwise.columns if c not in named]]


def _with_time_outs(conn, prows, now=None) -> list:
    """``prows`` with the sessions in progress past their study's time-out (as the
    server last started it) shown ``timed_out``: the row itself is marked at the
    server's next enrolment, the export need not wait for one."""
    timeouts = {}
    for key, value in conn.execute(select(settings.c.key, settings.c.value).where(
            settings.c.key.like(TIMEOUT_SETTING.format(slug="%")))):
        if value:
            timeouts[key.split(":", 1)[1]] = timedelta(minutes=float(value))
    if not timeouts:
        return list(prows)
    now = now or datetime.now(timezone.utc).replace(tzinfo=None)
    out = []
    for r in prows:
        r = dict(r)
        limit, seen = timeouts.get(r["study"]), r["last_seen_at"]
        if isinstance(seen, str):
            seen = datetime.fromisoformat(seen)
        if r["status"] == IN_PROGRESS and limit is not None and seen is not None \
                and now - seen > limit:
            r["status"] = TIMED_OUT
        out.append(r)
    return out


def _people(prows) -> pd.DataFrame:
    """participants.csv's table from the participant rows."""
    people = []
    for r in prows:
        duration = ((r["completed_at"] - r["started_at"]).total_seconds()
                    if r["completed_at"] else None)
        people.append({
            "participant": r["public_id"], "status": r["status"],
            "started_at": _iso(r["started_at"]), "completed_at": _iso(r["completed_at"]),
            "age": r["age"], "gender": r["gender"] or "",
            VERSION_COLUMN: r["study_version"], CONDITION_COLUMN: r["condition"] or "",
            PILOT_COLUMN: "true" if r["pilot"] else "false", "study": r["study"],
            **{c: r[c] or "" for c in PARTICIPANT_EXTRA[1:8]},
            "attention_passed": r["attention_passed"], "retest_tau": r["retest_tau"],
            "flags": r["flags"] or "", "excluded_reason": r["excluded_reason"] or "",
            "duration_s": duration, "answered": r["progress"], "n_pages": r["n_trials"],
            "completion_code": r["completion_code"] or ""})
    people_df = pd.DataFrame(people, columns=PARTICIPANT_COLUMNS + [
        VERSION_COLUMN, CONDITION_COLUMN, PILOT_COLUMN] + PARTICIPANT_EXTRA)
    people_df[VERSION_COLUMN] = people_df[VERSION_COLUMN].astype("int64")
    people_df["age"] = people_df["age"].astype("Int64")
    people_df["attention_passed"] = people_df["attention_passed"].astype("boolean")
    people_df["retest_tau"] = people_df["retest_tau"].astype("Float64")
    people_df["duration_s"] = people_df["duration_s"].astype("Float64").round(1)
    return people_df


def _has_conditions(engine, study: str | None) -> bool:
    """Whether a recorded design (of ``study``, else any) has conditions."""
    designs = recorded_designs(engine)
    return any(d.get("conditions") for slug, d in designs.items()
               if study is None or slug == study)


def pairwise_table(conn, include_all: bool = False, study: str | None = None) -> pd.DataFrame:
    """``pairwise.csv``'s rows (study_app/pairwise.py): the contract's columns, then
    ``chosen_position`` (1 left, 2 right, 0 no difference: ``chosen`` empty) and ``study``."""
    from .pairwise import answers_frame

    where, params = ["1 = 1"], {}
    if not include_all:
        where.append("p.status = :completed")
        params["completed"] = COMPLETED
    if study is not None:
        where.append("p.study = :study")
        params["study"] = study
    df = answers_frame(conn, "WHERE " + " AND ".join(where), params)
    return df.drop(columns=["status"])


def _tables_of(tables: dict) -> tuple:
    """The tables to write: the three, and ``pairwise`` where the export has it."""
    return TABLES + tuple(n for n in OPTIONAL_TABLES if n in tables)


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
    for name in _tables_of(tables):
        paths[name] = out / f"{name}.csv"
        to_csv(tables[name], paths[name])
    return paths


def export(db, out, include_all: bool = False, study: str | None = None,
           include_pilot: bool = False) -> dict:
    """Load the tables from ``db`` and write the three CSVs and ``datapackage.json``
    to ``out``; returns name -> path (``"datapackage"`` included)."""
    tables = load_tables(db, include_all=include_all, study=study, include_pilot=include_pilot)
    designs = recorded_designs(db)
    if "pairwise" not in tables and any(
            "part1" in d for s, d in designs.items() if study is None or s == study):
        with read_transaction(_engine(db)) as conn:  # a pairwise study, no answers yet
            tables["pairwise"] = _pairwise_of(pairwise_table(conn, include_all, study),
                                              tables["participants"])
    paths = write_csvs(tables, out)
    paths["datapackage"] = write_datapackage(tables, out, designs, study,
                                             versions=recorded_versions(_engine(db)))
    return paths


# ------------------------------------------------------------ data package
#: settings key under which the server records a study's design (JSON)
DESIGN_SETTING = "design:{slug}"
DATAPACKAGE = contract.DATAPACKAGE_FILE
DATAPACKAGE_FORMAT = 1
ISO_FORMAT = "%Y-%m-%dT%H:%M:%SZ"

#: What the contract's columns (and the further ones) hold: name -> (type, description).
COLUMN_DOCS = {
    "participant": ("string", "participant id (<study slug>-<number>)"),
    "trial": ("integer", "Part 1 trial number (1 = first ranking page the participant saw)"),
    "identity": ("string", "identity of the face"),
    "method": ("string", "method id (see design.methods)"),
    "position": ("integer", "position of the caricature on the page (1 = A)"),
    "rank": ("integer", "rank the participant gave (1 = best)"),
    "rt_ms": ("integer", "response time of the page in milliseconds"),
    "statement": ("string", "statement id (see design.statements)"),
    "score": ("integer", "answer on the scale (1 = the first label, see design.scale)"),
    "status": ("string", "in_progress, completed, withdrawn, excluded or timed_out"),
    "study_version": ("integer", "the study's design version the participant took "
                                 "(see versions)"),
    "condition": ("string", "the participant's between-subject condition (see conditions)"),
    "pilot": ("boolean", "an admin's pilot walk through the study (exported only with "
                         "--include-pilot)"),
    "started_at": ("datetime", "consent time, UTC"),
    "completed_at": ("datetime", "time of the last answer, UTC (empty: not finished)"),
    "age": ("integer", "age in years (empty: not given)"),
    "gender": ("string", "gender (empty: not given)"),
    "study": ("string", "study slug"),
    "page": ("integer", "Part 2 page number"),
    "external_id": ("string", "recruiter id (PROLIFIC_PID: or workerId:)"),
    "attention_passed": ("boolean", "instructed-response item answered as instructed "
                                    "(empty: the study has none)"),
    "retest_tau": ("number", "Kendall's tau of the repeated trial (empty: none)"),
    "flags": ("string", "quality flags, comma-separated"),
    "excluded_reason": ("string", "why the participant is excluded"),
    "duration_s": ("number", "seconds from consent to the last answer"),
    "answered": ("integer", "pages answered"),
    "n_pages": ("integer", "pages of the participant's plan"),
    "completion_code": ("string", "completion code shown on the debrief page"),
    "left": ("string", "method shown on the left of a pairwise trial"),
    "right": ("string", "method shown on the right of a pairwise trial"),
    "chosen": ("string", "the method chosen as the better caricature (empty: no difference)"),
    "chosen_position": ("integer", "1 = left chosen, 2 = right, 0 = no difference"),
}
PRIMARY_KEYS = {"rankings": ["participant", "trial", "position"],
                "likert": ["participant", "method", "statement"],
                "participants": ["participant"],
                "pairwise": ["participant", "trial"]}


def record_designs(db, studies) -> None:
    """Store each study's :meth:`~study_app.study.Study.design` in the
    ``settings`` table (written only when it changed), for the export."""
    for study in studies:
        set_setting_if_changed(db, DESIGN_SETTING.format(slug=study.slug),
                               json.dumps(study.design(), sort_keys=True))


def recorded_designs(db) -> dict:
    """slug -> design of every study a server recorded in ``db``."""
    prefix = DESIGN_SETTING.format(slug="")
    with read_transaction(_engine(db)) as conn:
        rows = conn.execute(select(settings.c.key, settings.c.value)
                            .where(settings.c.key.like(prefix + "%"))).all()
    return {key[len(prefix):]: json.loads(value) for key, value in rows}


def _field(name: str, dtype) -> dict:
    kind, description = COLUMN_DOCS.get(name, (None, ""))
    if kind is None:
        if pd.api.types.is_bool_dtype(dtype):
            kind = "boolean"
        elif pd.api.types.is_integer_dtype(dtype):
            kind = "integer"
        elif pd.api.types.is_float_dtype(dtype):
            kind = "number"
        else:
            kind = "string"
    out = {"name": name, "type": kind}
    if kind == "datetime":
        out["format"] = ISO_FORMAT
    if kind == "boolean":
        out["trueValues"], out["falseValues"] = (
            (["true"], ["false"]) if name == PILOT_COLUMN else (["True"], ["False"]))
    if description:
        out["description"] = description
    return out


def table_schema(name: str, table: pd.DataFrame, designs: list) -> dict:
    """The Table Schema of ``<name>.csv`` as :func:`write_csvs` writes ``table``."""
    fields = [_field(c, table[c].dtype) for c in table.columns]
    by_name = {f["name"]: f for f in fields}
    constraints = {"rt_ms": {"minimum": 0}, "trial": {"minimum": 1}, "page": {"minimum": 1},
                   "status": {"enum": list(ALL_STATUSES)}}
    if designs:
        k = max(len(d["methods"]) for d in designs)
        points = max(d["scale"]["max"] for d in designs)
        constraints.update(position={"minimum": 1, "maximum": k},
                           rank={"minimum": 1, "maximum": k},
                           score={"minimum": 1, "maximum": points})
        if name == "rankings":
            constraints["method"] = {"enum": sorted({m["id"] for d in designs
                                                     for m in d["methods"]})}
        if name == "pairwise":
            ids = sorted({m["id"] for d in designs for m in d["methods"]})
            constraints.update(left={"enum": ids}, right={"enum": ids},
                               chosen={"enum": ids}, chosen_position={"enum": [0, 1, 2]})
        if name == "likert":
            constraints["statement"] = {"enum": sorted({s["id"] for d in designs
                                                        for s in d["statements"]})}
    for column, rule in constraints.items():
        if column in by_name:
            by_name[column]["constraints"] = rule
    schema = {"fields": fields, "missingValues": [""], "primaryKey": PRIMARY_KEYS[name]}
    if name in ("rankings", "likert", "pairwise"):
        schema["foreignKeys"] = [{"fields": "participant", "reference": {
            "resource": "participants", "fields": "participant"}}]
    return schema


def _version() -> str | None:
    try:
        return metadata.version("caricature-study")
    except metadata.PackageNotFoundError:
        return None


def datapackage(tables: dict, designs: dict, study: str | None = None,
                versions: list | None = None) -> dict:
    """The ``datapackage.json`` of the CSVs written from ``tables``.

    ``designs``: slug -> design (:func:`recorded_designs`).  With one study in
    the export (``study``, else the one slug in the tables, else the one
    recorded design) its design goes under ``design``; with several, each
    under ``designs`` by slug.  ``versions`` (:func:`~study_app.versions.
    recorded_versions`) gives ``versions``: each design version of the one
    study (version, digest, design, created_at); ``conditions`` is the
    design's between-subject conditions (an empty list for none).
    """
    slugs = ([study] if study is not None else
             sorted(set(tables["participants"]["study"])) or sorted(designs))
    used = {s: designs[s] for s in slugs if s in designs}
    resources = [{"name": name, "path": f"{name}.csv", "profile": "tabular-data-resource",
                  "format": "csv", "mediatype": "text/csv", "encoding": "utf-8",
                  "schema": table_schema(name, tables[name], list(used.values()))}
                 for name in _tables_of(tables)]
    package = {"profile": "tabular-data-package",
               "name": slugs[0] if len(slugs) == 1 else "caristudy-export",
               "title": (used[slugs[0]]["title"] if len(slugs) == 1 and slugs[0] in used
                         else "caristudy export"),
               "resources": resources,
               "software": {"caricature-study": _version()}}
    if len(slugs) == 1 and slugs[0] in used:
        package["design"] = used[slugs[0]]
        package["conditions"] = used[slugs[0]].get("conditions", [])
    elif len(used) > 1:
        package["designs"] = used
    if len(slugs) == 1 and versions is not None:
        package["versions"] = [{k: v[k] for k in ("version", "digest", "design", "created_at")}
                               for v in versions if v["study"] == slugs[0]]
    return package


def write_datapackage(tables: dict, out, designs: dict, study: str | None = None,
                      versions: list | None = None) -> Path:
    """Write ``datapackage.json`` into ``out`` (beside :func:`write_csvs`' files)."""
    path = Path(out) / DATAPACKAGE
    path.write_text(json.dumps(datapackage(tables, designs, study, versions), indent=2,
                               ensure_ascii=False) + "\n", encoding="utf-8")
    return path
