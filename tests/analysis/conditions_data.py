"""The two-condition export ``data/conditions40`` (issue 33), written reproducibly.

``write_conditions40(folder)`` writes it: 40 completed participants balanced over
two conditions (20 and 20) plus one pilot walk (condition ``shaded``, so that
``--include-pilot`` gives unequal groups of 21 and 20), study version 1,
statements ``identity`` and ``like`` on 5 points.  ``shaded`` shows edfm, sela,
geo1, geo2 with edfm preferred; ``sketch`` shows edfm, sela, geo1, deep with sela
preferred; they share edfm, sela and geo1.  Regenerate with
``python -m tests.analysis.conditions_data tests/analysis/data/conditions40``.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from analysis.preference import PreferenceModel
from analysis.synthetic import datapackage, simulate_condition_tables, simulated_design

SEED = 33
STATEMENTS = ["identity", "like"]
CONDITIONS = {"shaded": ["edfm", "sela", "geo1", "geo2"],
              "sketch": ["edfm", "sela", "geo1", "deep"]}
PREFERRED = {"shaded": "edfm", "sketch": "sela"}
ALL_METHODS = ["edfm", "sela", "geo1", "geo2", "deep"]


def conditions40_tables() -> dict:
    models = {name: (PreferenceModel.planted(PREFERRED[name], 1.6, methods=methods,
                                             statements=STATEMENTS), methods)
              for name, methods in CONDITIONS.items()}
    return simulate_condition_tables(models, participants=40, seed=SEED,
                                     statements=STATEMENTS, pilots=1)


def conditions40_package(tables: dict) -> dict:
    design = simulated_design(ALL_METHODS, STATEMENTS)
    doc = datapackage(tables, design)
    doc["versions"] = [{"version": 1, "digest": "0" * 64, "design": design,
                        "created_at": "2025-03-03T09:00:00Z"}]
    doc["conditions"] = [{"name": name, "methods": methods}
                         for name, methods in CONDITIONS.items()]
    return doc


def write_conditions40(folder) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tables = conditions40_tables()
    for key in ("rankings", "likert", "participants"):
        tables[key].to_csv(folder / f"{key}.csv", index=False)
    (folder / "datapackage.json").write_text(
        json.dumps(conditions40_package(tables), indent=1) + "\n", encoding="utf-8")
    return folder


if __name__ == "__main__":
    write_conditions40(sys.argv[1])
