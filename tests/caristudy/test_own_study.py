"""A lab's own study, end to end through the real commands (issue #29, docs/own_study.md).

What a lab runs: it installs its method package (examples/plugin_method, a real
`pip install` of it into a folder on PYTHONPATH), makes a folder of meshes with
another tool, builds examples/own_study.toml (the paper's five methods, the
plugin's `scale2`, the external meshes; two statements of its own on 7 points),
serves it with `caristudy serve` on a SQLite file, sends simulated participants
through the live server, exports, and analyses both the export and the database.
A pilot study (2 participants x 3 methods) on the same stimulus set is served
beside it and analysed too.  The paper's own study is covered by
tests/caristudy/test_paper_study.py.

Measured on the shared 2-core machine (load ~12): 157 s wall (116 s CPU) in all, of which the
stimulus build is about 60-90 s wall (~35 s CPU).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import trimesh

from tests.study_app.live import LiveServer

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "own_study.toml"
PLUGIN = ROOT / "examples" / "plugin_method"
CLI = [sys.executable, "-m", "caristudy.cli"]
METHODS = ["edfm", "sela", "geo1", "geo2", "deep", "scale2", "sculpted"]
PILOT_METHODS = ["edfm", "scale2", "sculpted"]
IDENTITIES = 3
PARTICIPANTS = 8

pytestmark = [pytest.mark.slow,
              pytest.mark.timeout(1800)]  # the module fixture builds on a cold cache: minutes when shared

# The lab's preference model for the simulated participants: on the study's own
# 7 points, they prefer scale2 and find it recognizable.
MODEL = """\
points = 7
participant_sd = 0.3
likert_sd = 0.9
[worth]
scale2 = 3.0
sculpted = 1.5
[likert_mean.recognizable]
scale2 = 6.0
sculpted = 5.0
[likert_mean.funny]
scale2 = 5.5
"""

# A pilot on the same stimulus set: 3 of the methods, one statement.
PILOT = """\
slug = "pilot"
title = "Pilot"
stimuli = "own_stimuli"
methods = ["edfm", "scale2", "sculpted"]
flagged = "serve"
demographics = false
practice = false
[scale]
points = 7
labels = ["Strongly disagree", "Strongly agree"]
[[statements]]
id = "recognizable"
text = "I would recognize the person from these caricatures"
"""


def run(args, cwd, env, timeout=600):
    r = subprocess.run(CLI + list(args), cwd=cwd, env=env, capture_output=True, text=True,
                       timeout=timeout)
    assert r.returncode == 0, f"caristudy {' '.join(map(str, args))} failed ({r.returncode}):\n" \
                              f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r.stdout


def sculpt(faces: Path, out: Path):
    """The "external tool": reads each face and writes a reshaped copy with the same
    vertices and triangles in their order (what a Blender or MATLAB script would)."""
    out.mkdir()
    for f in sorted(faces.glob("id*.ply")):
        mesh = trimesh.load(f, process=False)
        v = np.asarray(mesh.vertices)
        c = v.mean(axis=0)
        trimesh.Trimesh(c + (v - c) * [1.15, 0.95, 1.1], mesh.faces, process=False).export(
            out / f.name)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    work = tmp_path_factory.mktemp("own_study")
    # the lab's package, really installed by pip into a folder of its own (the test
    # venv stays as it is); its entry point makes scale2 known to every command
    shutil.copytree(PLUGIN, work / "plugin_src", ignore=shutil.ignore_patterns("build", "*.egg-info"))
    site = work / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                        "--no-build-isolation", "--no-index", "--target", str(site),
                        str(work / "plugin_src")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    env = dict(os.environ, PYTHONPATH=f"{site}")
    shutil.copy(EXAMPLE, work / "own_study.toml")
    (work / "pilot.toml").write_text(PILOT)
    (work / "model.toml").write_text(MODEL)
    out = {"work": work, "env": env}
    out["list"] = run(["generate", "--list"], work, env)
    run(["faces", "sample", "--n", str(IDENTITIES), "--seed", "0", "--out", "faces",
         "--size", "64"], work, env)
    sculpt(work / "faces", work / "external_meshes")
    out["build"] = run(["stimuli", "build", "--config", "own_study.toml", "--out", "own_stimuli",
                        "--size", "64", "--identities", str(IDENTITIES), "--quiet"], work, env)
    server = LiveServer(work / "own_study.toml", work / "own.db", workers=1, env=env,
                        args=("--study", str(work / "pilot.toml")))
    server.start(timeout=60)
    try:
        out["simulate"] = json.loads(run(
            ["simulate", "--url", f"{server.url}/s/own/", "--participants", str(PARTICIPANTS),
             "--seed", "1", "--model", "model.toml", "--stimuli", "own_stimuli",
             "--concurrency", "4"], work, env))
        out["pilot_simulate"] = json.loads(run(
            ["simulate", "--url", f"{server.url}/s/pilot/", "--participants", "2", "--seed", "2",
             "--prefer", "scale2", "--stimuli", "own_stimuli"], work, env))
    finally:
        server.stop()
    run(["export", "--db", "own.db", "--study", "own", "--out", "export"], work, env)
    run(["export", "--db", "own.db", "--study", "pilot", "--out", "pilot_export"], work, env)
    out["analyze"] = run(["analyze", "--data", "export", "--out", "results"], work, env)
    out["analyze_db"] = run(["analyze", "--db", "own.db", "--study", "own", "--out",
                             "results_db", "--no-figures"], work, env)
    out["analyze_pilot"] = run(["analyze", "--data", "pilot_export", "--out", "pilot_results",
                                "--no-figures"], work, env)
    return out


def test_the_installed_plugin_is_listed(study):
    rows = [line.split("\t") for line in study["list"].splitlines()]
    scale2 = [r for r in rows if r[0] == "scale2"]
    assert scale2 and scale2[0][1] == "entry_point", study["list"]
    assert scale2[0][-1] == "caristudy_scale2.method:caricaturize"


def test_the_set_has_every_method_textured_with_one_framing(study):
    s = study["work"] / "own_stimuli"
    entries = json.loads((s / "methods.json").read_text())["methods"]
    assert [e["id"] for e in entries] == METHODS
    by_id = {e["id"]: e for e in entries}
    assert by_id["scale2"]["source"] == "entry_point" and by_id["scale2"]["label"] == "Scale x2"
    assert by_id["scale2"]["params"] == {"factor": 1.8}
    assert by_id["sculpted"]["source"] == "meshes" and by_id["sculpted"]["label"] == "Sculpted"
    m = pd.read_csv(s / "manifest.csv", keep_default_na=False)
    assert len(m) == IDENTITIES * (len(METHODS) + 1)
    assert set(m["status"]) <= {"ok", "flagged"}, m[m["status"] == "failed"]["error"].tolist()
    for identity, rows in m.groupby("identity"):
        # one framing and one set of render settings (texture included) per identity
        assert rows["framing"].nunique() == 1, identity
        assert rows["render_settings"].nunique() == 1, identity
    sculpted = m[m["method"] == "sculpted"]
    assert all(src.startswith("external mesh ") for src in sculpted["source"])
    assert all(json.loads(r)["albedo"] == "textured" for r in m["render_settings"])


def test_simulated_participants_complete_both_studies(study):
    sim, pilot = study["simulate"], study["pilot_simulate"]
    assert sim["completed"] == PARTICIPANTS and not sim["errors"], sim["errors"]
    # 3 ranking pages and 7 Likert pages each
    assert sim["answers_acknowledged"] == PARTICIPANTS * (IDENTITIES + len(METHODS))
    assert pilot["completed"] == 2 and not pilot["errors"], pilot["errors"]


def test_the_export_is_a_valid_data_package_with_the_design(study):
    import frictionless

    export = study["work"] / "export"
    report = frictionless.validate(str(export / "datapackage.json"))
    assert report.valid, report.flatten(["rowNumber", "fieldName", "type", "note"])
    design = json.loads((export / "datapackage.json").read_text())["design"]
    assert [m["id"] for m in design["methods"]] == METHODS
    assert [s["id"] for s in design["statements"]] == ["recognizable", "funny"]
    assert design["scale"]["points"] == 7 and len(design["scale"]["labels"]) == 7
    likert = pd.read_csv(export / "likert.csv")
    assert set(likert["statement"]) == {"recognizable", "funny"}
    assert likert["score"].between(1, 7).all()
    # the simulator answers on the study's 7 points: scale2's recognizable mean is 6
    # (sd 0.9); measured max 7, 17 of 112 scores above 5 (seed 1)
    assert likert["score"].max() > 5
    # ... on the model's own 7 points, not stretched again from 5: scale2's
    # recognizable mean measured 5.75 (model 6, 8 answers, SE ~0.3); the methods the
    # model leaves at the midpoint 4 measured 3.90 (80 answers, SE ~0.1)
    cell = likert[(likert["method"] == "scale2") & (likert["statement"] == "recognizable")]
    assert 5.0 <= cell["score"].mean() <= 6.7
    others = likert[~likert["method"].isin(["scale2", "sculpted"])]
    assert 3.5 <= others["score"].mean() <= 4.5


def test_the_analysis_reads_the_design(study):
    results = study["work"] / "results"
    stats = json.loads((results / "stats.json").read_text())
    assert stats["methods"] == METHODS
    assert stats["design"]["labels"]["scale2"] == "Scale x2"
    assert stats["design"]["points"] == 7
    assert list(stats["likert"]) == ["recognizable", "funny"]
    assert stats["n_participants"] == PARTICIPANTS
    assert "skipped" in stats["replication"] and "not the paper's" in stats["replication"]["skipped"]
    assert "no replication table" in study["analyze"]
    assert not list((results / "tables").glob("replication*"))
    report = (results / "report.html").read_text()
    assert "Scale x2" in report and "Sculpted" in report and "No replication table" in report
    assert list((results / "figures").glob("*.png"))


def test_the_database_gives_the_same_analysis(study):
    work = study["work"]
    a = json.loads((work / "results" / "stats.json").read_text())
    b = json.loads((work / "results_db" / "stats.json").read_text())
    a["design"].pop("where"), b["design"].pop("where")
    assert a == b
    for table in (work / "results" / "tables").glob("*.csv"):
        assert table.read_bytes() == (work / "results_db" / "tables" / table.name).read_bytes()


def test_a_pilot_of_2_participants_and_3_methods_gives_reasons(study):
    stats = json.loads((study["work"] / "pilot_results" / "stats.json").read_text())
    assert stats["methods"] == PILOT_METHODS and stats["n_participants"] == 2
    assert any("undefined" in note for note in stats["notes"]), stats["notes"]
    assert "Traceback" not in study["analyze_pilot"]


def test_the_callable_route_gives_the_entry_points_caricature(study, tmp_path):
    """`[method.<id>] callable =` with the package only on the path (not installed)
    makes the same mesh as the installed entry point."""
    work, env = study["work"], study["env"]
    (tmp_path / "lab.toml").write_text(
        '[method.mine]\ncallable = "caristudy_scale2.method:caricaturize"\nlabel = "Mine"\n')
    bare = dict(env, PYTHONPATH=f"{work / 'plugin_src'}")
    listed = run(["generate", "--list", "--study", str(tmp_path / "lab.toml")], tmp_path, bare)
    mine = [line.split("\t") for line in listed.splitlines() if line.startswith("mine\t")]
    assert mine and mine[0][1] == "plugin", listed
    face = work / "faces" / "id01.ply"
    run(["generate", "--study", str(tmp_path / "lab.toml"), "--method", "mine", "--set",
         "factor=1.8", "--input", str(face), "--output", str(tmp_path / "mine.ply")], tmp_path, bare)
    run(["generate", "--method", "scale2", "--set", "factor=1.8", "--input", str(face),
         "--output", str(tmp_path / "scale2.ply")], tmp_path, env)
    assert (tmp_path / "mine.ply").read_bytes() == (tmp_path / "scale2.ply").read_bytes()
