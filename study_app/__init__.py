"""The browser study: consent, ranking trials, Likert ratings, stored in SQLite
(or PostgreSQL), with admin pages and the export.

Public API
----------
create_app(config=None)          Flask application factory
load_study(path, stimuli=None)   read and validate a study TOML file
load_stimulus_set(folder)        read and validate a stimulus folder (manifest.csv)
load_tables(db, include_all=False) -> {"rankings", "likert", "participants"} DataFrames
export(db, out, include_all=False) write the three contract CSVs and datapackage.json
make_engine(db), upgrade(engine) database connection and Alembic migrations
williams_square(n), plan_participant(study, seq)  the counterbalanced design
"""
from .app import create_app
from .db import make_engine, upgrade
from .design import plan_participant, williams_square
from .export import export, load_tables
from .stimulus_set import load_stimulus_set
from .study import load_study

__all__ = ["create_app", "load_study", "load_stimulus_set", "load_tables", "export",
           "make_engine", "upgrade", "williams_square", "plan_participant"]
