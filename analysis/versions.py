"""Which rows an analysis reads: one study version, with or without pilots.

A study that runs over weeks can change its design (``caristudy serve
--new-version``): every export row then carries ``study_version`` (an
integer) and ``datapackage.json`` records each version's design under
``versions`` (``[{"version", "digest", "design", "created_at"}]``).  Answers
given under different designs do not belong in one analysis, so
:func:`select` keeps one version (the latest by default) and refuses to pool
versions whose designs differ in anything but their texts.  Pilot walks
(``participants.csv`` column ``pilot`` true) are left out unless asked for.

Exports written before versions existed have neither column: :func:`select`
hands them back unchanged.

With between-subject conditions (column ``condition``, at least two values)
the tables are split per condition (:func:`split_tables`) and pooled on the
methods the conditions share (:func:`pooled_tables`); :mod:`analysis.conditions`
analyses and compares them.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from caristudy_common.contract import DATAPACKAGE_FILE
from caristudy_common.errors import BadInput

VERSION_COLUMN = "study_version"
PILOT_COLUMN = "pilot"
CONDITION_COLUMN = "condition"
#: ``--version all``: pool every version present (their designs must agree but for texts).
ALL_VERSIONS = "all"
#: Design keys that are wording, not design: versions differing only in them may be pooled.
TEXT_KEYS = frozenset({"label", "text", "labels", "title", "texts", "instructions",
                       "description", "digest", "study_digest", "created_at"})
_TRUE = {"true", "1", "t", "yes"}
_FALSE = {"false", "0", "f", "no", ""}


def parse_version(text) -> object:
    """``--version``: None (the latest), ``"all"``, or a list of version numbers ("1,2")."""
    if text is None:
        return None
    if isinstance(text, int) and not isinstance(text, bool):
        return [text]
    s = str(text).strip().lower()
    if s == ALL_VERSIONS:
        return ALL_VERSIONS
    try:
        out = sorted({int(p) for p in s.split(",") if p.strip()})
    except ValueError:
        raise BadInput(f"--version must be a version number, a comma-separated list of them "
                       f"or 'all', got {text!r}") from None
    if not out or out[0] < 1:
        raise BadInput(f"--version must name versions 1, 2, ..., got {text!r}")
    return out


def read_package(folder) -> dict | None:
    """``folder/datapackage.json`` as a dict, or None when there is none."""
    path = Path(folder) / DATAPACKAGE_FILE
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BadInput(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise BadInput(f"{path}: must hold a JSON object (a data package)")
    return doc


def recorded_versions(doc: dict | None, where: str = DATAPACKAGE_FILE) -> dict:
    """version -> ``{"version", "digest", "design", ...}`` from a data package's ``versions``."""
    if not doc or "versions" not in doc:
        return {}
    entries = doc["versions"]
    if not isinstance(entries, list):
        raise BadInput(f"{where}: versions must be a list, got {entries!r}")
    out = {}
    for i, v in enumerate(entries):
        n = v.get("version") if isinstance(v, dict) else None
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise BadInput(f"{where}: versions[{i}].version is {n!r}, not a version number")
        if not isinstance(v.get("design"), dict):
            raise BadInput(f"{where}: versions[{i}].design must be an object")
        out[n] = v
    return out


def _strip_texts(x):
    if isinstance(x, dict):
        return {k: _strip_texts(v) for k, v in x.items() if k not in TEXT_KEYS}
    if isinstance(x, list):
        return [_strip_texts(v) for v in x]
    return x


def design_differences(a: dict, b: dict) -> list:
    """The top-level design keys whose values differ between ``a`` and ``b``, texts aside.

    Texts (:data:`TEXT_KEYS`: labels, statement wording, titles, instructions,
    digests) may differ: a typo fixed between versions does not change the
    design.
    """
    a, b = _strip_texts(a), _strip_texts(b)
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def file_line(df: pd.DataFrame, i: int) -> int:
    """The file line of ``df``'s i-th row (1 = the header; rows keep the index they were read
    with when some were dropped)."""
    label = df.index[i]
    return int(label) + 2 if isinstance(label, (int, np.integer)) else i + 2


def _ints(df: pd.DataFrame, col: str, where: str) -> pd.Series:
    num = pd.to_numeric(df[col], errors="coerce")
    bad = num.isna() | (num != num.round()) | (num < 1)
    if bad.any():
        i = bad.to_numpy().nonzero()[0][0]
        raise BadInput(f"{where} line {file_line(df, i)}: {col} is {df[col].iloc[i]!r}, "
                       f"not a version number (1, 2, ...)")
    return num.astype("int64")


def pilot_flags(pp: pd.DataFrame, where: str = "participants.csv") -> pd.Series:
    """participants.csv's ``pilot`` as booleans ("true"/"false"; empty is false)."""
    raw = pp[PILOT_COLUMN]
    text = raw.astype("string").str.strip().str.lower().fillna("")
    bad = ~(text.isin(_TRUE) | text.isin(_FALSE))
    if bad.any():
        i = bad.to_numpy().nonzero()[0][0]
        raise BadInput(f"{where} line {file_line(pp, i)}: {PILOT_COLUMN} is {raw.iloc[i]!r}, not "
                       f"true or false")
    return text.isin(_TRUE).to_numpy()


@dataclass
class Selection:
    """What :func:`select` kept.

    Attributes
    ----------
    present : list of int
        Versions in the data (empty: an export without ``study_version``).
    analysed : list of int
        Versions analysed (empty likewise).
    has_pilot_column : bool
        Whether participants.csv has ``pilot``.
    n_pilots : int
        Pilot participants in the analysed versions.
    include_pilot : bool
        Whether they were kept.
    design : dict or None
        The analysed version's design (a data package ``design``), when recorded.
    notes : list of str
        Remarks for the report.
    condition : str or None
        The one condition analysed (``--condition``).
    """

    present: list = field(default_factory=list)
    analysed: list = field(default_factory=list)
    has_pilot_column: bool = False
    n_pilots: int = 0
    include_pilot: bool = False
    design: dict | None = None
    notes: list = field(default_factory=list)
    #: The one condition analysed (``--condition``), or None.
    condition: str | None = None

    def stats(self) -> dict:
        """stats.json's ``versions`` / ``pilots`` keys (only for data that carry the columns)."""
        out = {}
        if self.present:
            out["versions"] = {"present": list(self.present), "analysed": list(self.analysed)}
        if self.has_pilot_column:
            out["pilots"] = {"n": int(self.n_pilots), "included": bool(self.include_pilot)}
        if self.condition is not None:
            out["condition"] = self.condition
        return out


def _ids(df: pd.DataFrame) -> pd.Series:
    return df["participant"].astype(str).str.strip()


def _by_participant(tables: dict, keep: set) -> dict:
    return {k: df[_ids(df).isin(keep)] if "participant" in df.columns else df
            for k, df in tables.items()}


def _data_design(tables: dict, version_of: pd.Series, v: int) -> dict:
    """What the answers of version ``v`` show of its design (when no design is recorded)."""
    people = set(version_of.index[version_of == v])
    rk = tables["rankings"][_ids(tables["rankings"]).isin(people)]
    lk = tables["likert"][_ids(tables["likert"]).isin(people)]
    trials = rk.groupby(_ids(rk))["trial"].nunique()
    return {"methods": sorted(set(rk["method"].astype(str).str.strip())),
            "statements": sorted(set(lk["statement"].astype(str).str.strip())),
            "trials": int(trials.max()) if len(trials) else 0}


def _chosen_versions(version, present: list, source: str) -> list:
    """The versions ``version`` names (None: the latest present), all of them present.

    Parameters
    ----------
    version : None, "all" or list of int
        See :func:`parse_version`.
    present : list of int
        The versions in the data, ascending.
    source : str
        Where the data came from (for the message).

    Returns
    -------
    list of int
    """
    if version is None:
        return present[-1:]
    if version == ALL_VERSIONS:
        return present
    missing = [v for v in version if v not in present]
    if missing:
        raise BadInput(f"--version {','.join(map(str, missing))}: not in "
                       f"{source or 'the data'} (versions present: "
                       f"{', '.join(map(str, present)) or 'none'})")
    return list(version)


def _analysed_design(chosen: list, present: list, versions: dict,
                     latest_design: dict | None) -> tuple:
    """The design of the last version analysed, and a note when it is not recorded.

    Parameters
    ----------
    chosen, present : list of int
        The versions analysed and those in the data.
    versions : dict
        :func:`recorded_versions`.
    latest_design : dict or None
        The data package's ``design`` (the latest recorded version's).

    Returns
    -------
    (dict or None, str or None)
    """
    if not chosen:  # an export without participants or versions: nothing to tell apart
        return latest_design, None
    if chosen[-1] in versions:
        return versions[chosen[-1]]["design"], None
    if chosen[-1] == present[-1] and max(versions, default=0) <= present[-1]:
        return latest_design, None
    if latest_design is not None:
        return None, (f"version {chosen[-1]}'s design is not recorded: its methods, "
                      f"statements and scale are read from the answers")
    return None, None


def _versions_note(chosen: list, present: list) -> str:
    """ "study version 2 analysed; version 1 left out (--version N analyses another)" """
    others = [v for v in present if v not in chosen]
    return (f"study version{'s' if len(chosen) > 1 else ''} "
            f"{', '.join(map(str, chosen))} analysed"
            + (f"; version{'s' if len(others) > 1 else ''} "
               f"{', '.join(map(str, others))} left out (--version N "
               f"analyses another)" if others else ""))


def _select_versions(tables: dict, version, versions: dict, latest_design: dict | None,
                     source: str, where: str, sel: Selection) -> dict:
    """The rows of the chosen version(s), for tables with a ``study_version`` column.

    Records in ``sel`` the versions present and analysed, the design and notes;
    see :func:`select` for the parameters.
    """
    pp = tables["participants"]
    version_of = pd.Series(_ints(pp, VERSION_COLUMN, where).to_numpy(),
                           index=_ids(pp).to_numpy())
    present = sorted(set(int(v) for v in version_of))
    if not present:  # no participants: nothing to choose from
        present = sorted(versions)
    chosen = _chosen_versions(version, present, source)
    sel.present, sel.analysed = present, chosen
    if len(chosen) > 1:
        _check_poolable(chosen, versions, tables, version_of, sel)
    keep = set(version_of.index[version_of.isin(chosen)])
    tables = _by_participant(tables, keep)
    sel.design, note = _analysed_design(chosen, present, versions, latest_design)
    if note is not None:
        sel.notes.append(note)
    if len(present) > 1 or version is not None:
        sel.notes.append(_versions_note(chosen, present))
    return tables


def _drop_pilots(tables: dict, include_pilot: bool, where: str, sel: Selection) -> dict:
    """The tables without pilot participants (unless ``include_pilot``); counts them in ``sel``."""
    pp = tables["participants"]
    if PILOT_COLUMN not in pp.columns:
        return tables
    sel.has_pilot_column = True
    pilot = pilot_flags(pp, where)
    sel.n_pilots = int(pilot.sum())
    if include_pilot:
        if sel.n_pilots:
            sel.notes.append(f"{sel.n_pilots} pilot participant(s) included "
                             f"(--include-pilot)")
        return tables
    if sel.n_pilots:
        sel.notes.append(f"{sel.n_pilots} pilot participant(s) left out "
                         f"(--include-pilot keeps them)")
    return _by_participant(tables, set(_ids(pp)[~pilot]))


def select(tables: dict, version=None, include_pilot: bool = False, versions: dict | None = None,
           latest_design: dict | None = None, source: str = "") -> tuple:
    """Keep the rows of the chosen version(s), without pilots unless ``include_pilot``.

    Parameters
    ----------
    tables : dict of DataFrame
        ``rankings``, ``likert``, ``participants`` (and any other export table).
        Participants are chosen on participants.csv; the other tables follow.
    version : None, "all" or list of int
        See :func:`parse_version`; None is the latest version present.
    include_pilot : bool
        Keep participants whose ``pilot`` is true.
    versions : dict, optional
        :func:`recorded_versions`: each version's design, to check that pooled
        versions agree (without it, what the answers show is compared: methods,
        statements, trials per participant).
    latest_design : dict, optional
        The data package's ``design`` (the latest version's).

    Returns
    -------
    (dict, Selection)

    Raises
    ------
    BadInput
        A version that is not in the data; versions pooled whose designs differ
        (naming the versions and the design keys that differ); ``--version``
        for data without ``study_version``; bad ``study_version`` / ``pilot`` cells.
    """
    versions = versions or {}
    pp = tables["participants"]
    where = f"{source}/participants.csv" if source and Path(source).is_dir() \
        else "participants.csv"
    sel = Selection(include_pilot=include_pilot)
    if VERSION_COLUMN in pp.columns:
        tables = _select_versions(tables, version, versions, latest_design, source, where, sel)
    elif version is not None and version != ALL_VERSIONS:
        raise BadInput(f"--version {','.join(map(str, version))}: {source or 'the data'} "
                       f"have no {VERSION_COLUMN} column (exported before study versions "
                       f"existed: one version); leave --version out")
    else:
        sel.design = latest_design
    return _drop_pilots(tables, include_pilot, where, sel), sel


def _check_poolable(chosen: list, versions: dict, tables: dict, version_of: pd.Series,
                    sel: Selection) -> None:
    """Refuse to pool versions whose designs differ (texts aside); note a texts-only change."""
    first = chosen[0]
    recorded = all(v in versions for v in chosen)
    for v in chosen[1:]:
        if recorded:
            a, b = versions[first], versions[v]
            if a.get("digest") is not None and a.get("digest") == b.get("digest"):
                continue
            differ = design_differences(a["design"], b["design"])
            if not differ:
                sel.notes.append(f"versions {first} and {v} differ in their texts only; "
                                 f"pooled")
                continue
            what = "designs"
        else:
            differ = design_differences(_data_design(tables, version_of, first),
                                        _data_design(tables, version_of, v))
            if not differ:
                sel.notes.append(f"versions {first} and {v} have no recorded design; their "
                                 f"answers show the same methods, statements and trials; "
                                 f"pooled")
                continue
            what = "answers (no recorded design)"
        da, db = ((versions[first]["design"], versions[v]["design"]) if recorded else
                  (_data_design(tables, version_of, first), _data_design(tables, version_of, v)))
        shown = "; ".join(f"{key} ({_shown(da.get(key))} in {first}, {_shown(db.get(key))} "
                          f"in {v})" for key in differ)
        raise BadInput(f"versions {first} and {v} cannot be pooled: their {what} differ in "
                       f"{shown}; analyse one at a time with --version N")


def _shown(value) -> str:
    """A design value for a message: ids of a list of methods or statements, short values."""
    if isinstance(value, list):
        return ", ".join(str(x.get("id", "?")) if isinstance(x, dict) else str(x)
                         for x in value) or "none"
    if isinstance(value, dict):
        return ", ".join(f"{k} {v}" for k, v in _strip_texts(value).items())
    return "none" if value is None else str(value)


# --------------------------------------------------------------------------- conditions
# Between-subject conditions (analysis.conditions): the tables of each, and their pooling.

def condition_names(tables: dict) -> list:
    """The conditions of participants.csv's ``condition`` column (sorted by name) when there
    are at least two; else []."""
    pp = tables["participants"]
    if CONDITION_COLUMN not in pp.columns:
        return []
    values = pp[CONDITION_COLUMN]
    empty = values.isna() | (values.astype(str).str.strip() == "")
    if empty.any() and not empty.all():
        i = empty.to_numpy().nonzero()[0][0]
        raise BadInput(f"participants.csv line {file_line(pp, i)}: {CONDITION_COLUMN} is "
                       f"empty while other participants have one")
    names = sorted(set(values[~empty].astype(str).str.strip()))
    return names if len(names) >= 2 else []


def select_condition(tables: dict, name: str, source: str = "") -> dict:
    """The tables of one condition's participants (``--condition NAME``)."""
    pp = tables["participants"]
    if CONDITION_COLUMN not in pp.columns:
        raise BadInput(f"--condition {name}: {source or 'the data'} have no "
                       f"{CONDITION_COLUMN} column (a study without conditions)")
    present = sorted(set(pp[CONDITION_COLUMN].dropna().astype(str).str.strip()) - {""})
    if name not in present:
        raise BadInput(f"--condition {name}: not in {source or 'the data'} (conditions: "
                       f"{', '.join(present) or 'none'})")
    return split_tables(tables, [name])[name]


def split_tables(tables: dict, names: list) -> dict:
    """name -> the tables of that condition's participants."""
    pp = tables["participants"]
    cond = pp[CONDITION_COLUMN].astype(str).str.strip()
    out = {}
    for name in names:
        people = set(pp.loc[cond == name, "participant"].astype(str).str.strip())
        out[name] = {k: (df[df["participant"].astype(str).str.strip().isin(people)]
                         if "participant" in df.columns else df) for k, df in tables.items()}
    return out


def shared_methods(parts: dict) -> list:
    """The methods every condition's rankings show, in the first condition's order of appearance."""
    sets = [list(dict.fromkeys(p["rankings"]["method"].astype(str).str.strip()))
            for p in parts.values()]
    common = set.intersection(*(set(s) for s in sets)) if sets else set()
    return [m for m in dict.fromkeys(m for s in sets for m in s) if m in common]


def pooled_tables(tables: dict, methods: list) -> dict:
    """The tables on ``methods`` only: ranks and screen positions renumbered 1..k within each
    trial (the order among the kept methods is kept)."""
    out = dict(tables)
    rk = tables["rankings"]
    keep = rk["method"].astype(str).str.strip().isin(methods)
    if keep.all():
        return out
    rk = rk[keep].copy()
    key = [rk["participant"].astype(str).str.strip(), rk["trial"]]
    for col in ("rank", "position"):
        rk[col] = pd.to_numeric(rk[col], errors="coerce").groupby(key).rank(method="first") \
            .astype("int64")
    out["rankings"] = rk
    lk = tables["likert"]
    out["likert"] = lk[lk["method"].astype(str).str.strip().isin(methods)]
    return out


def condition_design(mapping: dict | None, entry: dict | None) -> dict | None:
    """A data package ``design`` for one condition: its methods replaced by the condition's
    ``methods`` (ids or method objects) when it overrides them."""
    if mapping is None or not entry or "methods" not in entry:
        return mapping
    by_id = {m["id"]: m for m in mapping.get("methods", []) if isinstance(m, dict)}
    methods = []
    for m in entry["methods"]:
        if isinstance(m, str):
            methods.append(by_id.get(m, {"id": m}))
        elif isinstance(m, dict):
            methods.append(m)
        else:
            raise BadInput(f"datapackage.json: conditions[{entry.get('name')!r}].methods must "
                           f"list method ids or objects, got {m!r}")
    return dict(mapping, methods=methods)


def union_design(mapping: dict | None, entries: list) -> dict | None:
    """The design with every condition's methods (for the pooled data)."""
    if mapping is None:
        return None
    methods = list(mapping.get("methods", []))
    ids = {m.get("id") for m in methods if isinstance(m, dict)}
    for e in entries:
        for m in (condition_design(mapping, e) or {}).get("methods", []):
            if m.get("id") not in ids:
                methods.append(m)
                ids.add(m.get("id"))
    return dict(mapping, methods=methods)


def recorded_conditions(doc: dict | None) -> dict:
    """name -> condition entry of a data package's ``conditions``."""
    if not doc or not doc.get("conditions"):
        return {}
    entries = doc["conditions"]
    if not isinstance(entries, list) or not all(isinstance(e, dict) and "name" in e
                                                for e in entries):
        raise BadInput(f"datapackage.json: conditions must be a list of objects with a name, "
                       f"got {entries!r}")
    return {str(e["name"]): e for e in entries}
