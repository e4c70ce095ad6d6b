"""Wiring between the parts that none of them may do itself.

The analysis reads answers as export tables; reading them out of a study
database is the study app's exporter's job.  This module, above both, hands
one to the other.
"""
from __future__ import annotations

from caristudy_common.errors import BadInput


def load_answers(data_dir=None, db=None, study: str | None = None, version=None,
                 include_pilot: bool = False, condition: str | None = None):
    """A study's validated answers (``analysis.data.StudyData``) from export CSVs or a database.

    Parameters
    ----------
    data_dir : folder with the export CSVs (``caristudy export`` writes them), or None
    db : SQLAlchemy URL or SQLite path of a study database, or None (exactly one of the two)
    study : keep only this study slug
    version : study version(s) to analyse (``analysis.versions.parse_version``; None: the latest)
    include_pilot : keep pilot participants (default: left out)
    condition : analyse only this between-subject condition's participants
    """
    from analysis.data import load

    if (data_dir is None) == (db is None):
        raise BadInput("give exactly one of --data DIR or --db DB")
    if data_dir is not None:
        return load(data_dir=data_dir, study=study, version=version,
                    include_pilot=include_pilot, condition=condition)
    tables = _database_tables(str(db), study)
    return load(tables=tables, study=study, source=str(db), version=version,
                include_pilot=include_pilot, condition=condition)


def _database_tables(db: str, study: str | None) -> dict:
    """The export tables of ``db`` with the recorded design, versions and conditions beside
    them (the data package's ``design``, ``versions``, ``conditions``).

    The pilots are always read: ``analysis.data.load`` leaves them out unless
    ``include_pilot``, and says how many it left out.
    """
    from study_app.db import make_engine
    from study_app.export import load_tables, recorded_designs
    from study_app.versions import recorded_versions

    tables = load_tables(db, include_all=False, study=study, include_pilot=True)
    slug, design = _one_design(recorded_designs(db), tables, study)
    if design is not None:
        tables["design"] = design
        tables["conditions"] = design.get("conditions", [])
        engine = make_engine(db)
        try:
            tables["versions"] = [{k: v[k] for k in ("version", "digest", "design",
                                                      "created_at")}
                                  for v in recorded_versions(engine, slug)]
        finally:
            engine.dispose()
    return tables


def _one_design(designs: dict, tables: dict, study: str | None) -> tuple:
    """(slug, design) the server recorded for the analysed study; (None, None) when the
    database holds none (written before designs were recorded) or several studies
    are analysed together (``analysis.data`` then reads the design off the answers)."""
    slugs = [study] if study else sorted(set(tables["participants"]["study"])) or sorted(designs)
    if len(slugs) != 1:
        return None, None
    return slugs[0], designs.get(slugs[0])


def load_pairwise(data_dir=None, db=None, study: str | None = None):
    """A study's pairwise answers (issue #34) as ``(pairwise, participants, methods)``
    from export CSVs or a database, or None where it has none.

    ``pairwise`` holds every row of ``pairwise.csv`` (completed participants as
    the export writes them); ``participants`` the participants table (for the
    statuses) or None; ``methods`` the study's methods in order where its design
    is known (the data package, or the database's recorded design), else None.
    """
    import json
    from pathlib import Path

    import pandas as pd

    from analysis.pairwise_section import read_pairwise

    if (data_dir is None) == (db is None):
        raise BadInput("give exactly one of --data DIR or --db DB")
    design = None
    if data_dir is not None:
        df = read_pairwise(data_dir=data_dir)
        if df is None:
            return None
        people_path = Path(data_dir) / "participants.csv"
        people = pd.read_csv(people_path, dtype=str, keep_default_na=False) \
            if people_path.is_file() else None
        package = Path(data_dir) / "datapackage.json"
        if package.is_file():
            design = json.loads(package.read_text(encoding="utf-8")).get("design")
    else:
        from study_app.export import load_tables, recorded_designs

        tables = load_tables(str(db), include_all=False, study=study)
        df = read_pairwise(tables=tables)
        if df is None:
            return None
        people = tables["participants"]
        _, design = _one_design(recorded_designs(str(db)), tables, study)
    if study is not None and "study" in df.columns:
        df = df[df["study"] == study]
    methods = [m["id"] for m in design["methods"]] if design and design.get("methods") else None
    return df, people, methods
