"""The method table: built-in rows, a study file's callable and variants,
Python entry points (group caristudy.methods), and `caristudy generate --list`."""
from __future__ import annotations

import json
import os
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import generators
from caristudy_common.errors import BadInput
from generators import registry
from caristudy_common.params import Param
from generators.faces import write_mesh
from tests.helpers import run_cli
from tests.plugin_fixtures import (PLUGIN_ROOT, SCALE2_MODULES, SCALE2_TARGET, forget_modules, write_entry_point,
                                   write_plugin_module)

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture()
def plugin_module(tmp_path, monkeypatch):
    """A module ``lab_method_<n>`` in tmp_path, importable for this test only."""
    name, path = write_plugin_module(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield name, path
    forget_modules(name)


@pytest.fixture()
def scale2_entry_point(tmp_path, monkeypatch):
    """examples/plugin_method as if pip-installed: its package on sys.path and a
    dist-info declaring the entry point ``scale2``."""
    write_entry_point(tmp_path / "site", "scale2", SCALE2_TARGET, "caristudy_scale2")
    monkeypatch.syspath_prepend(str(PLUGIN_ROOT))
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    yield tmp_path / "site"
    forget_modules(*SCALE2_MODULES)


def test_built_in_modules_declare_their_row():
    """Each built-in module declares PARAMS, SUMMARY and caricaturize (the table's row)."""
    import importlib

    for module in ("generators.edfm", "generators.sela", "generators.geo", "generators.deep.method"):
        m = importlib.import_module(module)
        assert isinstance(m.SUMMARY, str) and m.SUMMARY and "\n" not in m.SUMMARY
        assert callable(m.caricaturize) and all(isinstance(p, Param) for p in m.PARAMS)
    rows = registry.builtin_methods()
    assert tuple(rows) == generators.METHODS
    assert rows["geo1"].params == generators.method_params("geo1")
    assert dict(rows["geo1"].presets) == {"geo1": registry.geo_module.preset_values("geo1"),
                                          "geo2": registry.geo_module.preset_values("geo2")}
    assert {r.source for r in rows.values()} == {"builtin"}
    assert rows["edfm"].display_label == "EDFM" and rows["geo2"].display_label == "Geo.2"


def test_the_table_gives_the_modules_results(face_set, faces_of_study):
    x = faces_of_study[1][0]
    from generators import edfm, geo, sela

    np.testing.assert_array_equal(generators.caricaturize("edfm", x, face_set=face_set),
                                  edfm.caricaturize(x, face_set=face_set))
    np.testing.assert_array_equal(generators.caricaturize("sela", x, face_set=face_set, gamma=0.2),
                                  sela.caricaturize(x, face_set=face_set, gamma=0.2))
    np.testing.assert_array_equal(generators.caricaturize("geo1", x, face_set=face_set),
                                  geo.caricaturize(x, face_set=face_set, **geo.preset_values("geo1")))


def test_a_study_callable_is_a_row(plugin_module, face_set, faces_of_study):
    name, _ = plugin_module
    rows = generators.study_methods({"halfway": {"callable": f"{name}:caricaturize", "label": "Halfway"}})
    row = rows["halfway"]
    assert (row.source, row.display_label, row.summary) == ("plugin", "Halfway",
                                                            "halfway to the mean face (test plugin)")
    assert [p.name for p in generators.method_params(row)] == ["weight"]
    x = faces_of_study[1][0].copy()
    before = x.copy()
    y = generators.caricaturize(row, x, face_set=face_set, weight=1.0)
    np.testing.assert_array_equal(x, before)    # the plugin got a copy
    # weight 1: the mean face's shape at the input's centroid
    np.testing.assert_allclose(y - y.mean(axis=0), face_set.stats.mean - face_set.stats.mean.mean(axis=0),
                               atol=1e-12)
    with pytest.raises(BadInput, match="weight=2.0 is outside its range"):
        generators.caricaturize(row, x, face_set=face_set, weight=2.0)
    with pytest.raises(BadInput, match="unknown method 'halfway'"):
        generators.caricaturize("halfway", x, face_set=face_set)  # not an entry point: needs its row


def test_the_code_digest_follows_the_source(plugin_module):
    name, path = plugin_module
    row = generators.study_methods({"halfway": {"callable": f"{name}:caricaturize"}})["halfway"]
    first = row.code
    assert len(first) == 64 and first == row.code
    path.write_text(path.read_text() + "\n# edited\n")
    assert row.code != first


def test_variants_are_rows_of_their_own(plugin_module, face_set, faces_of_study):
    name, _ = plugin_module
    rows = generators.study_methods({
        "geo_soft": {"base": "geo1", "label": "Geo (soft)"},
        "half": {"callable": f"{name}:caricaturize"},
        "quarter": {"base": "half"},
        "eighth": {"base": "quarter"},
    })
    assert rows["geo_soft"].source == "variant" and rows["geo_soft"].base == "geo1"
    assert rows["geo_soft"].params == generators.method_params("geo1")
    assert generators.keeps_fixed_vertices(rows["geo_soft"], generators.resolve_params("geo1", {"proportion_full": 0,
                                                                                        "proportion_eyes": 0,
                                                                                        "proportion_nose": 0,
                                                                                        "proportion_mouth": 0}))
    assert rows["eighth"].base == "half" and rows["eighth"].describe()["callable"] == f"{name}:caricaturize"
    x = faces_of_study[1][0]
    np.testing.assert_array_equal(generators.caricaturize(rows["quarter"], x, face_set=face_set, weight=0.25),
                                  generators.caricaturize(rows["half"], x, face_set=face_set, weight=0.25))


@pytest.mark.parametrize("specs, message", [
    ({"Scale": {"callable": "m:f"}}, r"method id 'Scale' must match"),
    ({"sela": {"base": "geo"}}, "built-in method id"),
    ({"original": {"base": "geo"}}, "built-in method id"),
    ({"mine": {"callable": "no_such_package_xyz.mod:f"}}, r"\[method.mine\] callable: .*cannot import"),
    ({"mine": {"callable": "json:no_such_function"}}, r"\[method.mine\] callable: .*has no function"),
    ({"mine": {"callable": "not a path"}}, r"\[method.mine\] callable = 'not a path' must be"),
    ({"mine": {"base": "cubism"}}, r"\[method.mine\] base: unknown method 'cubism'"),
    ({"a": {"base": "b"}, "b": {"base": "a"}}, "cycle"),
    ({"mine": {}}, "needs one of callable, base, meshes or images"),
])
def test_bad_rows_name_the_table_and_key(specs, message):
    with pytest.raises(BadInput, match=message):
        generators.study_methods(specs, where="study.toml")


def test_a_callable_without_params_declares_its_keywords(tmp_path, monkeypatch, face_set, faces_of_study):
    (tmp_path / "lab_kw_method.py").write_text(textwrap.dedent('''
        def caricaturize(vertices, *, face_set, gain=1.0, steps=2, mode="a"):
            """Scaled about the centroid."""
            c = vertices.mean(axis=0)
            return c + gain * (vertices - c)
    '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        row = generators.study_methods({"kw": {"callable": "lab_kw_method:caricaturize"}})["kw"]
        assert [(p.name, p.kind, p.default) for p in row.params] == [("gain", float, 1.0), ("steps", int, 2),
                                                                      ("mode", str, "a")]
        assert row.summary == "Scaled about the centroid."
        assert generators.resolve_params(row, {"steps": "3"})["steps"] == 3
    finally:
        sys.modules.pop("lab_kw_method", None)


def test_an_entry_point_is_always_known(scale2_entry_point, face_set, faces_of_study):
    assert "scale2" in generators.available_methods()
    row = generators.lookup("scale2")
    assert (row.source, row.target) == ("entry_point", "caristudy_scale2.method:caricaturize")
    assert [p.name for p in row.params] == ["factor"] and "mean face" in row.summary
    x = faces_of_study[1][0]
    np.testing.assert_allclose(generators.caricaturize("scale2", x, face_set=face_set, factor=1.0), x, atol=1e-12)
    y = generators.caricaturize("scale2", x, face_set=face_set)          # factor 2 by default
    z = generators.caricaturize("scale2", x, face_set=face_set, factor=3.0)
    mean = face_set.stats.mean
    # the deviation from the (rigidly aligned) mean grows with the factor
    dev = [np.linalg.norm((m - m.mean(0)) - (mean - mean.mean(0))) for m in (x, y, z)]
    assert dev[0] < dev[1] < dev[2]
    # a study file may give it a label, and a variant
    rows = generators.study_methods({"scale2": {"label": "Scale x2"}, "scale3": {"base": "scale2"}})
    assert rows["scale2"].display_label == "Scale x2" and rows["scale3"].base == "scale2"
    assert rows["scale3"].code == row.code != ""


def test_bad_entry_points_say_why(tmp_path, monkeypatch):
    write_entry_point(tmp_path / "a", "edfm", "json:dumps", "lab_a")
    write_entry_point(tmp_path / "b", "Bad-Name", "json:dumps", "lab_b")
    write_entry_point(tmp_path / "c", "broken", "no_such_package_xyz:f", "lab_c")
    for sub in "abc":
        monkeypatch.syspath_prepend(str(tmp_path / sub))
    found = registry.entry_point_methods()
    assert "reserved" in found["edfm"].error and "must match" in found["Bad-Name"].error
    # a built-in id stays the built-in
    assert generators.lookup("edfm").source == "builtin"
    with pytest.raises(BadInput, match="must match"):
        generators.lookup("Bad-Name")
    with pytest.raises(BadInput, match="method broken: cannot import 'no_such_package_xyz'"):
        generators.method_params("broken")


def _cli_env(site: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(site), str(PLUGIN_ROOT), str(ROOT), env.get("PYTHONPATH", "")])
    return env


def test_generate_lists_and_runs_plugin_methods(tmp_path, face_set, faces_of_study, plugin_module):
    name, module_path = plugin_module
    site = tmp_path / "site"
    write_entry_point(site, "scale2", SCALE2_TARGET, "caristudy_scale2")
    env = _cli_env(site)
    env["PYTHONPATH"] += os.pathsep + str(module_path.parent)
    study = tmp_path / "study.toml"
    study.write_text(textwrap.dedent(f'''
        methods = ["edfm", "halfway", "geo_soft"]
        [method.halfway]
        callable = "{name}:caricaturize"
        label = "Halfway"
        [method.geo_soft]
        base = "geo"
    '''))
    listed = run_cli("generate", "--list", "--study", study, env=env)
    assert listed.returncode == 0, listed.stderr
    lines = {line.split("\t")[0]: line.split("\t") for line in listed.stdout.splitlines()}
    assert set(generators.METHODS) <= set(lines)
    assert lines["scale2"][1:3] == ["entry_point", "scale2"] and "mean face" in lines["scale2"][3]
    assert lines["halfway"][1:4] == ["plugin", "Halfway", "halfway to the mean face (test plugin)"]
    assert lines["geo_soft"][1] == "variant" and lines["geo_soft"][-1] == "base geo"
    without = run_cli("generate", "--list", env=env)   # entry points need no study file
    assert "scale2\tentry_point" in without.stdout and "halfway" not in without.stdout

    face = tmp_path / "id02.ply"
    write_mesh(face, faces_of_study[1][0], face_set.faces)
    out = tmp_path / "out.ply"
    ran = run_cli("generate", "--method", "scale2", "--set", "factor=1.5", "--input", face, "--output", out,
                  env=env)
    assert ran.returncode == 0, ran.stderr
    report = json.loads(ran.stdout)
    assert report["method"] == "scale2" and report["params"] == {"factor": 1.5}
    assert report["quality"]["distinctiveness_after"]["mahalanobis"] > \
        report["quality"]["distinctiveness_before"]["mahalanobis"]
    study_run = run_cli("generate", "--study", study, "--method", "halfway", "--list-params", env=env)
    assert study_run.returncode == 0 and study_run.stdout.startswith("weight\tdefault=0.5")
    unknown = run_cli("generate", "--method", "halfway", "--list-params", env=env)  # without --study
    assert unknown.returncode == 2 and "unknown method 'halfway'" in unknown.stderr
