"""A study's own methods in a stimulus build: a plugin callable, an entry point,
variants, a folder of external meshes and one of pre-rendered images, 8 methods
in one set, methods.json, and the study file's checks."""
from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from caristudy_common.errors import BadInput
from stimuli.build import build_set
from stimuli.config import load_config
from stimuli.manifest import check_set, read_manifest, read_methods
from tests.plugin_fixtures import (PLUGIN_ROOT, SCALE2_MODULES, SCALE2_TARGET, forget_modules, write_entry_point,
                                   write_plugin_module)

SIZE = 96
BACKGROUND = (240, 240, 240)   # the default background 0.94, as sRGB levels


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A lab's folder: a plugin module, examples/plugin_method as if installed
    (entry point scale2), external meshes and images for id01 and id02."""
    import generators
    from generators.faces import default_face_set, load_face_model, study_faces, write_mesh

    root = tmp_path_factory.mktemp("lab")
    module, _ = write_plugin_module(root / "code", "lab_halfway")
    write_entry_point(root / "site", "scale2", SCALE2_TARGET, "caristudy_scale2")
    # external meshes: id01 is the original face itself, id02 its edfm caricature
    names, vertices, _ = study_faces(n=2)
    triangles = load_face_model().faces
    (root / "blender").mkdir()
    write_mesh(root / "blender" / "id01.ply", np.asarray(vertices[0]), triangles)
    edfm02 = generators.caricaturize("edfm", np.asarray(vertices[1]), face_set=default_face_set())
    write_mesh(root / "blender" / "id02.ply", edfm02, triangles)
    (root / "blender" / "notes.txt").write_text("not a mesh")
    # pre-rendered images: a 300x200 JPEG beside a 96-px PNG on the set's background
    (root / "renders").mkdir()
    rng = np.random.default_rng(0)
    wide = np.full((200, 300, 3), 90, np.uint8)
    wide[50:150, 100:200] = rng.integers(0, 255, (100, 100, 3), dtype=np.uint8)
    Image.fromarray(wide).save(root / "renders" / "id01.jpg", quality=90)
    square = np.full((SIZE, SIZE, 3), BACKGROUND, np.uint8)
    square[30:66, 30:66] = rng.integers(0, 255, (36, 36, 3), dtype=np.uint8)
    Image.fromarray(square).save(root / "renders" / "id02.png")
    study = root / "study.toml"
    study.write_text(textwrap.dedent(f'''
        methods = ["edfm", "scale2", "halfway", "edfm_soft", "edfm_hard", "blender", "photos", "quarter"]

        [method.halfway]
        callable = "{module}:caricaturize"
        label = "Halfway"

        [method.quarter]
        base = "halfway"

        [method.edfm_soft]
        base = "edfm"
        label = "EDFM (soft)"

        [method.edfm_hard]
        base = "edfm"

        [method.blender]
        meshes = "blender"
        label = "Blender"

        [method.photos]
        images = "renders"

        [method.scale2]
        label = "Scale x2"

        [build]
        identities = 2
        size = {SIZE}

        [build.params.edfm_soft]
        factor = 1.2

        [build.params.edfm_hard]
        factor = 2.0

        [build.params.quarter]
        weight = 0.25

        [build.params.scale2]
        factor = 1.5
    '''))
    with pytest.MonkeyPatch.context() as mp:
        for folder in (root / "code", PLUGIN_ROOT, root / "site"):
            mp.syspath_prepend(str(folder))
        yield {"root": root, "study": study, "module": module}
    forget_modules(module, *SCALE2_MODULES)


@pytest.fixture(scope="module")
def built(lab):
    out = lab["root"] / "set"
    report = build_set(load_config(lab["study"]), out, workers=1, progress=False)
    rows = read_manifest(out)
    return {"out": out, "report": report, "rows": rows,
            "cell": {(r["identity"], r["method"]): r for r in rows}}


METHODS = ["edfm", "scale2", "halfway", "edfm_soft", "edfm_hard", "blender", "photos", "quarter"]


def test_eight_methods_of_every_kind_in_one_set(built):
    report, rows = built["report"], built["rows"]
    assert not report.failures, report.summary()
    assert {(r["identity"], r["method"]) for r in rows} == {
        (i, m) for i in ("id01", "id02") for m in ["original", *METHODS]}
    assert all(r["status"] in ("ok", "flagged") and r["image_sha256"] for r in rows)
    result = check_set(built["out"])
    assert result["ok"], result["problems"]
    assert result["methods"] == ["original", *METHODS]
    # blinded: no method id in any name
    for r in rows:
        for text in (r["image_id"], r["file"], r["mesh_file"]):
            assert not any(m in text for m in ["original", *METHODS]), text
    with Image.open(built["out"] / "contact_sheet.png") as im:
        assert im.size[0] == 256 * 9


def test_methods_json_says_what_each_method_is(built, lab):
    data = json.loads((built["out"] / "methods.json").read_text())
    assert data["format"] == 1
    entries = {e["id"]: e for e in data["methods"]}
    assert [e["id"] for e in data["methods"]] == METHODS == [e["id"] for e in read_methods(built["out"])]
    assert {k: entries[k]["source"] for k in entries} == {
        "edfm": "builtin", "scale2": "entry_point", "halfway": "plugin", "edfm_soft": "variant",
        "edfm_hard": "variant", "blender": "meshes", "photos": "images", "quarter": "variant"}
    assert {k: entries[k]["label"] for k in entries} == {
        "edfm": "EDFM", "scale2": "Scale x2", "halfway": "Halfway", "edfm_soft": "EDFM (soft)",
        "edfm_hard": "edfm_hard", "blender": "Blender", "photos": "photos", "quarter": "quarter"}
    assert entries["edfm"]["params"] == {"factor": 1.5} and entries["edfm"]["base"] == "edfm"
    assert entries["edfm_soft"]["params"] == {"factor": 1.2} and entries["edfm_soft"]["base"] == "edfm"
    assert entries["edfm_hard"]["params"] == {"factor": 2.0}
    assert entries["scale2"]["callable"] == "caristudy_scale2.method:caricaturize"
    assert entries["scale2"]["params"] == {"factor": 1.5}
    assert entries["halfway"]["callable"] == f"{lab['module']}:caricaturize"
    assert entries["quarter"] == {**entries["quarter"], "base": "halfway", "params": {"weight": 0.25}}
    assert entries["blender"]["path"] == str((lab["root"] / "blender").resolve())
    assert entries["photos"]["path"] == str((lab["root"] / "renders").resolve())
    assert len(entries["halfway"]["code_sha256"]) == 64


def test_a_variant_is_its_base_with_other_parameters(built):
    cell = built["cell"]
    meshes = {m: read_mesh_vertices(built["out"], cell[("id01", m)]) for m in
              ("original", "edfm", "edfm_soft", "edfm_hard")}
    moved = {m: np.abs(meshes[m] - meshes["original"]).max() for m in ("edfm_soft", "edfm", "edfm_hard")}
    assert 0 < moved["edfm_soft"] < moved["edfm"] < moved["edfm_hard"]
    assert len({cell[("id01", m)]["image_sha256"] for m in ("edfm", "edfm_soft", "edfm_hard")}) == 3


def read_mesh_vertices(out, row):
    from generators.faces import read_mesh

    return read_mesh(out / row["mesh_file"])[0]


def test_plugin_methods_are_generated_and_rendered_like_the_built_ins(built):
    cell = built["cell"]
    original = read_mesh_vertices(built["out"], cell[("id01", "original")])
    half = read_mesh_vertices(built["out"], cell[("id01", "halfway")])
    quarter = read_mesh_vertices(built["out"], cell[("id01", "quarter")])
    np.testing.assert_allclose(quarter - original, 0.5 * (half - original), atol=1e-12)
    for m in ("scale2", "halfway", "quarter"):
        row = cell[("id01", m)]
        assert json.loads(row["quality"])["n_triangles"] > 0        # quality-flagged
        assert row["framing"] == cell[("id01", "original")]["framing"]
        assert row["source"] == cell[("id01", "original")]["source"]
    assert json.loads(cell[("id02", "scale2")]["params"]) == {"factor": 1.5}


def test_external_meshes_share_the_texture_framing_and_look(built, lab):
    cell = built["cell"]
    for ident in ("id01", "id02"):
        row = cell[(ident, "blender")]
        assert row["source"] == f"external mesh {lab['root'] / 'blender' / (ident + '.ply')}"
        assert row["framing"] == cell[(ident, "original")]["framing"] == cell[(ident, "edfm")]["framing"]
        assert json.loads(row["quality"])["ok"] in (True, False)
    # id01's external mesh is the original face, id02's its EDFM caricature: the same
    # picture, pixel for pixel (texture, framing, camera, lighting, cartoonization)
    assert cell[("id01", "blender")]["image_sha256"] == cell[("id01", "original")]["image_sha256"]
    assert cell[("id02", "blender")]["image_sha256"] == cell[("id02", "edfm")]["image_sha256"]
    # (the originals are textured: albedo = "textured" is the default, tests/stimuli/test_textures.py)


def test_pre_rendered_images_are_converted_and_warned_about(built, lab):
    cell, warnings = built["cell"], built["report"].warnings
    jpeg = [w for w in warnings if "id01.jpg" in w]
    assert len(jpeg) == 1
    assert "300x200 is not square: padded with the set's background" in jpeg[0]
    assert "downscaled from 300x300 to the set's 96x96" in jpeg[0] and "JPEG" in jpeg[0]
    assert "its background" in jpeg[0]           # grey 90 is not the set's 240
    assert not any("id02.png" in w for w in warnings)
    assert any("photos: pre-rendered images" in w and "not the build's" in w for w in warnings)
    assert any(line.startswith("WARNING: photos: id01.jpg") for line in built["report"].summary())
    row1, row2 = cell[("id01", "photos")], cell[("id02", "photos")]
    assert row1["source"] == f"pre-rendered image {lab['root'] / 'renders' / 'id01.jpg'}"
    with Image.open(built["out"] / row1["file"]) as im:
        assert (im.format, im.size, im.mode) == ("PNG", (SIZE, SIZE), "RGB")
        converted = np.asarray(im)
    # 300x200 padded to 300x300: 50 rows of background above and below, scaled to 96 px
    assert np.abs(converted[:14].astype(int) - BACKGROUND).max() <= 1
    assert np.abs(converted[-14:].astype(int) - BACKGROUND).max() <= 1
    assert np.abs(converted[30:34, 4:8].astype(int) - 90).max() <= 3
    with Image.open(built["out"] / row2["file"]) as im, Image.open(lab["root"] / "renders" / "id02.png") as src:
        np.testing.assert_array_equal(np.asarray(im), np.asarray(src))   # same size: unchanged pixels
    assert row1["framing"] == "" and row1["mesh_file"] == ""


def test_a_rebuild_reuses_everything_and_follows_a_plugin_edit(built, lab):
    out, config = built["out"], load_config(lab["study"])
    again = build_set(config, out, workers=1, progress=False)
    assert (again.generated, again.rendered) == (0, 0)
    assert read_manifest(out) == built["rows"]
    # the plugin's source changes: its meshes (and its variant's) are made again, in workers
    path = lab["root"] / "code" / f"{lab['module']}.py"
    path.write_text(path.read_text() + "\n# a comment: the code changed\n")
    edited = build_set(load_config(lab["study"]), out, workers=2, progress=False)
    assert not edited.failures, edited.summary()
    remade = sorted((c.identity, c.method) for c in edited.cells if c.generated)
    assert remade == [(i, m) for i in ("id01", "id02") for m in ("halfway", "quarter")]
    rows = {(r["identity"], r["method"]): r for r in read_manifest(out)}
    for key, before in built["cell"].items():
        same_key = rows[key]["generation_key"] == before["generation_key"]
        assert same_key == (key[1] not in ("halfway", "quarter")), key
        assert rows[key]["mesh_sha256"] == before["mesh_sha256"]   # the same code gives the same shapes


# -- what the study file may say ---------------------------------------------------

def study(tmp_path, text: str) -> Path:
    (tmp_path / "meshes").mkdir(exist_ok=True)
    (tmp_path / "pics").mkdir(exist_ok=True)
    path = tmp_path / "study.toml"
    path.write_text(textwrap.dedent(text))
    return path


@pytest.mark.parametrize("text, message", [
    ('methods = ["edfm", "x"]\n[method.x]\nmeshes = "meshes"\ncolour = 1',
     r"\[method.x\]: unknown key\(s\) 'colour'"),
    ('methods = ["edfm", "x"]\n[method.x]\nmeshes = "meshes"\nbase = "edfm"',
     r"\[method.x\]: give exactly one of callable, base, meshes or images, not base and meshes"),
    ('methods = ["edfm", "X1"]\n[method.X1]\nbase = "edfm"', r"\[method.X1\]: method id 'X1' must match"),
    ('methods = ["edfm"]\n[method.geo1]\nbase = "edfm"', r"\[method.geo1\]: 'geo1' is a built-in method id"),
    ('methods = ["edfm"]\n[method.original]\nimages = "pics"', r"\[method.original\]: 'original' is a built-in"),
    ('methods = ["edfm", "x"]\n[method.x]\ncallable = "no_such_pkg_zz.m:f"',
     r"\[method.x\] callable: .*cannot import 'no_such_pkg_zz.m'"),
    ('methods = ["edfm", "x"]\n[method.x]\nbase = "y"\n[method.y]\nimages = "pics"',
     r"\[method.x\]: base = 'y' is a method of external images"),
    ('methods = ["edfm", "x"]\n[method.x]\nmeshes = "nowhere"', r"\[method.x\]: meshes = 'nowhere': no such folder"),
    ('methods = ["edfm", "x"]\n[method.x]\nimages = "pics"\nregister = true',
     r"\[method.x\]: register applies to meshes"),
    ('methods = ["edfm", "x"]\n[method.x]\nimages = "pics"\nlabel = ""', r"\[method.x\]: label must not be empty"),
    ('methods = ["edfm", "x"]\n[method.x]\nimages = "pics"\n[build.params.x]\nfactor = 2',
     r"\[build.params.x\]: method 'x' takes its images from a folder"),
    ('methods = ["edfm", "x"]\n[method.x]\nlabel = "X"', r"\[method.x\]: needs one of callable, base"),
    ('methods = ["edfm", "nothing_here"]', r"methods: unknown method 'nothing_here'"),
    ('methods = ["edfm", "sela", "geo1", "geo2", "deep", "a", "b", "c", "d"]\n'
     '[method.a]\nbase = "edfm"\n[method.b]\nbase = "edfm"\n[method.c]\nbase = "edfm"\n[method.d]\nbase = "edfm"',
     "methods lists 9 methods; a set has at most 8"),
])
def test_bad_method_tables_name_the_key(tmp_path, text, message):
    with pytest.raises(BadInput, match=message):
        load_config(study(tmp_path, text))


def test_a_missing_identity_file_is_an_error_naming_it(tmp_path):
    path = study(tmp_path, 'methods = ["edfm", "x"]\n[method.x]\nimages = "pics"\n[build]\nidentities = 2\nsize = 64')
    Image.new("RGB", (64, 64), BACKGROUND).save(tmp_path / "pics" / "id01.png")
    with pytest.raises(BadInput, match=r"no image for identity id02: expected .*pics/id02\.png"):
        build_set(load_config(path), tmp_path / "set", workers=1, progress=False)
    assert not (tmp_path / "set" / "manifest.csv").exists()


def test_meshes_of_another_topology_need_register(tmp_path):
    import trimesh

    from generators.faces import write_mesh

    path = study(tmp_path, 'methods = ["edfm", "x"]\n[method.x]\nmeshes = "meshes"\n[build]\nidentities = 1\nsize = 64')
    sphere = trimesh.creation.icosphere(2)
    write_mesh(tmp_path / "meshes" / "id01.obj", sphere.vertices, sphere.faces)
    with pytest.raises(BadInput, match=r"id01\.obj: 162 vertices and 320 triangles, not the face set's topology"
                                       r".*set register = true in \[method.x\]"):
        build_set(load_config(path), tmp_path / "set", workers=1, progress=False)


def test_external_meshes_of_another_topology_are_registered(tmp_path):
    """`register = true`: scans of the identities (remeshed, in millimetres) are
    registered to the built-in topology and rendered in the identity's framing."""
    pytest.importorskip("mediapipe", reason="registration places landmarks with MediaPipe")
    import trimesh

    from generators import registration as reg
    from generators.faces import default_face_set, study_faces

    names, vertices, _ = study_faces(n=1)
    scans = tmp_path / "scans"
    scans.mkdir()
    sv, sf = reg.synthetic_scan(np.asarray(vertices[0]), default_face_set().faces, target_vertices=8000)
    trimesh.Trimesh(sv, sf, process=False).export(scans / "id01.obj")
    path = tmp_path / "study.toml"
    path.write_text('methods = ["edfm", "scan"]\n[method.scan]\nmeshes = "scans"\nregister = true\n'
                    '[build]\nidentities = 1\nsize = 64\n')
    report = build_set(load_config(path), tmp_path / "set", workers=1, progress=False)
    assert not report.failures, report.summary()
    cell = {r["method"]: r for r in read_manifest(tmp_path / "set")}
    assert cell["scan"]["source"] == f"external mesh {scans / 'id01.obj'} registered to the built-in topology"
    assert cell["scan"]["framing"] == cell["original"]["framing"]
    registered = read_mesh_vertices(tmp_path / "set", cell["scan"])
    original = read_mesh_vertices(tmp_path / "set", cell["original"])
    extent = np.ptp(original, axis=0).max()
    # the scan is the original face remeshed (its forehead top cut): registered back, its
    # vertices lie near the original's (median measured 0.35 % of the extent; bound 2 %)
    assert np.median(np.linalg.norm(registered - original, axis=1)) < 0.02 * extent


def test_the_commands_take_own_methods(built, tmp_path):
    from tests.helpers import run_cli

    checked = run_cli("stimuli", "check", built["out"])
    assert checked.returncode == 0, checked.stdout + checked.stderr
    assert json.loads(checked.stdout.splitlines()[-1])["methods"] == ["original", *METHODS]
    bad = study(tmp_path, 'methods = ["edfm", "x"]\n[method.x]\ncallable = "no_such_pkg_zz.m:f"')
    refused = run_cli("stimuli", "build", "--config", bad, "--out", tmp_path / "set")
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1 and "[method.x] callable" in refused.stderr
