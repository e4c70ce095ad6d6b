"""Study answers: read the export CSVs (or a database) and validate them.

The three tables follow the export contract of ../shared/DESIGN.md.  Every
problem found is a :class:`caristudy_common.errors.BadInput` naming the file, the
line (1 = header) and what is wrong.  Validation is vectorised: reading and
checking 10,000 participants (600,000 ranking rows) takes about a second.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.constants import (CSV_COLUMNS, LIKERT_FILE, MIN_TRIAL_METHODS,
                                PARTICIPANTS_FILE, RANKINGS_FILE, STATUSES, TABLE_FILES)
from analysis.design import Design, design_from_mapping, infer_design
from caristudy_common.contract import DATAPACKAGE_FILE, ID_PATTERN, ID_RE, MAX_SCALE_POINTS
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
        Methods present, in the design's order.
    design : Design
        Methods (those present), labels, statements (those answered) and scale
        (:mod:`analysis.design`): from ``datapackage.json``, else from the CSVs.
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
    design: Design | None = None
    #: Between-subject conditions (analysis.conditions): name -> that condition's StudyData;
    #: empty without conditions.  The tables above then pool the conditions.
    by_condition: dict = field(default_factory=dict)
    #: analysis.versions.Selection: the version(s) analysed and the pilots left out.
    selection: object = None

    @property
    def identities(self) -> list:
        return sorted(self.rankings["identity"].unique(), key=_natural_key)


def design_of(data: StudyData) -> Design:
    """``data.design``, or (for StudyData built without one) the design its tables imply."""
    if data.design is not None:
        return data.design
    lk = data.likert
    statements = list(lk["statement"].unique()) if len(lk) else []
    return infer_design(list(data.methods), statements,
                        lk["score"].max() if len(lk) else None).restricted(data.methods,
                                                                              statements)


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


def _shown(value) -> str:
    """A cell for a message: numbers as written (12, 2.5), text quoted ('x')."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        return repr(value)
    value = value.item() if isinstance(value, np.generic) else value
    return str(int(value)) if float(value).is_integer() else str(value)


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
        what = "is empty" if pd.isna(value) else f"is {_shown(value)}, not an integer"
        _fail(where, df.index[i], f"{col} {what}")
    if lo is not None or hi is not None:
        out = num.notna() & ((num < (lo if lo is not None else -np.inf))
                             | (num > (hi if hi is not None else np.inf)))
        if out.any():
            i = out.to_numpy().nonzero()[0][0]
            _fail(where, df.index[i], f"{col} is {_shown(raw.iloc[i])}, outside {lo}..{hi}")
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


def _check_text(df, col, where, allowed=None, why=""):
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
                                      f"{', '.join(allowed)}{why})")


def _check_ids(df, col, where):
    """Every value of ``col`` is a free-form id (contract ID_PATTERN); names the first bad line."""
    values = pd.Series(df[col].unique())
    bad_values = [v for v in values if not ID_RE.match(str(v))]
    if bad_values:
        i = df[col].isin(bad_values).to_numpy().nonzero()[0][0]
        _fail(where, df.index[i], f"{col} {df[col].iloc[i]!r} is not a valid id (ids match "
                                  f"{ID_PATTERN}: a lowercase letter, then up to 31 lowercase "
                                  f"letters, digits or _)")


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


def _file_rows(df: pd.DataFrame) -> pd.DataFrame:
    """A copy whose index is the row's place in its file (0 = the first row under the header),
    so that messages name the file's line: the index read, kept when rows of other versions,
    pilots or studies were dropped (it is then increasing), else renumbered."""
    index = df.index
    if not (pd.api.types.is_integer_dtype(index) and index.is_monotonic_increasing
            and index.is_unique):
        return df.reset_index(drop=True)
    return df.copy()


def _file_where(source: str, name: str) -> str:
    """How messages name the file ``name``: inside ``source`` when that is a folder."""
    return str(Path(source) / name) if source and Path(source).is_dir() else name


def _strip_text_columns(df: pd.DataFrame, name: str, where: str) -> dict:
    """Check ``df``'s columns, strip its text columns in place and return their codes.

    Parameters
    ----------
    df : DataFrame
        One export table (a copy: it is changed).
    name : str
        Its file name (which columns it must have).
    where : str
        The file as messages name it.

    Returns
    -------
    dict
        Column -> integer codes of the stripped values (:func:`_stripped`).
    """
    _check_columns(df, name, where)
    codes = {}
    for col in _TEXT_COLUMNS:
        if col in df.columns:
            df[col], codes[col] = _stripped(df[col])
    return codes


def _check_participants(pp: pd.DataFrame, where: str) -> set:
    """Check participants.csv (ids, statuses, ages, times); ``age`` becomes integers in place.

    Returns
    -------
    set
        The participants' ids.
    """
    _check_text(pp, "participant", where)
    _check_text(pp, "status", where, STATUSES)
    _check_duplicates(pp, ["participant"], where, "participant")
    pp["age"] = _as_int(pp, "age", where, required=False, lo=0, hi=150)
    for col in ("started_at", "completed_at"):
        parsed = pd.to_datetime(pp[col], utc=True, errors="coerce", format="ISO8601")
        bad = parsed.isna() & pp[col].notna()
        if bad.any():
            i = bad.to_numpy().nonzero()[0][0]
            _fail(where, pp.index[i], f"{col} {pp[col].iloc[i]!r} is not an ISO 8601 time")
    return set(pp["participant"])


def _check_ranking_rows(rk: pd.DataFrame, where: str, design: Design | None, known: set,
                        text_codes: dict) -> pd.DataFrame:
    """Check rankings.csv row by row (ids, methods, integers, participants, duplicates).

    ``trial``, ``position``, ``rank`` become integers and ``rt_ms`` numbers in place.

    Returns
    -------
    DataFrame
        :func:`_codes` of the key columns.
    """
    for col in ("participant", "identity"):
        _check_text(rk, col, where)
    if design is not None:
        _check_text(rk, "method", where, design.methods, why=f"; the design in {design.where}")
    else:
        _check_text(rk, "method", where)
        _check_ids(rk, "method", where)
    for col in ("trial", "position", "rank"):
        rk[col] = _as_int(rk, col, where)
    rk["rt_ms"] = pd.to_numeric(rk["rt_ms"], errors="coerce")
    _check_unknown_participants(rk, known, where)
    codes = _codes(rk, ["participant", "trial", "method", "position", "rank", "identity"],
                   text_codes)
    _check_duplicates(rk, ["participant", "trial", "method"], where, "answer", codes)
    _check_duplicates(rk, ["participant", "trial", "position"], where,
                      "screen position in a trial", codes)
    return codes


def _ranked_methods(rk: pd.DataFrame, seen: list, design: Design | None, where: str) -> tuple:
    """The methods ranked, in the design's order (or as inferred); at least two.

    Parameters
    ----------
    rk : DataFrame
        rankings.csv (only its length is read).
    seen : list of str
        The method ids in rankings.csv.
    design : Design or None
    where : str
        The file as messages name it.

    Returns
    -------
    tuple of str
    """
    if design is not None:
        methods = tuple(m for m in design.methods if m in set(seen))
    else:
        methods = infer_design(seen, [], None).methods
    if len(rk) and len(methods) < MIN_TRIAL_METHODS:
        raise BadInput(f"{where}: only {len(methods)} method(s) ranked ({', '.join(methods)}); "
                       f"a ranking compares at least {MIN_TRIAL_METHODS}")
    return methods


def _complete_trials(rk: pd.DataFrame, methods: tuple, where: str, codes: pd.DataFrame,
                     inferred: bool) -> tuple:
    """Check the trials and set aside those that rank fewer than every method.

    Parameters
    ----------
    rk : DataFrame
        rankings.csv, checked row by row.
    methods : tuple of str
        The methods ranked.
    where : str
        The file as messages name it.
    codes : DataFrame
        :func:`_codes` of ``rk``.
    inferred : bool
        Whether the design is inferred (then every method must be ranked beside the others).

    Returns
    -------
    (DataFrame, int)
        The rows of the complete trials and the number of partial trials left out.
    """
    if not len(rk):
        return rk, 0
    k = len(methods)
    if inferred:
        _check_inferred_methods(rk, methods, where, codes)
    size = _check_trials(rk, k, where, codes)
    # The rank statistics compare methods within complete blocks: a trial from
    # which flagged images were left out ranks fewer methods and is set aside.
    partial = (size < k).to_numpy()
    partial_trials = int(codes[partial].groupby(["participant", "trial"]).ngroups)
    return rk[~partial], partial_trials


def _check_likert(lk: pd.DataFrame, where: str, design: Design | None, methods: tuple,
                  ranked: bool, known: set, text_codes: dict) -> pd.DataFrame:
    """Check likert.csv (ids, methods, statements, scores, participants, duplicates).

    ``score`` becomes integers and ``rt_ms`` numbers in place.

    Parameters
    ----------
    lk : DataFrame
        likert.csv (a copy: it is changed).
    where : str
        The file as messages name it.
    design : Design or None
        Without it, methods must be those ranked (when ``ranked``) and scores in 1..11.
    methods : tuple of str
        The methods ranked.
    ranked : bool
        Whether rankings.csv kept any rows.
    known : set
        The participants' ids.
    text_codes : dict
        Column -> codes of ``lk``'s text columns.

    Returns
    -------
    DataFrame
        :func:`_codes` of the key columns.
    """
    _check_text(lk, "participant", where)
    if design is not None:
        in_design = f"; the design in {design.where}"
        _check_text(lk, "method", where, design.methods, why=in_design)
        _check_text(lk, "statement", where, design.statements, why=in_design)
        lk["score"] = _as_int(lk, "score", where, lo=1, hi=design.points)
    else:
        _check_text(lk, "method", where, methods if ranked else None,
                    why=f"; the methods ranked in {RANKINGS_FILE}")
        _check_text(lk, "statement", where)
        _check_ids(lk, "method", where)
        _check_ids(lk, "statement", where)
        lk["score"] = _as_int(lk, "score", where, lo=1, hi=MAX_SCALE_POINTS)
    lk["rt_ms"] = pd.to_numeric(lk["rt_ms"], errors="coerce")
    _check_unknown_participants(lk, known, where)
    lk_codes = _codes(lk, ["participant", "method", "statement"], text_codes)
    _check_duplicates(lk, ["participant", "method", "statement"], where, "answer", lk_codes)
    return lk_codes


def validate(tables: dict, source: str = "", design: Design | None = None) -> StudyData:
    """Check the three export tables and return them typed as :class:`StudyData`.

    Parameters
    ----------
    tables : dict
        ``{"rankings", "likert", "participants"}`` DataFrames with the export
        contract's columns (further columns may follow).
    source : str
        A folder (file names are reported inside it) or a database name.
    design : Design, optional
        The study's design (from ``datapackage.json``): methods, statements and
        scores must be its own.  Without it the design is inferred from the
        tables (:func:`analysis.design.infer_design`): any valid ids, scores
        1..11.

    Raises
    ------
    BadInput
        Missing or misnamed columns, methods or statements that are not ids
        (or not the design's), a method that no trial ranks beside all the
        others (without a design: a typo), statuses, ranks that are not a
        permutation of 1..k in a trial, an identity shown twice to one
        participant, duplicated answers, Likert scores that are not integers
        in 1..points, answers of participants absent from participants.csv.
    """
    for key in TABLE_FILES:
        if key not in tables or not isinstance(tables[key], pd.DataFrame):
            raise BadInput(f"missing table {key!r}")
    rk, lk, pp = (_file_rows(tables[k]) for k in ("rankings", "likert", "participants"))
    text_codes = {name: _strip_text_columns(df, name, _file_where(source, name))
                  for df, name in ((rk, RANKINGS_FILE), (lk, LIKERT_FILE),
                                   (pp, PARTICIPANTS_FILE))}
    known = _check_participants(pp, _file_where(source, PARTICIPANTS_FILE))

    w = _file_where(source, RANKINGS_FILE)
    codes = _check_ranking_rows(rk, w, design, known, text_codes[RANKINGS_FILE])
    seen = list(rk["method"].unique())  # unique() first: iterating the column is slow
    methods = _ranked_methods(rk, seen, design, w)
    rk, partial_trials = _complete_trials(rk, methods, w, codes, inferred=design is None)

    w = _file_where(source, LIKERT_FILE)
    lk_codes = _check_likert(lk, w, design, methods, bool(len(rk)), known,
                             text_codes[LIKERT_FILE])
    said = list(lk["statement"].unique())
    if design is None:
        _check_inferred_statements(lk, w, lk_codes)
        design = infer_design(seen, said, lk["score"].max() if len(lk) else None,
                              where=f"the data ({source})" if source else "the data")
    design = design.restricted(methods, said)

    return StudyData(rankings=rk, likert=lk, participants=pp, methods=methods,
                     source=str(source), partial_trials=partial_trials, design=design)


def _check_inferred_methods(rk: pd.DataFrame, methods, where: str, codes: pd.DataFrame):
    """Without a design, every method id seen must be ranked beside all the others in some trial.

    A trial ranks every method of the study (or fewer, when flagged images were
    left out); an id that no trial ranks beside all the others is a typo or a
    method from another study, and would leave no complete trial.
    """
    largest = int(codes.groupby(["participant", "trial"], sort=False).size().max())
    if largest >= len(methods):
        return
    # (participant, trial, method) is unique: a method's rows are its trials.
    _fail_rarest(rk, "method", where, lambda rare, n: (
        f"{len(methods)} method ids are ranked ({', '.join(methods)}) but no trial ranks more "
        f"than {largest} of them; method {rare!r} is ranked in only {n} trial(s)."))


def _check_inferred_statements(lk: pd.DataFrame, where: str, codes: pd.DataFrame):
    """Without a design, every Likert page (participant, method) answers the same statements.

    A statement answered on some pages only is a typo or another study's.
    """
    if not len(lk):
        return
    pages = codes.groupby(["participant", "method"], sort=False).ngroups
    # (participant, method, statement) is unique: a statement's rows are its pages.
    if int(lk["statement"].value_counts().min()) == pages:
        return
    _fail_rarest(lk, "statement", where, lambda rare, n: (
        f"statement {rare!r} is answered on {n} of the {pages} Likert pages (participant and "
        f"method); every page answers every statement."))


def _fail_rarest(df: pd.DataFrame, col: str, where: str, message) -> None:
    """Fail on the first row of ``col``'s least frequent id, an id the inferred design cannot
    place (``message(id, count)`` says why)."""
    counts = df[col].value_counts()
    rare = counts.idxmin()
    i = (df[col] == rare).to_numpy().nonzero()[0][0]
    _fail(where, df.index[i], f"{message(rare, int(counts[rare]))} A typo, or another study's "
                              f"{col}? (with the export's datapackage.json beside the CSVs the "
                              f"design is read from it)")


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
#: The key of ``tables`` that may carry a data package's ``design`` (see :func:`load`).
DESIGN_KEY = "design"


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


def load(data_dir=None, tables=None, study: str | None = None, source: str | None = None,
         version=None, include_pilot: bool = False, condition: str | None = None) -> StudyData:
    """Read and validate a study's answers from a CSV folder or from export tables.

    Parameters
    ----------
    data_dir : path of a folder with the export CSVs, or None
    tables : dict with the ``rankings``, ``likert`` and ``participants`` DataFrames
        (as the study app's exporter returns them), or None
    study : keep only this study slug when the tables hold several
    source : how errors name ``tables`` (e.g. the database URL)
    version : the study version(s) to analyse (:func:`analysis.versions.parse_version`:
        None is the latest present, ``"all"``, or a list); data without a
        ``study_version`` column are one version
    include_pilot : keep participants whose ``pilot`` is true (default: left out)
    condition : keep only this between-subject condition's participants (analysed as a
        study of their own, on that condition's methods)

    The design (methods, statements, scale) comes from ``data_dir/datapackage.json``
    when it exists (the analysed version's, from its ``versions``), or from
    ``tables["design"]`` (a data package's ``design`` property, for an exporter
    that can give it; ``tables["versions"]`` and ``tables["conditions"]`` likewise),
    else from the tables themselves (:mod:`analysis.design`).  With at least two
    between-subject conditions (a ``condition`` column), each condition is
    validated on its own (``StudyData.by_condition``) and the returned tables
    pool them on their shared methods (:mod:`analysis.conditions`).
    """
    from analysis import versions as ver

    if (data_dir is None) == (tables is None):
        raise BadInput("give exactly one of --data DIR or --db DB")
    if data_dir is not None:
        source = str(data_dir)
        tables = read_csv_dir(data_dir)
        doc = ver.read_package(data_dir)
        where = str(Path(data_dir) / DATAPACKAGE_FILE)
        if doc is not None and "design" not in doc:
            doc = None
    else:
        tables = dict(tables)
        doc = {k: tables.pop(k) for k in (DESIGN_KEY, "versions", "conditions") if k in tables}
        doc = doc if DESIGN_KEY in doc else None
        where = f"the design of {source or 'the tables'}"
    source = source or "<tables>"
    tables = select_study(tables, study, source)
    tables, selection = ver.select(tables, version=version, include_pilot=include_pilot,
                                   versions=ver.recorded_versions(doc, where),
                                   latest_design=doc[DESIGN_KEY] if doc else None,
                                   source=source)
    mapping = selection.design

    def as_design(m):
        return None if m is None else design_from_mapping(m, where=where)

    entries = ver.recorded_conditions(doc)
    if condition is not None:
        tables = ver.select_condition(tables, condition, source)
        mapping = ver.condition_design(mapping, entries.get(condition))
        selection.condition = condition
        selection.notes.append(f"condition {condition} analysed on its own (--condition)")
    names = ver.condition_names(tables)
    if not names:
        data = validate(tables, source=source, design=as_design(mapping))
    else:
        parts = {n: validate(t, source=source,
                             design=as_design(ver.condition_design(mapping, entries.get(n))))
                 for n, t in ver.split_tables(tables, names).items()}
        shared = ver.shared_methods(ver.split_tables(tables, names))
        if len(shared) < MIN_TRIAL_METHODS:
            raise BadInput(f"{source}: the conditions {', '.join(names)} share "
                           f"{len(shared)} method(s) ({', '.join(shared) or 'none'}); the "
                           f"pooled analysis compares at least {MIN_TRIAL_METHODS}: analyse "
                           f"one condition at a time with --condition NAME")
        data = validate(ver.pooled_tables(tables, shared), source=source,
                        design=as_design(ver.union_design(mapping, list(entries.values()))))
        data.by_condition = parts
    data.selection = selection
    return data
