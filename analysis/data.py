"""Study answers: read the export CSVs (or a database) and validate them.

The three tables follow the export contract of ../shared/DESIGN.md.  Every
problem found is a :class:`caristudy_common.errors.BadInput` naming the file, the
line (1 = header) and what is wrong.  Validation is vectorised: reading and
checking 10,000 participants (600,000 ranking rows) takes about a second.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.constants import (CSV_COLUMNS, LIKERT_FILE, LIKERT_MAX, LIKERT_MIN, METHODS,
                                MIN_TRIAL_METHODS,
                                PARTICIPANTS_FILE, RANKINGS_FILE, STATEMENTS, STATUSES,
                                TABLE_FILES)
from caristudy_common.errors import BadInput

# Columns read as text, so that ids such as "007" keep their spelling.
_TEXT_COLUMNS = ("participant", "identity", "method", "statement", "status",
                 "started_at", "completed_at", "gender")


@dataclass
class StudyData:
    """The validated answers of a study.

    Attributes
    ----------
    rankings, likert, participants : DataFrame
        The export tables (contract columns first, extra columns kept), with
        ``participant``, ``identity``, ``method`` and ``statement`` as text and
        ``trial``, ``position``, ``rank``, ``score`` as integers.
    methods : tuple of str
        Methods present, in the paper's order.
    source : str
        Where the data came from (for the report).
    partial_trials : int
        Ranking trials that ranked fewer than every method (the study app left
        flagged images out of them); they are not in ``rankings``.
    """

    rankings: pd.DataFrame
    likert: pd.DataFrame
    participants: pd.DataFrame
    methods: tuple
    source: str = ""
    partial_trials: int = 0

    @property
    def identities(self) -> list:
        return sorted(self.rankings["identity"].unique(), key=_natural_key)


def _natural_key(s):
    """Sort "id2" before "id10"."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(s))]


# --------------------------------------------------------------------------- reading

def read_csv_dir(folder) -> dict:
    """Read ``rankings.csv``, ``likert.csv`` and ``participants.csv`` from a folder.

    Returns
    -------
    dict
        ``{"rankings": DataFrame, "likert": DataFrame, "participants": DataFrame}``
        as read (text ids), not yet validated: pass it to :func:`validate`.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise BadInput(f"data folder {str(folder)!r} does not exist or is not a folder")
    tables = {}
    for key, name in TABLE_FILES.items():
        path = folder / name
        if not path.is_file():
            raise BadInput(f"{path}: file not found (a data folder holds {', '.join(TABLE_FILES.values())})")
        try:
            header = pd.read_csv(path, nrows=0).columns
            dtype = {c: "string" for c in _TEXT_COLUMNS if c in header}
            tables[key] = pd.read_csv(path, dtype=dtype, keep_default_na=False,
                                      na_values=[""], skipinitialspace=False)
        except pd.errors.EmptyDataError:
            raise BadInput(f"{path}: the file is empty (expected the header "
                           f"{','.join(CSV_COLUMNS[name])})") from None
        except (pd.errors.ParserError, UnicodeDecodeError) as exc:
            raise BadInput(f"{path}: not a readable CSV file ({str(exc).strip()})") from None
    return tables


# --------------------------------------------------------------------------- validation

def _fail(where: str, index, message: str):
    line = f" line {int(index) + 2}" if index is not None else ""
    raise BadInput(f"{where}{line}: {message}")


def _check_columns(df: pd.DataFrame, name: str, where: str):
    wanted = list(CSV_COLUMNS[name])
    have = [str(c) for c in df.columns]
    missing = [c for c in wanted if c not in have]
    if missing:
        extra = [c for c in have if c not in wanted]
        hint = f"; unexpected columns {extra}" if extra else ""
        raise BadInput(f"{where}: missing column(s) {missing}{hint} "
                       f"(expected {','.join(wanted)} first)")
    if have[:len(wanted)] != wanted:
        raise BadInput(f"{where}: columns must start with {','.join(wanted)} in this order, "
                       f"got {','.join(have[:len(wanted)])}")


def _as_int(df: pd.DataFrame, col: str, where: str, required: bool = True,
            lo=None, hi=None) -> pd.Series:
    """Column as integers (nullable when not required); names the first bad line."""
    raw = df[col]
    num = pd.to_numeric(raw, errors="coerce")
    missing = raw.isna()
    bad = (num.isna() & ~missing) | (num.notna() & (num != np.round(num)))
    if required:
        bad |= missing
    if bad.any():
        i = bad.to_numpy().nonzero()[0][0]
        value = raw.iloc[i]
        what = "is empty" if pd.isna(value) else f"is {value!r}, not an integer"
        _fail(where, df.index[i], f"{col} {what}")
    if lo is not None or hi is not None:
        out = num.notna() & ((num < (lo if lo is not None else -np.inf))
                             | (num > (hi if hi is not None else np.inf)))
        if out.any():
            i = out.to_numpy().nonzero()[0][0]
            _fail(where, df.index[i], f"{col} is {raw.iloc[i]!r}, outside {lo}..{hi}")
    return num.astype("Int64") if not required else num.astype(np.int64)


def _stripped(s: pd.Series) -> tuple[pd.Series, np.ndarray]:
    """``s.astype("string").str.strip()``, stripping each distinct value once.

    The columns hold few distinct values (methods, statements, identities, one id
    per participant) in many rows, and ``str.strip`` is a Python call per row.
    Also returns the stripped values' integer codes (-1 for missing), for
    :func:`_codes`.
    """
    s = s.astype("string")
    codes, uniques = pd.factorize(s)
    stripped = pd.Series(uniques, dtype=s.dtype).str.strip().array
    out = pd.Series(stripped.take(codes, allow_fill=True), index=s.index, name=s.name)
    # Values that differed only by spaces are one value once stripped.
    ucodes = pd.factorize(stripped)[0]
    merged = np.where(codes < 0, -1, ucodes[np.maximum(codes, 0)]) if len(ucodes) else codes
    return out, merged


def _check_text(df, col, where, allowed=None):
    s = df[col]  # stripped already (validate)
    empty = s.isna() | (s == "")
    if empty.any():
        i = empty.to_numpy().nonzero()[0][0]
        _fail(where, df.index[i], f"{col} is empty")
    if allowed is not None:
        bad = ~s.isin(list(allowed))
        if bad.any():
            i = bad.to_numpy().nonzero()[0][0]
            _fail(where, df.index[i], f"unknown {col} {s.iloc[i]!r} (expected one of "
                                      f"{', '.join(allowed)})")


def _codes(df: pd.DataFrame, cols, text_codes: dict) -> pd.DataFrame:
    """The key columns with text as integer codes, for grouping and duplicate checks.

    Grouping by a text column hashes every row's string again each time;
    grouping by the integer codes :func:`_stripped` made gives the same groups.
    ``text_codes``: column -> codes of ``df``'s text columns.
    """
    return pd.DataFrame({c: text_codes[c] if c in text_codes else df[c].to_numpy()
                         for c in cols}, index=df.index)


def _check_duplicates(df, keys, where, what, codes=None):
    """``codes``: :func:`_codes` of ``df`` with the ``keys`` (the same rows), to group faster."""
    dup = (df if codes is None else codes).duplicated(list(keys), keep="first")
    if dup.any():
        i = dup.to_numpy().nonzero()[0][0]
        row = df.iloc[i]
        desc = ", ".join(f"{k} {row[k]!r}" for k in keys)
        first = df.index[(df[list(keys)] == row[list(keys)]).all(axis=1).to_numpy()][0]
        _fail(where, df.index[i], f"duplicated {what} ({desc}; first given on line {first + 2})")


def validate(tables: dict, source: str = "") -> StudyData:
    """Check the three export tables and return them typed as :class:`StudyData`.

    Parameters
    ----------
    tables : dict
        ``{"rankings", "likert", "participants"}`` DataFrames with the export
        contract's columns (further columns may follow).
    source : str
        A folder (file names are reported inside it) or a database name.

    Raises
    ------
    BadInput
        Missing or misnamed columns, unknown methods, statements or statuses,
        ranks that are not a permutation of 1..k in a trial, an identity shown
        twice to one participant, duplicated answers, Likert scores outside
        1..5, answers of participants absent from participants.csv.
    """
    def where(name):
        return str(Path(source) / name) if source and Path(source).is_dir() else name

    for key in TABLE_FILES:
        if key not in tables or not isinstance(tables[key], pd.DataFrame):
            raise BadInput(f"missing table {key!r}")
    rk = tables["rankings"].reset_index(drop=True).copy()
    lk = tables["likert"].reset_index(drop=True).copy()
    pp = tables["participants"].reset_index(drop=True).copy()
    text_codes = {}
    for df, name in ((rk, RANKINGS_FILE), (lk, LIKERT_FILE), (pp, PARTICIPANTS_FILE)):
        _check_columns(df, name, where(name))
        text_codes[name] = {}
        for col in _TEXT_COLUMNS:
            if col in df.columns:
                df[col], text_codes[name][col] = _stripped(df[col])

    # participants.csv
    w = where(PARTICIPANTS_FILE)
    _check_text(pp, "participant", w)
    _check_text(pp, "status", w, STATUSES)
    _check_duplicates(pp, ["participant"], w, "participant")
    pp["age"] = _as_int(pp, "age", w, required=False, lo=0, hi=150)
    for col in ("started_at", "completed_at"):
        parsed = pd.to_datetime(pp[col], utc=True, errors="coerce", format="ISO8601")
        bad = parsed.isna() & pp[col].notna()
        if bad.any():
            i = bad.to_numpy().nonzero()[0][0]
            _fail(w, pp.index[i], f"{col} {pp[col].iloc[i]!r} is not an ISO 8601 time")
    known = set(pp["participant"])

    # rankings.csv
    w = where(RANKINGS_FILE)
    for col in ("participant", "identity"):
        _check_text(rk, col, w)
    _check_text(rk, "method", w, METHODS)
    for col in ("trial", "position", "rank"):
        rk[col] = _as_int(rk, col, w)
    rk["rt_ms"] = pd.to_numeric(rk["rt_ms"], errors="coerce")
    _check_unknown_participants(rk, known, w)
    codes = _codes(rk, ["participant", "trial", "method", "position", "rank", "identity"],
                   text_codes[RANKINGS_FILE])
    _check_duplicates(rk, ["participant", "trial", "method"], w, "answer", codes)
    _check_duplicates(rk, ["participant", "trial", "position"], w, "screen position in a trial",
                      codes)
    present = set(rk["method"].unique())  # unique() first: iterating the column is slow
    methods = tuple(m for m in METHODS if m in present)
    if len(rk) and len(methods) < 3:
        raise BadInput(f"{w}: only {len(methods)} method(s) ranked ({', '.join(methods)}); "
                       f"the analysis needs at least 3")
    k = len(methods)
    partial_trials = 0
    if len(rk):
        size = _check_trials(rk, k, w, codes)
        # The rank statistics compare methods within complete blocks: a trial from
        # which flagged images were left out ranks fewer methods and is set aside.
        partial = (size < k).to_numpy()
        partial_trials = int(codes[partial].groupby(["participant", "trial"]).ngroups)
        rk = rk[~partial]

    # likert.csv
    w = where(LIKERT_FILE)
    _check_text(lk, "participant", w)
    _check_text(lk, "method", w, METHODS)
    _check_text(lk, "statement", w, STATEMENTS)
    lk["score"] = _as_int(lk, "score", w, lo=LIKERT_MIN, hi=LIKERT_MAX)
    lk["rt_ms"] = pd.to_numeric(lk["rt_ms"], errors="coerce")
    _check_unknown_participants(lk, known, w)
    _check_duplicates(lk, ["participant", "method", "statement"], w, "answer",
                      _codes(lk, ["participant", "method", "statement"], text_codes[LIKERT_FILE]))

    return StudyData(rankings=rk, likert=lk, participants=pp, methods=methods,
                     source=str(source), partial_trials=partial_trials)


def _check_unknown_participants(df, known, where):
    bad = ~df["participant"].isin(known)
    if bad.any():
        i = bad.to_numpy().nonzero()[0][0]
        _fail(where, df.index[i], f"participant {df['participant'].iloc[i]!r} is not in "
                                  f"{PARTICIPANTS_FILE}")


def _check_trials(rk: pd.DataFrame, k: int, where: str, codes: pd.DataFrame) -> pd.Series:
    """Each (participant, trial) ranks its methods once with ranks 1..n, one identity.

    n is every method (k), or fewer when the study app left flagged images out
    of the trial (``flagged = "omit"``); at least 2.  ``codes``: :func:`_codes`
    of ``rk``.  Returns the number of methods of each row's trial.
    """
    g = codes.groupby(["participant", "trial"], sort=False)
    size = g["method"].transform("size")
    bad = (size < MIN_TRIAL_METHODS) | (size > k)
    if bad.any():
        i = bad.to_numpy().nonzero()[0][0]
        row = rk.iloc[i]
        _fail(where, rk.index[i], f"trial {row['trial']} of participant {row['participant']!r} "
                                  f"ranks {size.iloc[i]} methods, expected {k} "
                                  f"(one row per method; at least {MIN_TRIAL_METHODS} when "
                                  f"flagged images were left out)")
    out = (rk["rank"] < 1) | (rk["rank"] > size)
    if out.any():
        i = out.to_numpy().nonzero()[0][0]
        _fail(where, rk.index[i], f"rank {rk['rank'].iloc[i]} is outside 1..{size.iloc[i]}")
    dup = codes.duplicated(["participant", "trial", "rank"])
    if dup.any():
        i = dup.to_numpy().nonzero()[0][0]
        row = rk.iloc[i]
        _fail(where, rk.index[i], f"ranks of trial {row['trial']} of participant "
                                  f"{row['participant']!r} are not a permutation of 1..{size.iloc[i]} "
                                  f"(rank {row['rank']} given twice)")
    n_ident = g["identity"].transform("nunique")
    bad = n_ident != 1
    if bad.any():
        i = bad.to_numpy().nonzero()[0][0]
        row = rk.iloc[i]
        _fail(where, rk.index[i], f"trial {row['trial']} of participant {row['participant']!r} "
                                  f"mixes several identities")
    trials_per_identity = codes.groupby(["participant", "identity"],
                                        sort=False)["trial"].transform("nunique")
    bad = trials_per_identity > 1
    if bad.any():
        i = bad.to_numpy().nonzero()[0][0]
        row = rk.iloc[i]
        _fail(where, rk.index[i], f"identity {row['identity']!r} was ranked in more than one "
                                  f"trial by participant {row['participant']!r} (duplicated answer)")
    return size


STUDY_COLUMN = "study"


def select_study(tables: dict, study: str | None, source: str = "") -> dict:
    """Keep one study's rows when the tables carry a ``study`` column.

    Several studies mixed in one analysis would be meaningless: without
    ``study`` that is an error listing them.
    """
    slugs = set()
    for df in tables.values():
        if STUDY_COLUMN in df.columns:
            slugs |= set(df[STUDY_COLUMN].dropna().astype(str))
    if study is None:
        if len(slugs) > 1:
            raise BadInput(f"{source or 'the data'} hold several studies ({', '.join(sorted(slugs))}): "
                           f"choose one with --study")
        return tables
    if slugs and study not in slugs:
        raise BadInput(f"study {study!r} is not in {source or 'the data'} "
                       f"(studies: {', '.join(sorted(slugs))})")
    return {k: (df[df[STUDY_COLUMN].astype(str) == study] if STUDY_COLUMN in df.columns else df)
            for k, df in tables.items()}


def load(data_dir=None, tables=None, study: str | None = None, source: str | None = None) -> StudyData:
    """Read and validate a study's answers from a CSV folder or from export tables.

    Parameters
    ----------
    data_dir : path of a folder with the export CSVs, or None
    tables : dict with the ``rankings``, ``likert`` and ``participants`` DataFrames
        (as the study app's exporter returns them), or None
    study : keep only this study slug when the tables hold several
    source : how errors name ``tables`` (e.g. the database URL)
    """
    if (data_dir is None) == (tables is None):
        raise BadInput("give exactly one of --data DIR or --db DB")
    if data_dir is not None:
        source = str(data_dir)
        tables = read_csv_dir(data_dir)
    source = source or "<tables>"
    return validate(select_study(tables, study, source), source=source)
