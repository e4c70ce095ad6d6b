"""A study's design as the analysis needs it: methods, statements, scale.

Read from the export's ``datapackage.json`` (its ``design`` property, see
docs/own_study_interfaces.md; :func:`analysis.versions.read_package` reads the file) when the
data folder has one, else inferred
from the CSVs (:func:`infer_design`).  The paper's design (its five methods
in order, its three statements, 5 points) is the default and the only one
that gets the paper's labels and the replication table
(:func:`caristudy_common.contract.is_paper_design`).

Inferred from the CSVs (no data package):

* methods: every id in ``rankings.csv`` (each must match
  :data:`caristudy_common.contract.ID_PATTERN`), the paper's five first in the
  paper's order, then the others in the order they first appear;
* statements: every id in ``likert.csv`` (same pattern, same order rule);
* scale: 1..K with K the largest score seen, but at least 5 (the paper's
  scale): a score above 5 says that the scale has at least that many points;
  a study on a 7-point scale in which nobody answered 6 or 7 is read as a
  5-point one.  Scores must be integers from 1 to 11 (the largest scale).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

from caristudy_common.contract import (DATAPACKAGE_FILE, DEFAULT_SCALE_LABELS, ID_PATTERN,
                                       ID_RE, LIKERT_MAX, LIKERT_MIN, MAX_SCALE_POINTS,
                                       MAX_STATEMENTS, MAX_STUDY_METHODS, METHOD_LABELS, METHODS,
                                       MIN_SCALE_POINTS, STATEMENT_TEXT, STATEMENTS,
                                       is_paper_design)
from caristudy_common.errors import BadInput

#: Where a design came from (``Design.source``).
FROM_DATAPACKAGE, FROM_DATA = "datapackage", "data"
#: The paper's scale.
PAPER_POINTS = LIKERT_MAX - LIKERT_MIN + 1


@dataclass(frozen=True)
class Design:
    """Methods, statements and scale of a study.

    Attributes
    ----------
    methods : tuple of str
        Method ids in the study's order (tables and figures use it).
    labels : dict
        Method id -> display name.
    statements : tuple of str
        Likert statement ids in order.
    statement_text : dict
        Statement id -> wording.
    points : int
        Points of the Likert scale (scores 1..points).
    scale_labels : tuple of str
        The scale's labels: one per point, or the two ends, or empty (unknown).
    source : str
        ``"datapackage"`` or ``"data"`` (inferred from the CSVs).
    where : str
        The file the design was read from, for messages.
    """

    methods: tuple
    labels: dict = field(default_factory=dict)
    statements: tuple = ()
    statement_text: dict = field(default_factory=dict)
    points: int = PAPER_POINTS
    scale_labels: tuple = ()
    source: str = FROM_DATA
    where: str = ""

    @property
    def is_paper(self) -> bool:
        """The paper's design: its five methods in order, its three statements, 5 points."""
        return is_paper_design(self.methods, self.statements, self.points)

    def label(self, method) -> str:
        return self.labels.get(method, str(method))

    def text(self, statement) -> str:
        return self.statement_text.get(statement, str(statement))

    @property
    def scale_ends(self) -> tuple:
        """(lowest, highest) label, or () when the labels are unknown."""
        return (self.scale_labels[0], self.scale_labels[-1]) if self.scale_labels else ()

    def with_paper_labels(self) -> "Design":
        """The paper's labels for the paper's method ids (``--paper``, or the paper's design)."""
        labels = dict(self.labels)
        labels.update({m: METHOD_LABELS[m] for m in self.methods if m in METHOD_LABELS})
        return replace(self, labels=labels)

    def restricted(self, methods, statements) -> "Design":
        """The design with only these methods and statements (those the data hold), in order."""
        return replace(self, methods=tuple(m for m in self.methods if m in set(methods)),
                       statements=tuple(s for s in self.statements if s in set(statements)))

    def describe(self) -> dict:
        """The design as plain data (stats.json's ``design`` for a design not the paper's)."""
        return {"source": self.source, "where": self.where, "methods": list(self.methods),
                "labels": {m: self.label(m) for m in self.methods},
                "statements": list(self.statements),
                "statement_text": {s: self.text(s) for s in self.statements},
                "points": int(self.points), "scale_labels": list(self.scale_labels)}


def paper_design() -> Design:
    """The paper's design with its labels, wording and scale."""
    return Design(methods=METHODS, labels=dict(METHOD_LABELS), statements=STATEMENTS,
                  statement_text=dict(STATEMENT_TEXT), points=PAPER_POINTS,
                  scale_labels=DEFAULT_SCALE_LABELS)


def _ordered(ids) -> tuple:
    """The paper's ids first, in the paper's order, then the others as first seen."""
    seen = list(dict.fromkeys(ids))
    paper = [m for m in METHODS + STATEMENTS if m in seen]
    return tuple(paper + [m for m in seen if m not in paper])


def infer_design(method_ids, statement_ids, max_score, where: str = "") -> Design:
    """The design the CSVs imply (module docstring): ids as they appear, scale 1..max(5, K).

    ``method_ids`` / ``statement_ids``: the ids in the order they appear
    (checked against the id pattern by the caller); ``max_score``: the largest
    score seen, or None.
    """
    methods = _ordered(method_ids)
    statements = _ordered(statement_ids)
    points = max(PAPER_POINTS, int(max_score) if max_score is not None else PAPER_POINTS)
    design = Design(methods=methods, labels={m: m for m in methods}, statements=statements,
                    statement_text={s: STATEMENT_TEXT.get(s, s) for s in statements},
                    points=points,
                    scale_labels=DEFAULT_SCALE_LABELS if points == PAPER_POINTS else (),
                    source=FROM_DATA, where=where)
    return design.with_paper_labels() if design.is_paper else design


# --------------------------------------------------------------------------- datapackage.json

def _bad(where, key, message):
    raise BadInput(f"{where}: {key} {message}")


def _id(where, key, value, what):
    if not isinstance(value, str) or not ID_RE.match(value):
        _bad(where, key, f"is {value!r}: a {what} id must match {ID_PATTERN}")
    return value


def _text(where, key, value):
    if not isinstance(value, str) or not value.strip():
        _bad(where, key, f"is {value!r}, not a non-empty string")
    return value


def _entries(where, key, items, what, text_key, shape, default) -> tuple:
    """The ids of a list of ``{"id", <text_key>?}`` objects (checked, distinct) and each id's
    text (``default(id)`` when it has none): the design's methods and statements."""
    ids, texts = [], {}
    for i, item in enumerate(items):
        at = f"{key}[{i}]"
        if not isinstance(item, dict):
            _bad(where, at, f"must be {shape}, got {item!r}")
        iid = _id(where, f"{at}.id", item.get("id"), what)
        if iid in ids:
            _bad(where, f"{at}.id", f"{iid!r} is listed twice")
        ids.append(iid)
        texts[iid] = (_text(where, f"{at}.{text_key}", item[text_key]) if text_key in item
                      else default(iid))
    return ids, texts


def design_from_mapping(design, where: str = DATAPACKAGE_FILE) -> Design:
    """A :class:`Design` from a data package's ``design`` property (checked; errors name the key).

    Keys read: ``methods`` (list of ``{"id", "label"?}``, 2-8 of them),
    ``statements`` (list of ``{"id", "text"}``, at most 10), ``scale``
    (``{"points", "min"?, "max"?, "labels"?}``; needed when there are statements).
    Other keys (sources, parameters, digests) are the export's and not read here.
    """
    if not isinstance(design, dict):
        _bad(where, "design", f"must be an object, got {type(design).__name__}")
    methods = design.get("methods")
    if not isinstance(methods, list) or not methods:
        _bad(where, "design.methods", f"must be a non-empty list, got {methods!r}")
    if len(methods) > MAX_STUDY_METHODS:
        _bad(where, "design.methods", f"lists {len(methods)} methods; a study has at most "
                                      f"{MAX_STUDY_METHODS}")
    ids, labels = _entries(where, "design.methods", methods, "method", "label",
                           "an object with an 'id'", lambda mid: mid)
    statements = design.get("statements", [])
    if not isinstance(statements, list):
        _bad(where, "design.statements", f"must be a list, got {statements!r}")
    if len(statements) > MAX_STATEMENTS:
        _bad(where, "design.statements", f"lists {len(statements)} statements; at most "
                                         f"{MAX_STATEMENTS}")
    sids, text = _entries(where, "design.statements", statements, "statement", "text",
                          "an object with 'id' and 'text'",
                          lambda sid: STATEMENT_TEXT.get(sid, sid))
    scale = design.get("scale")
    if scale is None:
        if sids:
            _bad(where, "design.scale", "is missing (the statements need a scale)")
        points, scale_labels = PAPER_POINTS, DEFAULT_SCALE_LABELS
    else:
        if not isinstance(scale, dict):
            _bad(where, "design.scale", f"must be an object, got {scale!r}")
        points = scale.get("points")
        if isinstance(points, bool) or not isinstance(points, int) \
                or not MIN_SCALE_POINTS <= points <= MAX_SCALE_POINTS:
            _bad(where, "design.scale.points", f"is {points!r}, not an integer from "
                                               f"{MIN_SCALE_POINTS} to {MAX_SCALE_POINTS}")
        for key, want in (("min", 1), ("max", points)):
            if key in scale and scale[key] != want:
                _bad(where, f"design.scale.{key}", f"is {scale[key]!r}; scores run 1..points, "
                                                   f"so it must be {want}")
        scale_labels = scale.get("labels", [])
        if not isinstance(scale_labels, list) or len(scale_labels) not in (0, 2, points):
            _bad(where, "design.scale.labels", f"must list the two end labels or one per point "
                                               f"({points}), got {scale_labels!r}")
        scale_labels = tuple(_text(where, f"design.scale.labels[{i}]", v)
                             for i, v in enumerate(scale_labels))
    out = Design(methods=tuple(ids), labels=labels, statements=tuple(sids),
                 statement_text=text, points=points, scale_labels=scale_labels,
                 source=FROM_DATAPACKAGE, where=str(where))
    return out.with_paper_labels() if out.is_paper else out
