"""Building stimulus sets: blinding, incremental rebuilds, failures, check, config errors."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from caristudy_common.errors import BadInput
from stimuli.build import build_set
from stimuli.config import load_config
from stimuli.manifest import CONTRACT_COLUMNS, check_set, read_manifest
from stimuli.methods import ALL_METHODS
from tests.helpers import run_cli

SIZE = 64
ROOT = Path(__file__).resolve().parents[2]


def write_config(path, build: str, top: str = "") -> Path:
    path.write_text(f"{top}\n[build]\n{build}\n", encoding="utf-8")
    return path


def config(tmp_path, methods, identities=2, extra=""):
    listed = ", ".join(f'"{m}"' for m in methods)
    return load_config(write_config(tmp_path / "study.toml",
                                    f"identities = {identities}\nsize = {SIZE}\nmethods = [{listed}]\n{extra}"))


def blinded(out: Path):
    names = [p.name for sub in ("images", "meshes") for p in (out / sub).iterdir()]
    rows = read_manifest(out)
    ids = [r["image_id"] for r in rows if r["image_id"]]
    for text in names + ids + [r["file"] for r in rows]:
        assert not any(m in text.lower() for m in ALL_METHODS), text
    return names, rows


def test_build_is_blinded_complete_and_incremental(tmp_path, generator_methods):
    methods, reason = generator_methods
    out = tmp_path / "set"
    cfg = config(tmp_path, methods)
    first = build_set(cfg, out, workers=1, progress=False)
    assert not first.failures, first.summary()
    with (out / "manifest.csv").open(newline="") as fh:
        assert tuple(next(csv.reader(fh))[:4]) == CONTRACT_COLUMNS
    names, rows = blinded(out)
    assert {(r["identity"], r["method"]) for r in rows} == {
        (i, m) for i in ("id01", "id02") for m in ["original", *methods]}
    assert len(list((out / "images").glob("*.png"))) == len(rows)
    assert all(r["status"] in ("ok", "flagged") and r["image_sha256"] and r["mesh_sha256"] for r in rows)
    assert json.loads(rows[0]["render_settings"])["size"] == SIZE
    for ident in ("id01", "id02"):  # one framing for an original and all its caricatures
        assert len({r["framing"] for r in rows if r["identity"] == ident}) == 1
    assert check_set(out)["ok"]
    # the study app reads the set as it is (the manifest contract)
    from study_app import load_stimulus_set

    stimulus_set = load_stimulus_set(out)
    assert stimulus_set.complete_identities(["original", *methods]) == ["id01", "id02"]
    sheet = (out / "contact_sheet.png")
    from PIL import Image
    with Image.open(sheet) as im:  # rows identities, columns methods
        assert im.size[0] == 256 * (1 + len(methods)) and im.size[1] > 2 * 256

    # a second run generates and renders nothing and leaves every file as it was
    before = {p: p.stat().st_mtime_ns for p in (out / "images").iterdir()}
    second = build_set(cfg, out, workers=1, progress=False)
    assert (second.generated, second.rendered) == (0, 0)
    assert {p: p.stat().st_mtime_ns for p in (out / "images").iterdir()} == before
    assert read_manifest(out) == rows

    # new render settings: every image again, no mesh regenerated, old files gone
    third = build_set(config(tmp_path, methods, extra="yaw = 25.0"), out, workers=1, progress=False)
    assert (third.generated, third.rendered) == (0, len(rows))
    assert len(list((out / "images").glob("*.png"))) == len(rows)
    assert check_set(out)["ok"]
    if not methods:
        pytest.skip(f"no caricature method to regenerate: {reason}")
    # other parameters for one method: only its meshes are generated again
    name, value = _changed_param(methods[0])
    if name is None:
        pytest.skip(f"{methods[0]} declares no numeric parameter to change")
    changed = config(tmp_path, methods, extra=f"yaw = 25.0\n[build.params.{methods[0]}]\n{name} = {value}")
    fourth = build_set(changed, out, workers=1, progress=False)
    assert fourth.generated == 2
    assert {c.method for c in fourth.cells if c.generated} == {methods[0]}


def _changed_param(method):
    from stimuli.methods import declared_params

    for name, default in (declared_params(method) or {}).items():
        if isinstance(default, float) and name != "seed":
            return name, repr(default * 0.9 if default else 0.1)
    return None, None


def test_parallel_build_matches_a_serial_one(tmp_path):
    cfg = config(tmp_path, [], identities=2)
    serial = build_set(cfg, tmp_path / "serial", workers=1, progress=False)
    parallel = build_set(cfg, tmp_path / "parallel", workers=2, progress=False)
    assert parallel.workers == 2
    a = {(c.identity, c.method): c.image_sha256 for c in serial.cells}
    b = {(c.identity, c.method): c.image_sha256 for c in parallel.cells}
    assert a == b and all(a.values()), "identical inputs give identical images in any process"
    # blinded ids are keyed per set: the same image has another name in another set
    assert {c.image_id for c in serial.cells}.isdisjoint({c.image_id for c in parallel.cells})


def test_unproduced_methods_are_reported_and_marked(tmp_path):
    """A method that cannot be produced (here deep pointed at a folder without
    a trained model; while the generators' API is missing, every method) is
    listed with its reason, kept in the manifest as failed, and --strict makes
    it an error."""
    out = tmp_path / "set"
    (tmp_path / "no_model").mkdir()
    cfg = config(tmp_path, ["deep"], identities=1,
                 extra=f'[build.params.deep]\nmodel_dir = "{tmp_path / "no_model"}"')
    report = build_set(cfg, out, workers=1, progress=False)
    assert [(c.identity, c.method) for c in report.failures] == [("id01", "deep")]
    rows = {r["method"]: r for r in read_manifest(out)}
    assert set(rows) == {"original", "deep"}
    assert rows["deep"]["status"] == "failed" and rows["deep"]["error"] and not rows["deep"]["file"]
    assert rows["original"]["status"] == "ok" and (out / rows["original"]["file"]).is_file()
    assert any(line.startswith("NOT PRODUCED: deep for 1 identity (id01): ") for line in report.summary())
    result = check_set(out)
    assert not result["ok"] and any("deep was not produced" in p for p in result["problems"])
    strict = _cli("stimuli", "build", "--config", str(tmp_path / "study.toml"), "--out", str(out),
                  "--strict", "--quiet")
    assert strict.returncode in (1, 2) and "--strict" in strict.stderr
    assert "NOT PRODUCED: deep" in strict.stdout


def test_check_finds_tampered_and_missing_files(tmp_path):
    out = tmp_path / "set"
    build_set(config(tmp_path, [], identities=2), out, workers=1, progress=False)
    assert check_set(out, methods=[])["ok"]
    rows = read_manifest(out)
    image = out / rows[0]["file"]
    image.write_bytes(image.read_bytes() + b"x")
    (out / rows[1]["mesh_file"]).unlink()
    result = check_set(out)
    assert not result["ok"]
    assert any("does not match" in p for p in result["problems"])
    assert any("does not exist" in p for p in result["problems"])
    proc = _cli("stimuli", "check", str(out))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and proc.stderr.startswith("error:")
    # a rebuild repairs the set
    build_set(config(tmp_path, [], identities=2), out, workers=1, progress=False)
    assert check_set(out)["ok"]
    # a required method missing from every identity is a problem
    assert not check_set(out, methods=["edfm"])["ok"]


def test_user_face_folder(tmp_path, faces):
    from generators.faces import write_mesh

    _, vertices, triangles = faces
    folder = tmp_path / "faces"
    for name, v in zip(("zoe", "adam"), vertices[:2]):
        write_mesh(folder / f"{name}.ply", v, triangles)
    cfg = load_config(write_config(tmp_path / "s.toml", f'faces = "faces"\nsize = {SIZE}\nmethods = []'))
    report = build_set(cfg, tmp_path / "set", workers=1, progress=False)
    rows = read_manifest(tmp_path / "set")
    assert [r["identity"] for r in rows] == ["id01", "id02"]  # sorted file names: adam, zoe
    assert rows[0]["source"].endswith("adam.ply") and rows[1]["source"].endswith("zoe.ply")
    assert not report.failures
    # meshes in the built-in topology are caricatured against the built-in population
    assert report.face_set == "built-in"
    assert json.loads((tmp_path / "set" / "build.json").read_text())["face_set"] == "built-in"
    # vertex colours of a user mesh are its albedo: a blue face renders blue
    from PIL import Image

    write_mesh(folder / "zoe.ply", vertices[0], triangles,
               vertex_colors=np.tile([[40, 60, 220]], (len(vertices[0]), 1)))
    again = build_set(cfg, tmp_path / "set", workers=1, progress=False)
    assert [c.identity for c in again.cells if c.rendered] == ["id02"]  # only zoe's input changed
    rows = {r["identity"]: r for r in read_manifest(tmp_path / "set")}
    with Image.open(tmp_path / "set" / rows["id02"]["file"]) as im:
        img = np.asarray(im.convert("RGB")).astype(int)
    face = np.abs(img - img[0, 0]).sum(axis=2) > 6
    mean = img[face].mean(axis=0)
    assert mean[2] > mean[0] + 40, mean


@pytest.mark.parametrize("build, message", [
    ('methods = ["edfm", "caricaturator"]', "unknown method 'caricaturator'"),
    ("identities = 0", "identities must be between 1"),
    ("colour = 3", "unknown key"),
    ("size = 3", "image size"),
    ('methods = "edfm"', "methods must be a list"),
    ('faces = "no/such/folder"', "no such folder"),
    ('methods = ["edfm"]\n[build.params.sela]\ngamma = 0.3', "names a method that is not built"),
    ("[build.cartoon]\nstrength = 2", "unknown key"),
])
def test_bad_config_raises_badinput(tmp_path, build, message):
    with pytest.raises(BadInput, match=message):
        load_config(write_config(tmp_path / "study.toml", build))


def test_other_study_keys_are_not_checked_and_study_methods_are_the_default(tmp_path):
    path = write_config(tmp_path / "study.toml", "identities = 3",
                        top='title = "x"\nwhatever = 1\nmethods = ["sela", "edfm"]')
    cfg = load_config(path)
    assert cfg.methods == ("sela", "edfm") and cfg.identities == 3
    assert load_config(None).methods == ("edfm", "sela", "geo1", "geo2", "deep")
    assert load_config(None).render.size == 768


@pytest.mark.parametrize("build, message", [
    ("seed = 1.5", r"\[build\]: 'seed' must be int, got 1.5"),
    ('yaw = "left"', r"\[build\]: 'yaw' must be float, got 'left'"),
    ("eyes = 1", r"\[build\]: 'eyes' must be bool, got 1"),
    ('background = "grey"', r"\[build\]: 'background' must be list"),
    ("register = true", r"register = true needs faces"),
])
def test_build_rows_are_read_strictly(tmp_path, build, message):
    """The [build] rows (stimuli.config.BUILD_PARAMS) keep TOML's types: no conversion."""
    with pytest.raises(BadInput, match=message):
        load_config(write_config(tmp_path / "study.toml", build))


def test_build_rows_are_the_allowed_keys():
    from stimuli.config import BUILD_KEYS, BUILD_PARAMS, config_from_dict

    assert {p.name for p in BUILD_PARAMS} < BUILD_KEYS
    cfg = config_from_dict({"yaw": 25, "seed": 3, "albedo": "flat"})  # an int where a float is asked
    assert (cfg.render.yaw, cfg.seed, cfg.render.albedo) == (25.0, 3, "flat")
    assert isinstance(cfg.render.yaw, float)


@pytest.mark.parametrize("top", ['methods = ["edfm"]', 'methods = ["edfm", "original"]', "methods = []"])
def test_a_study_of_fewer_than_two_methods_is_refused(tmp_path, top):
    """A study file's methods must be 2-8 (caristudy_common.contract), as serve asks;
    [build].methods may still build fewer (originals only, one method)."""
    with pytest.raises(BadInput, match=r"methods lists [01] method\(s\); a study has 2 to 8"):
        load_config(write_config(tmp_path / "study.toml", "identities = 1", top=top))
    one = load_config(write_config(tmp_path / "build.toml", 'methods = ["edfm"]'))
    assert one.methods == ("edfm",)


def test_cli_refuses_a_study_of_one_method(tmp_path):
    study = write_config(tmp_path / "study.toml", "identities = 1\nsize = 64", top='methods = ["edfm"]')
    proc = _cli("stimuli", "build", "--config", str(study), "--out", str(tmp_path / "x"), "--quiet")
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("error: ") and "a study has 2 to 8" in proc.stderr, proc.stderr
    assert not (tmp_path / "x").exists()


def _cli(*args):
    return run_cli(*args, cwd=ROOT, timeout=120)


def test_cli_bad_input_exits_2_with_one_line(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    cases = [
        ["stimuli", "build", "--out", str(blocker / "set"), "--identities", "1", "--quiet"],
        ["stimuli", "build", "--out", str(tmp_path / "x"), "--methods", "edfm,nope"],
        ["stimuli", "build", "--out", str(tmp_path / "x"), "--identities", "0"],
        ["stimuli", "check", str(tmp_path / "missing")],
    ]
    for args in cases:
        proc = _cli(*args)
        assert proc.returncode == 2, (args, proc.stderr)
        assert proc.stderr.startswith("error: ") and proc.stderr.count("\n") == 1, proc.stderr
    assert "not writable" in _cli(*cases[0]).stderr
