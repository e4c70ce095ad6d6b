"""Exclusion rules, applied before any statistic and listed in the report.

Rules (all configurable, see :class:`ExclusionRules`):

* status: only participants whose status is kept (default ``completed``);
* incomplete: a participant without every ranking trial (as many as the
  participant who ranked the most: every identity, or the study's ``trials``
  when each participant sees some of them) and every Likert answer is always
  dropped, since the within-subject tests need complete blocks;
* speeders: median ranking-trial time below a threshold, or total duration
  (completed_at - started_at) below a threshold (both off by default, since the
  paper excluded nobody);
* attention checks: participants.csv columns whose name starts with
  ``attention`` (or the ones named) holding pass/fail values; a failed check
  excludes.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.constants import COMPLETED, STATUSES
from analysis.data import StudyData
from caristudy_common.errors import BadInput

ATTENTION_PREFIX = "attention"
RETEST_COLUMN = "retest_tau"
_PASS = {"1", "true", "t", "yes", "y", "pass", "passed", "ok"}
_FAIL = {"0", "false", "f", "no", "n", "fail", "failed"}
EXCLUSION_COLUMNS = ["participant", "reason"]


@dataclass(frozen=True)
class ExclusionRules:
    """Which participants to leave out.

    Parameters
    ----------
    statuses : tuple of str
        Statuses kept (others are excluded with reason "status ...").
    min_median_trial_ms : float or None
        Speeders: exclude a participant whose median ranking ``rt_ms`` is below.
    min_duration_s : float or None
        Speeders: exclude a participant who took less than this in total.
    attention_columns : tuple of str or None
        participants.csv columns with pass/fail values; None = every column
        whose name starts with ``attention``.
    min_retest_tau : float or None
        Exclude a participant whose repeated ranking trial agrees less than
        this (Kendall's tau, participants.csv column ``retest_tau``).
    """

    statuses: tuple = (COMPLETED,)
    min_median_trial_ms: float | None = None
    min_duration_s: float | None = None
    attention_columns: tuple | None = None
    min_retest_tau: float | None = None

    def __post_init__(self):
        bad = [s for s in self.statuses if s not in STATUSES]
        if bad or not self.statuses:
            raise BadInput(f"exclusions: statuses {list(self.statuses)} must be a non-empty "
                           f"subset of {list(STATUSES)}")
        for name in ("min_median_trial_ms", "min_duration_s"):
            v = getattr(self, name)
            if v is not None and (not np.isfinite(v) or v < 0):
                raise BadInput(f"exclusions: {name} must be a non-negative number, got {v!r}")
        if self.min_retest_tau is not None and not -1 <= self.min_retest_tau <= 1:
            raise BadInput(f"exclusions: min_retest_tau must be in [-1, 1], got {self.min_retest_tau!r}")

    @classmethod
    def from_mapping(cls, mapping: dict, where: str = "exclusions") -> "ExclusionRules":
        """Rules from a dict (e.g. the ``[exclusions]`` table of a TOML file)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(mapping) - names)
        if unknown:
            raise BadInput(f"{where}: unknown setting(s) {unknown} (known: {sorted(names)})")
        kw = dict(mapping)
        for key in ("statuses", "attention_columns"):
            if key in kw and kw[key] is not None:
                if isinstance(kw[key], str) or not all(isinstance(s, str) for s in kw[key]):
                    raise BadInput(f"{where}: {key} must be a list of strings, got {kw[key]!r}")
                kw[key] = tuple(kw[key])
        for key in ("min_median_trial_ms", "min_duration_s", "min_retest_tau"):
            if key in kw and kw[key] is not None and (
                    isinstance(kw[key], bool) or not isinstance(kw[key], (int, float))):
                raise BadInput(f"{where}: {key} must be a number, got {kw[key]!r}")
        return cls(**kw)

    @classmethod
    def from_toml(cls, path) -> "ExclusionRules":
        """Rules from a TOML file: an ``[exclusions]`` table, or top-level keys."""
        import tomllib
        path = Path(path)
        try:
            doc = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise BadInput(f"{path}: exclusions file not found") from None
        except tomllib.TOMLDecodeError as exc:
            raise BadInput(f"{path}: not valid TOML ({exc})") from None
        table = doc.get("exclusions", doc)
        if not isinstance(table, dict):
            raise BadInput(f"{path}: [exclusions] must be a table")
        return cls.from_mapping(table, where=str(path))

    def describe(self) -> list:
        """The rules in words, for the report."""
        out = [f"status is one of: {', '.join(self.statuses)}",
               "complete data (every ranking trial and every Likert answer)"]
        if self.min_median_trial_ms is not None:
            out.append(f"median ranking time at least {self.min_median_trial_ms:g} ms")
        if self.min_duration_s is not None:
            out.append(f"total duration at least {self.min_duration_s:g} s")
        cols = ("every participants.csv column named attention*" if self.attention_columns is None
                else ", ".join(self.attention_columns) or "none")
        out.append(f"attention checks passed ({cols})")
        if self.min_retest_tau is not None:
            out.append(f"repeated-trial agreement (retest_tau) at least {self.min_retest_tau:g}")
        return out


def _attention_columns(pp: pd.DataFrame, rules: ExclusionRules) -> list:
    if rules.attention_columns is not None:
        missing = [c for c in rules.attention_columns if c not in pp.columns]
        if missing:
            raise BadInput(f"exclusions: attention column(s) {missing} are not in participants.csv "
                           f"(columns: {list(pp.columns)})")
        return list(rules.attention_columns)
    return [c for c in pp.columns if str(c).lower().startswith(ATTENTION_PREFIX)]


def _passed(values: pd.Series, column: str, strict: bool) -> pd.Series | None:
    """True/False/NA per participant; None when the column is not pass/fail (auto mode)."""
    text = values.astype("string").str.strip().str.lower()
    ok = text.isin(_PASS)
    fail = text.isin(_FAIL)
    unknown = ~(ok | fail) & text.notna() & (text != "")
    if unknown.any():
        if strict:
            i = unknown.to_numpy().nonzero()[0][0]
            raise BadInput(f"participants.csv line {i + 2}: attention column {column!r} holds "
                           f"{values.iloc[i]!r}, not a pass/fail value")
        return None
    return pd.Series(np.where(ok, True, np.where(fail, False, pd.NA)), index=values.index)


def _per_participant(pp: pd.DataFrame, values) -> pd.Series:
    """``values`` (one per row of participants.csv) indexed by participant id."""
    return pd.Series(np.asarray(values), index=pp["participant"].to_numpy())


def _mark(reason: pd.Series, mask_by_participant: pd.Series, text) -> None:
    """Give the participants in the mask this reason, unless they already have one.

    Parameters
    ----------
    reason : Series
        Participant -> reason so far (NA: kept); changed in place.
    mask_by_participant : Series of bool
        Participant -> whether the rule excludes them (missing: no).
    text : str or Series
        The reason, or a reason per participant.
    """
    m = mask_by_participant.reindex(reason.index).fillna(False).astype(bool)
    new = m & reason.isna()
    if isinstance(text, pd.Series):
        reason[new] = text.reindex(reason.index)[new]
    else:
        reason[new] = text


def _status_marks(pp: pd.DataFrame, rules: ExclusionRules) -> list:
    """The status rule: ``[(mask, reason)]`` for participants whose status is not kept."""
    status = _per_participant(pp, pp["status"].to_numpy())
    return [(~status.isin(rules.statuses), "status " + status.astype(str))]


def _completeness_marks(data: StudyData, index: pd.Index) -> list:
    """The completeness rule: ``[(mask, reason)]`` for participants lacking answers.

    Complete is as many ranking trials as the participant who ranked the most
    (every identity, or a study's ``trials`` when each participant sees some of
    the identities) and every Likert answer.

    Parameters
    ----------
    data : StudyData
    index : Index
        The participants' ids.

    Returns
    -------
    list of (Series, Series)
    """
    rk, lk = data.rankings, data.likert
    n_trials = rk.groupby("participant", observed=True)["trial"].nunique()
    full_trials = int(n_trials.max()) if len(n_trials) else 0
    trials = n_trials.reindex(index).fillna(0).astype(int)
    n_lik = lk.groupby("participant", observed=True).size().reindex(index).fillna(0)
    full_lik = len(data.methods) * lk["statement"].nunique() if len(lk) else 0
    incomplete = (trials < full_trials) | (n_lik < full_lik)
    text = ("incomplete: " + trials.astype(str) + f" of {full_trials} ranking trials, "
            + n_lik.astype(int).astype(str) + f" of {full_lik} Likert answers")
    return [(incomplete, text)]


def _speeder_marks(pp: pd.DataFrame, rk: pd.DataFrame, rules: ExclusionRules,
                   notes: list) -> list:
    """The speeder rules (median ranking time, total duration), where they are set.

    Parameters
    ----------
    pp, rk : DataFrame
        participants.csv and rankings.csv.
    rules : ExclusionRules
    notes : list of str
        Appended to when no ranking times were recorded.

    Returns
    -------
    list of (Series, Series)
    """
    marks = []
    if rules.min_median_trial_ms is not None:
        med = rk.groupby("participant", observed=True)["rt_ms"].median()
        fast = med < rules.min_median_trial_ms
        marks.append((fast, "speeder: median trial time " + med.round().astype("Int64").astype(str)
                      + f" ms < {rules.min_median_trial_ms:g} ms"))
        if med.isna().all() and len(med):
            notes.append("no ranking times (rt_ms) recorded: the speeder rule could not be applied")
    if rules.min_duration_s is not None:
        start = pd.to_datetime(pp["started_at"], utc=True, errors="coerce", format="ISO8601")
        end = pd.to_datetime(pp["completed_at"], utc=True, errors="coerce", format="ISO8601")
        dur = _per_participant(pp, (end - start).dt.total_seconds().to_numpy())
        fast = dur < rules.min_duration_s
        marks.append((fast, "speeder: total duration " + dur.round().astype("Int64").astype(str)
                      + f" s < {rules.min_duration_s:g} s"))
    return marks


def _attention_marks(pp: pd.DataFrame, rules: ExclusionRules, notes: list) -> list:
    """The attention checks: one ``(mask, reason)`` per pass/fail column.

    Columns found by name (``attention*``) that hold other values are noted in
    ``notes`` and not used; named columns (``rules.attention_columns``) must be
    pass/fail.
    """
    marks = []
    strict = rules.attention_columns is not None
    for col in _attention_columns(pp, rules):
        passed = _passed(pp[col], col, strict)
        if passed is None:
            notes.append(f"participants.csv column {col!r} is not pass/fail; not used as an "
                         f"attention check")
            continue
        failed = _per_participant(pp, (passed == False).to_numpy())  # noqa: E712
        marks.append((failed, f"failed attention check {col}"))
    return marks


def _retest_marks(pp: pd.DataFrame, rules: ExclusionRules) -> list:
    """The repeated-trial rule, where it is set: participants whose ``retest_tau`` is too low."""
    if rules.min_retest_tau is None:
        return []
    if RETEST_COLUMN not in pp.columns:
        raise BadInput(f"exclusions: min_retest_tau is set but participants.csv has no "
                       f"{RETEST_COLUMN!r} column")
    tau = _per_participant(pp, pd.to_numeric(pp[RETEST_COLUMN], errors="coerce").to_numpy())
    return [(tau < rules.min_retest_tau, "failed retest: retest_tau " + tau.round(2).astype(str)
             + f" < {rules.min_retest_tau:g}")]


def _kept(data: StudyData, keep: set) -> StudyData:
    """``data`` with only the participants in ``keep`` (rows renumbered)."""
    rk, lk, pp = data.rankings, data.likert, data.participants
    return StudyData(
        rankings=rk[rk["participant"].isin(keep)].reset_index(drop=True),
        likert=lk[lk["participant"].isin(keep)].reset_index(drop=True),
        participants=pp[pp["participant"].isin(keep)].reset_index(drop=True),
        methods=data.methods, source=data.source, partial_trials=data.partial_trials,
        design=data.design)


def apply_exclusions(data: StudyData, rules: ExclusionRules | None = None):
    """Drop excluded participants.

    Returns
    -------
    kept : StudyData
        The data of the participants kept.
    excluded : DataFrame
        Columns ``participant, reason`` (one row per excluded participant,
        the first rule that excluded them).
    notes : list of str
        Remarks for the report (e.g. attention columns that were ignored).
    """
    rules = rules or ExclusionRules()
    pp = data.participants
    notes = []
    reason = pd.Series(pd.NA, index=pp["participant"].to_numpy(), dtype="object")
    # In the rules' order: a participant's reason is the first rule that excludes them.
    marks = (_status_marks(pp, rules) + _completeness_marks(data, reason.index)
             + _speeder_marks(pp, data.rankings, rules, notes)
             + _attention_marks(pp, rules, notes) + _retest_marks(pp, rules))
    for mask, text in marks:
        _mark(reason, mask, text)
    excluded = reason.dropna()
    excluded_df = pd.DataFrame({"participant": excluded.index.astype(str),
                                "reason": excluded.to_numpy().astype(str)},
                               columns=EXCLUSION_COLUMNS)
    return _kept(data, set(reason.index[reason.isna()])), excluded_df, notes
