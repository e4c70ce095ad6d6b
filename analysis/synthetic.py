"""Synthetic study answers from a :class:`~analysis.preference.PreferenceModel`.

The tables follow the export contract exactly (as ``caristudy export`` writes
them), so the analysis can be tried, tested and benchmarked without a study.
Trial order, screen positions and Likert page order are randomized per
participant as in the protocol; response times are log-normal.
"""
from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.constants import (COMPLETED, IDENTITY_NAMES, LIKERT_COLUMNS, METHODS,
                                PARTICIPANTS_COLUMNS, RANKINGS_COLUMNS, STATEMENTS, TABLE_FILES)
from analysis.preference import PreferenceModel
from caristudy_common.contract import (DATAPACKAGE_FILE, DEFAULT_SCALE_LABELS, METHOD_LABELS,
                                       STATEMENT_TEXT)
from caristudy_common.errors import BadInput

# Typical times (ms): a ranking trial ~ 15 s, a Likert answer ~ 4 s.
_RT_RANK_MS = 15000
_RT_LIKERT_MS = 4000
_START = datetime(2025, 3, 3, 9, 0, tzinfo=timezone.utc)


def simulate_tables(model: PreferenceModel | None = None, participants: int = 49,
                    seed: int = 0, identities=IDENTITY_NAMES, methods=METHODS,
                    statements=STATEMENTS) -> dict:
    """Simulate a complete study.

    Parameters
    ----------
    model : PreferenceModel, optional
        Default: no preference (:meth:`PreferenceModel.uniform`).
    participants : int
        Number of (completed) participants.
    seed : int
        Seed of every random draw.
    identities, methods, statements : sequence of str
        The design (default: the study's 12 identities, 5 methods, 3 statements).

    Returns
    -------
    dict
        ``{"rankings", "likert", "participants"}`` DataFrames with the export
        contract's columns.
    """
    if participants < 1:
        raise BadInput(f"participants must be at least 1, got {participants}")
    model = model or PreferenceModel.uniform(methods)
    rng = np.random.default_rng(seed)
    n, t, k = int(participants), len(identities), len(methods)
    pids = np.array([f"P{i:05d}" for i in range(1, n + 1)], dtype=object)

    ranks = model.sample_ranks(n, t, methods, rng)                       # n x t x k
    trial_of = rng.permuted(np.tile(np.arange(t), (n, 1)), axis=1)     # identity j shown as trial
    positions = rng.permuted(np.tile(np.arange(1, k + 1), (n, t, 1)), axis=2)
    rt_trial = np.rint(rng.lognormal(np.log(_RT_RANK_MS), 0.5, size=(n, t)))
    order = np.argsort(trial_of, axis=1)                                 # rows in trial order
    idx_p = np.repeat(np.arange(n), t * k)
    idx_i = np.repeat(order.reshape(-1), k)
    idx_m = np.tile(np.arange(k), n * t)
    rankings = pd.DataFrame({
        "participant": pids[idx_p],
        "trial": trial_of[idx_p, idx_i] + 1,
        "identity": np.asarray(identities, dtype=object)[idx_i],
        "method": np.asarray(methods, dtype=object)[idx_m],
        "position": positions[idx_p, idx_i, idx_m],
        "rank": ranks[idx_p, idx_i, idx_m],
        "rt_ms": rt_trial[idx_p, idx_i].astype(np.int64),
    }, columns=list(RANKINGS_COLUMNS))

    scores = model.sample_likert(n, methods, statements, rng)           # n x k x s
    s = len(statements)
    page = rng.permuted(np.tile(np.arange(k), (n, 1)), axis=1)          # Likert page order
    jp = np.repeat(np.arange(n), k * s)
    jm = np.repeat(page.reshape(-1), s)
    js = np.tile(np.arange(s), n * k)
    likert = pd.DataFrame({
        "participant": pids[jp],
        "method": np.asarray(methods, dtype=object)[jm],
        "statement": np.asarray(statements, dtype=object)[js],
        "score": scores[jp, jm, js],
        "rt_ms": np.rint(rng.lognormal(np.log(_RT_LIKERT_MS), 0.5, size=n * k * s)).astype(np.int64),
    }, columns=list(LIKERT_COLUMNS))

    start = pd.Timestamp(_START) + pd.to_timedelta(
        np.sort(rng.uniform(0, 14 * 24 * 3600, size=n)), unit="s")
    total_ms = rt_trial.sum(axis=1) + likert["rt_ms"].to_numpy().reshape(n, -1).sum(axis=1) \
        + rng.uniform(60_000, 180_000, size=n)
    end = start + pd.to_timedelta(total_ms, unit="ms")
    iso = "%Y-%m-%dT%H:%M:%SZ"
    people = pd.DataFrame({
        "participant": pids,
        "status": COMPLETED,
        "started_at": start.strftime(iso),
        "completed_at": end.strftime(iso),
        "age": rng.integers(18, 64, size=n),
        "gender": rng.choice(np.array(["female", "male", "other"], dtype=object), size=n,
                             p=[0.4, 0.55, 0.05]),
    }, columns=list(PARTICIPANTS_COLUMNS))
    return {"rankings": rankings, "likert": likert, "participants": people}


def write_tables(tables: dict, out, design: dict | None = None) -> list:
    """Write the tables as the export CSVs into ``out``; returns the paths.

    ``design``: also write ``datapackage.json`` with this ``design`` property
    (see :func:`simulated_design` and docs/own_study_interfaces.md).
    """
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInput(f"cannot create output folder {str(out)!r}: {exc.strerror}") from None
    paths = []
    for key, name in TABLE_FILES.items():
        path = out / name
        tables[key].to_csv(path, index=False)
        paths.append(path)
    if design is not None:
        path = out / DATAPACKAGE_FILE
        path.write_text(json.dumps(datapackage(tables, design), indent=1) + "\n",
                        encoding="utf-8")
        paths.append(path)
    return paths


def simulated_design(methods=METHODS, statements=STATEMENTS, points: int = 5,
                     labels: dict | None = None, texts: dict | None = None,
                     trials: int = len(IDENTITY_NAMES), generator: dict | None = None) -> dict:
    """The ``design`` property of a simulated export's data package.

    The layout of docs/own_study_interfaces.md; a simulated method's ``source``
    is ``"builtin"`` for the paper's five and ``"simulated"`` otherwise (there is
    no stimulus set), and there is no study file, so no ``study_digest``.
    Labels default to the paper's for its ids and to the id otherwise; the
    wording to the paper's for its statement ids and to the id otherwise.
    """
    labels, texts = labels or {}, texts or {}
    scale_labels = list(DEFAULT_SCALE_LABELS) if points == len(DEFAULT_SCALE_LABELS) else \
        [DEFAULT_SCALE_LABELS[0], DEFAULT_SCALE_LABELS[-1]]
    design = {
        "format": 1, "study": "simulated", "title": "Simulated participants (caristudy simulate)",
        "methods": [{"id": m, "label": labels.get(m, METHOD_LABELS.get(m, m)),
                     "source": "builtin" if m in METHOD_LABELS else "simulated", "params": {}}
                    for m in methods],
        "reference": True, "trials": int(trials),
        "statements": [{"id": s, "text": texts.get(s, STATEMENT_TEXT.get(s, s))}
                       for s in statements],
        "scale": {"points": int(points), "min": 1, "max": int(points), "labels": scale_labels}}
    if generator is not None:
        design["generator"] = generator
    return design


# Frictionless table schema field types of the export's columns.
_FIELD_TYPES = {"participant": "string", "trial": "integer", "identity": "string",
                "method": "string", "position": "integer", "rank": "integer",
                "rt_ms": "integer", "statement": "string", "score": "integer",
                "status": "string", "started_at": "datetime", "completed_at": "datetime",
                "age": "integer", "gender": "string"}


def datapackage(tables: dict, design: dict) -> dict:
    """A Frictionless tabular data package describing the CSVs of ``tables`` and the design."""
    resources = []
    for key, name in TABLE_FILES.items():
        fields = [{"name": str(c), "type": _FIELD_TYPES.get(str(c), "any")}
                  for c in tables[key].columns]
        resources.append({"name": key, "path": name, "profile": "tabular-data-resource",
                          "format": "csv", "mediatype": "text/csv", "encoding": "utf-8",
                          "schema": {"fields": fields}})
    return {"profile": "tabular-data-package", "name": "caristudy-simulated",
            "title": design.get("title", "caristudy export"), "resources": resources,
            "design": design}


def simulate_condition_tables(conditions: dict, participants: int = 40, seed: int = 0,
                              version: int = 1, statements=STATEMENTS,
                              identities=IDENTITY_NAMES, pilots: int = 0) -> dict:
    """Simulate a study with between-subject conditions, in the export's format.

    Parameters
    ----------
    conditions : dict
        name -> ``(model, methods)``: each condition's :class:`PreferenceModel`
        (or None: no preference) and method ids.
    participants : int
        Completed participants, assigned to the conditions balanced within one
        (sizes differ by at most one; the order of assignment is a seeded draw).
    seed : int
        Seed of every random draw (each condition draws from its own stream).
    version : int
        The ``study_version`` of every row.
    pilots : int
        Further participants marked ``pilot = true`` (the first conditions'
        models), as an admin's walks through the study.

    Returns
    -------
    dict
        ``{"rankings", "likert", "participants"}`` with the contract's columns,
        then ``study_version`` and ``condition`` (participants: then ``pilot``).
    """
    names = list(conditions)
    if len(names) < 1:
        raise BadInput("conditions: give at least one")
    rng = np.random.default_rng(seed)
    n_total = int(participants) + int(pilots)
    base = np.resize(np.arange(len(names)), int(participants))
    assign = list(rng.permutation(base)) + list(np.resize(np.arange(len(names)), int(pilots)))
    pilot = [False] * int(participants) + [True] * int(pilots)
    frames = {"rankings": [], "likert": [], "participants": []}
    for j, name in enumerate(names):
        who = [i for i in range(n_total) if assign[i] == j]
        if not who:
            continue
        model, methods = conditions[name]
        t = simulate_tables(model, participants=len(who), seed=seed * 1000 + j + 1,
                            identities=identities, methods=methods, statements=statements)
        ids = {f"P{i:05d}": f"P{who[i - 1] + 1:05d}" for i in range(1, len(who) + 1)}
        for key, df in t.items():
            df = df.assign(participant=df["participant"].map(ids), study_version=int(version),
                           condition=name)
            if key == "participants":
                df["pilot"] = np.where([pilot[int(p[1:]) - 1] for p in df["participant"]],
                                       "true", "false")
            frames[key].append(df)
    out = {}
    for key, parts in frames.items():
        df = pd.concat(parts, ignore_index=True)
        order = df["participant"].str[1:].astype(int)
        out[key] = df.iloc[np.lexsort([np.arange(len(df)), order.to_numpy()])] \
            .reset_index(drop=True)
    return out
