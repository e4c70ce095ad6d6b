"""Wiring between the parts that none of them may do itself.

The analysis reads answers as export tables; reading them out of a study
database is the study app's exporter's job.  This module, above both, hands
one to the other.
"""
from __future__ import annotations

from caristudy_common.errors import BadInput


def load_answers(data_dir=None, db=None, study: str | None = None):
    """A study's validated answers (``analysis.data.StudyData``) from export CSVs or a database.

    Parameters
    ----------
    data_dir : folder with the export CSVs (``caristudy export`` writes them), or None
    db : SQLAlchemy URL or SQLite path of a study database, or None (exactly one of the two)
    study : keep only this study slug
    """
    from analysis.data import load

    if (data_dir is None) == (db is None):
        raise BadInput("give exactly one of --data DIR or --db DB")
    if data_dir is not None:
        return load(data_dir=data_dir, study=study)
    from study_app.export import load_tables, recorded_designs

    tables = load_tables(str(db), include_all=False, study=study)
    design = _one_design(recorded_designs(str(db)), tables, study)
    if design is not None:
        tables["design"] = design
    return load(tables=tables, study=study, source=str(db))


def _one_design(designs: dict, tables: dict, study: str | None):
    """The design the server recorded for the analysed study, or None when the
    database holds none (written before designs were recorded) or several
    studies are analysed together (``analysis.data`` then reads the design
    off the answers)."""
    slugs = [study] if study else sorted(set(tables["participants"]["study"])) or sorted(designs)
    if len(slugs) != 1:
        return None
    return designs.get(slugs[0])
