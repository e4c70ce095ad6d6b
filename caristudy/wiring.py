"""Wiring between the parts that none of them may do itself.

The analysis reads answers as export tables; reading them out of a study
database is the study app's exporter's job.  This module, above both, hands
one to the other.
"""
from __future__ import annotations

from caristudy_common.errors import BadInput


def load_answers(data_dir=None, db=None, study: str | None = None, version=None,
                 include_pilot: bool = False):
    """A study's validated answers (``analysis.data.StudyData``) from export CSVs or a database.

    Parameters
    ----------
    data_dir : folder with the export CSVs (``caristudy export`` writes them), or None
    db : SQLAlchemy URL or SQLite path of a study database, or None (exactly one of the two)
    study : keep only this study slug
    version : study version(s) to analyse (``analysis.versions.parse_version``; None: the latest)
    include_pilot : keep pilot participants (default: left out)
    """
    from analysis.data import load

    if (data_dir is None) == (db is None):
        raise BadInput("give exactly one of --data DIR or --db DB")
    if data_dir is not None:
        return load(data_dir=data_dir, study=study, version=version,
                    include_pilot=include_pilot)
    tables = _database_tables(str(db), study, include_pilot)
    return load(tables=tables, study=study, source=str(db), version=version,
                include_pilot=include_pilot)


def _database_tables(db: str, study: str | None, include_pilot: bool) -> dict:
    """The export tables of ``db`` with the recorded design beside them.

    ``analysis.data.load`` chooses the version and the pilots on the rows'
    ``study_version`` / ``pilot`` columns; an exporter that leaves pilots out
    by default must be asked for them here (``include_pilot``).
    """
    from study_app.export import load_tables, recorded_designs

    tables = load_tables(db, include_all=False, study=study)
    design = _one_design(recorded_designs(db), tables, study)
    if design is not None:
        tables["design"] = design
    return tables


def _one_design(designs: dict, tables: dict, study: str | None):
    """The design the server recorded for the analysed study, or None when the
    database holds none (written before designs were recorded) or several
    studies are analysed together (``analysis.data`` then reads the design
    off the answers)."""
    slugs = [study] if study else sorted(set(tables["participants"]["study"])) or sorted(designs)
    if len(slugs) != 1:
        return None
    return designs.get(slugs[0])
