"""Study files, stimulus folders, the command line and the schema."""
from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext

from caristudy_common.errors import BadInput
from study_app import load_stimulus_set, load_study, make_engine, upgrade
from study_app.models import Base
from tests.helpers import run_cli

from .conftest import write_study
from .helpers import Participant

ROOT = Path(__file__).resolve().parents[2]


def caristudy(*args, input=None):
    return run_cli(*args, input=input, cwd=ROOT)


def test_example_study_file_parses(stimulus_dir):
    study = load_study(ROOT / "examples" / "study.toml", stimuli=stimulus_dir)
    assert study.slug == "caricatures" and study.trials == 12
    assert study.statement_ids == ["identity", "expected", "like"]
    assert study.attention.instructed_item and study.attention.repeat_trial


def test_relative_stimuli_resolve_against_the_study_file(tmp_path, stimulus_dir):
    shutil.copytree(stimulus_dir, tmp_path / "set")
    f = write_study(tmp_path, "set")
    assert load_study(f).stimuli.root == (tmp_path / "set").resolve()


@pytest.mark.parametrize("extra, words", [
    ("colour = 'red'", "unknown key"),
    ("methods = ['edfm', 'cubism']", "methods"),
    ("trials = 13", "'trials' is 13"),
    ("repeat_visits = 'maybe'", "repeat_visits"),
    ("redirect_url = 'ftp://x'", "redirect_url"),
    ("seed = 'x'", "'seed' must be int"),
    ("practice_identity = 'id99'", "practice_identity"),
])
def test_bad_study_files_name_the_problem(tmp_path, stimulus_dir, extra, words):
    f = write_study(tmp_path, stimulus_dir, extra=extra)
    with pytest.raises(BadInput, match=words):
        load_study(f)


def test_bad_toml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("title = ")
    with pytest.raises(BadInput, match="not valid TOML"):
        load_study(bad)
    with pytest.raises(BadInput, match="does not exist"):
        load_study(tmp_path / "nope.toml")


def _rewrite_manifest(folder, fn):
    path = Path(folder) / "manifest.csv"
    rows = list(csv.DictReader(path.open()))
    rows, fields = fn(rows)
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)


@pytest.mark.parametrize("change, words", [
    (lambda rows: ([{k: v for k, v in r.items() if k != "method"} for r in rows],
                   ["image_id", "identity", "file", "seed", "status", "quality"]),
     "lacks the column"),
    (lambda rows: ([dict(r, status="meh") if i == 2 else r for i, r in enumerate(rows)],
                   list(rows[0])), "status 'meh' is not one of"),
    # any id matching ID_PATTERN is a method (issue #29); an ill-formed one is refused
    (lambda rows: ([dict(r, method="Cubism!") if i == 3 else r for i, r in enumerate(rows)],
                   list(rows[0])), "method 'Cubism!' must match"),
    (lambda rows: ([dict(r, file="images/none.png") if i == 0 else r for i, r in enumerate(rows)],
                   list(rows[0])), "does not exist"),
    (lambda rows: ([dict(r, image_id=rows[0]["image_id"]) if i == 1 else r for i, r in enumerate(rows)],
                   list(rows[0])), "duplicate image_id"),
    (lambda rows: ([dict(r, file="../../etc/passwd.png") if i == 0 else r for i, r in enumerate(rows)],
                   list(rows[0])), "outside"),
])
def test_bad_manifests_name_the_problem(tmp_path, stimulus_dir, change, words):
    folder = tmp_path / "set"
    shutil.copytree(stimulus_dir, folder)
    _rewrite_manifest(folder, change)
    with pytest.raises(BadInput, match=words):
        load_stimulus_set(folder)


def test_incomplete_identity_is_refused_by_trials(tmp_path, stimulus_dir):
    folder = tmp_path / "set"
    shutil.copytree(stimulus_dir, folder)
    _rewrite_manifest(folder, lambda rows: ([r for r in rows if not (
        r["identity"] == "id03" and r["method"] == "deep")], list(rows[0])))
    with pytest.raises(BadInput, match="11 identities have images"):
        load_study(write_study(tmp_path, folder))


def test_migrations_match_the_models(tmp_path):
    engine = make_engine(tmp_path / "m.db")
    upgrade(engine)
    upgrade(engine)  # idempotent
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    assert diff == []
    with engine.connect() as conn:
        assert conn.exec_driver_sql("pragma journal_mode").scalar() == "wal"


def test_cli_export_writes_the_csvs(client, db_path, tmp_path):
    Participant(client).complete()
    out = tmp_path / "out"
    r = caristudy("export", "--db", str(db_path), "--out", str(out))
    assert r.returncode == 0, r.stderr
    for name, n in (("rankings", 60), ("likert", 15), ("participants", 1)):
        with (out / f"{name}.csv").open() as fh:
            assert len(list(csv.DictReader(fh))) == n
    header = (out / "rankings.csv").read_text().splitlines()[0]
    assert header.startswith("participant,trial,identity,method,position,rank,rt_ms")


def test_cli_errors_exit_2_with_one_line(tmp_path, stimulus_dir):
    r = caristudy("export", "--db", str(tmp_path / "missing.db"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "does not exist" in r.stderr and "Traceback" not in r.stderr
    r = caristudy("serve", "--study", str(tmp_path / "nope.toml"), "--db", str(tmp_path / "d.db"))
    assert r.returncode == 2 and "does not exist" in r.stderr and "Traceback" not in r.stderr
    f = write_study(tmp_path, stimulus_dir, extra="trials = 40")
    r = caristudy("serve", "--study", str(f), "--db", str(tmp_path / "d.db"))
    assert r.returncode == 2 and "'trials' is 40" in r.stderr
    r = caristudy("export", "--db", "postgresql://nobody@127.0.0.1:1/none", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "cannot open database" in r.stderr and "Traceback" not in r.stderr
    r = caristudy("admin", "set-password", "--db", str(tmp_path / "d.db"), "--password-stdin",
                  input="short\n")
    assert r.returncode == 2 and "at least 8" in r.stderr


def test_the_server_environment_gives_the_workers_the_same_configuration(
        tmp_path, stimulus_dir, monkeypatch):
    from study_app.app import _config_from_env, config_environment

    study = write_study(tmp_path, stimulus_dir)
    env = config_environment("sqlite:///" + str(tmp_path / "s.db"), [study], stimulus_dir,
                             MIGRATE=False, SESSION_COOKIE_SECURE=True)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    assert _config_from_env() == {
        "DATABASE_URL": "sqlite:///" + str(tmp_path / "s.db"),
        "STUDIES": [str(Path(study).resolve())], "STIMULI": str(Path(stimulus_dir).resolve()),
        "SESSION_COOKIE_SECURE": True, "MIGRATE": False}


def test_a_server_worker_builds_its_app_from_the_environment_and_freezes_start_up(
        tmp_path, stimulus_dir):
    # in a process of its own: a frozen heap is never collected
    from study_app.app import config_environment

    study = write_study(tmp_path, stimulus_dir)
    env = config_environment("sqlite:///" + str(tmp_path / "s.db"), [study], stimulus_dir)
    code = ("import gc, json; from study_app.app import serve_app; app = serve_app(); "
            "r = app.test_client().get('/api/studies'); "
            "print(json.dumps([r.status_code, r.get_json(), gc.get_freeze_count()]))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                         env=dict(os.environ, **env), timeout=120)
    assert res.returncode == 0, res.stderr
    status, body, frozen = json.loads(res.stdout.strip().splitlines()[-1])
    assert status == 200 and body == {"studies": ["pilot"]}
    assert frozen > 10000  # Flask, SQLAlchemy, the study: out of the collector's sight
