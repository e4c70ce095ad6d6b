"""Fixtures of the study app tests: a stimulus set, study files, an app."""
from __future__ import annotations

import textwrap

import pytest

from study_app import create_app

from .stimuli_factory import build_set


@pytest.fixture(scope="session")
def stimulus_dir(tmp_path_factory):
    return build_set(tmp_path_factory.mktemp("stimuli"))


def write_study(folder, stimuli, *, slug="pilot", extra="", attention=True):
    att = textwrap.dedent("""
        [attention]
        instructed_item = true
        instructed_answer = 2
        repeat_trial = true
        """) if attention else ""
    text = textwrap.dedent(f"""
        slug = "{slug}"
        title = "Caricature pilot"
        description = "Rank and rate caricatures."
        stimuli = "{stimuli}"
        {"" if "trials =" in extra else "trials = 12"}
        {"" if "seed =" in extra else "seed = 7"}
        {extra}

        [consent]
        text = "Do you agree?"

        [[statements]]
        id = "identity"
        text = "They preserve the identity of the person"
        [[statements]]
        id = "expected"
        text = "They correspond to what would be expected of a caricature"
        [[statements]]
        id = "like"
        text = "I like the results"
        """) + att
    path = folder / f"{slug}.toml"
    path.write_text(text)
    return path


@pytest.fixture
def study_file(tmp_path, stimulus_dir):
    return write_study(tmp_path, stimulus_dir)


@pytest.fixture
def db_path(tmp_path):
    return tmp_path / "study.db"


@pytest.fixture
def app(study_file, db_path):
    return create_app({"DATABASE_URL": str(db_path), "STUDIES": [study_file],
                       "TESTING": True, "SESSION_COOKIE_SECURE": False})


@pytest.fixture
def client(app):
    return app.test_client()
