"""The studio's HTTP API and presets, through Flask's test client on the real app."""
from __future__ import annotations

import io
import tomllib

import numpy as np
import pytest

import generators
from caristudy_common.errors import BadInput
from stimuli.studio import build_table, decode, encode, presets, write_preset


@pytest.fixture(scope="module")
def client(live):
    return live.app.test_client()


def mesh(client, method, params=None, **identity):
    r = client.post("/api/mesh", json={"identity": identity or {"index": 0}, "method": method,
                                       "params": params or {}})
    return r


def test_wire_round_trip():
    pos = np.arange(12, dtype=np.float32) / 7
    idx = np.array([3, 1, 4, 1, 5], np.uint32)
    header, arrays = decode(encode({"a": "é"}, {"p": (pos, "float32"), "i": (idx, "uint32"),
                                               "e": (np.zeros(0), "uint32")}))
    assert header["a"] == "é"
    np.testing.assert_array_equal(arrays["p"], pos)
    np.testing.assert_array_equal(arrays["i"], idx)
    assert arrays["e"].size == 0


def test_mesh_is_what_caricaturize_returns(client, study_faces):
    _, vertices = study_faces
    params = {"gamma": 0.25, "beta": 0.1}
    r = mesh(client, "sela", params, index=2)
    assert r.status_code == 200 and r.mimetype == "application/x-caristudy-mesh"
    header, arrays = decode(r.data)
    expected = generators.caricaturize("sela", vertices[2], **params)
    np.testing.assert_array_equal(arrays["positions"], expected.astype(np.float32).ravel())
    assert header["given"] == params and header["method"] == "sela"
    # the fast flags are the offending triangles themselves
    assert header["fast_flags"]["flipped_triangles"] == len(arrays["flipped"])
    assert header["fast_flags"]["expect_fixed"] is True
    assert len(arrays["moved_fixed"]) == 0  # sela keeps its fixed vertices


def test_original_and_topology(client, study_faces, live):
    _, vertices = study_faces
    header, arrays = decode(mesh(client, "original", index=5).data)
    np.testing.assert_array_equal(arrays["positions"], vertices[5].astype(np.float32).ravel())
    topo_header, topo = decode(client.get(f"/api/topology/{header['topology']}").data)
    fs = live.studio.quality_face_set()
    np.testing.assert_array_equal(topo["faces"].reshape(-1, 3), fs.faces)
    np.testing.assert_array_equal(topo["border"], fs.border)
    assert topo["regions"].shape == (fs.n_vertices * 4,)
    assert client.get("/api/topology/nope").status_code == 400


def declared(method, name):
    return next(p for p in generators.method_params(method) if p.name == name)


def out_of_range(method, name, beyond):
    """A value outside ``name``'s declared range and the message the generators give for it."""
    p = declared(method, name)
    value = float(p.high + beyond if beyond > 0 else p.low + beyond)
    return {name: value}, f"{method}: parameter {name}={value} is outside its range [{p.low}, {p.high}]"


@pytest.mark.parametrize("method, params, message", [
    ("sela", *out_of_range("sela", "gamma", 0.4)),
    ("edfm", *out_of_range("edfm", "factor", -1)),
    ("geo1", *out_of_range("geo1", "curvature_nose", 1)),
    ("sela", {"gamma": "lots"}, "sela: parameter gamma='lots' is not a valid float"),
    ("sela", {"delta": 1}, "sela: unknown parameter 'delta'"),
    ("nope", {}, "unknown method 'nope'"),
])
def test_bad_parameters_are_refused_with_their_range(client, method, params, message):
    r = mesh(client, method, params)
    assert r.status_code == 400
    assert r.json["error"].startswith(message)


@pytest.mark.parametrize("identity, message", [
    ({"index": 12}, "identity index must be an integer in [0, 11], got 12"),
    ({"index": 0, "count": 0}, "identity count must be an integer in [1, 1000]"),
    ({"seed": -1}, "identity seed must be an integer in >= 0"),
    ({"kind": "folder"}, "this studio has no --faces folder"),
    ({"kind": "upload", "name": "x"}, "no uploaded mesh named 'x'"),
])
def test_bad_identities_are_refused(client, identity, message):
    r = client.post("/api/mesh", json={"identity": identity, "method": "original"})
    assert r.status_code == 400 and message in r.json["error"]


def test_non_json_body_is_refused(client):
    r = client.post("/api/mesh", data="gamma=1", content_type="text/plain")
    assert r.status_code == 400 and "JSON object" in r.json["error"]


def test_deep_answers_with_a_mesh_or_its_reason(client):
    r = mesh(client, "deep")
    if r.status_code == 200:
        header, arrays = decode(r.data)
        assert header["auto_seed"] is True and header["given"]["seed"] == 0  # build seed + index 0
    else:
        assert r.status_code == 400 and r.json["error"].startswith("deep:")


def test_full_flags_name_the_offending_triangles(client, live, study_faces):
    _, vertices = study_faces
    body = {"identity": {"index": 0}, "method": "sela", "params": {"gamma": 0.3}}
    flags = client.post("/api/flags", json=body).json
    result = generators.caricaturize("sela", vertices[0], gamma=0.3)
    expected = generators.quality_flags(vertices[0], result, expect_fixed=True)
    for key in ("flipped_triangles", "self_intersections", "fixed_vertex_movement", "ok"):
        assert flags[key] == expected[key]
    assert len(flags["flipped"]) == flags["flipped_triangles"]
    # every triangle of a crossing pair is listed once
    from generators.quality import self_intersecting_pairs
    pairs = self_intersecting_pairs(result, live.studio.quality_face_set().faces)
    assert flags["self_intersecting"] == np.unique(pairs).tolist()
    assert (len(flags["self_intersecting"]) > 0) == (flags["self_intersections"] > 0)
    assert client.post("/api/flags", json={**body, "method": "original"}).status_code == 400


def test_upload_a_mesh(client, study_faces, tmp_path):
    from generators.faces import load_face_model, write_mesh

    _, vertices = study_faces
    path = write_mesh(tmp_path / "mine.ply", vertices[3], load_face_model().faces)
    r = client.post("/api/upload", data={"mesh": (io.BytesIO(path.read_bytes()), "my face.ply")},
                    content_type="multipart/form-data")
    assert r.status_code == 200
    ref = r.json["identity"]
    assert ref == {"kind": "upload", "name": "my_face"}
    header, arrays = decode(mesh(client, "edfm", {"factor": 1.5}, **ref).data)
    np.testing.assert_array_equal(arrays["positions"], generators.caricaturize(
        "edfm", vertices[3], factor=1.5).astype(np.float32).ravel())
    bad = client.post("/api/upload", data={"mesh": (io.BytesIO(b"not a mesh"), "x.txt")},
                      content_type="multipart/form-data")
    assert bad.status_code == 400 and "upload a .ply or .obj mesh" in bad.json["error"]


def _png(array) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


def test_upload_a_photo(client):
    """A portrait becomes a textured face whose caricatures keep the texture; bad photos get a 400 naming why."""
    pytest.importorskip("mediapipe", reason="photos need the photo extra (MediaPipe)")
    from PIL import Image
    from skimage import data

    from generators.photo import face_from_photo

    portrait = data.astronaut()
    r = client.post("/api/upload-photo", data={"photo": (io.BytesIO(_png(portrait)), "eileen.png")},
                    content_type="multipart/form-data")
    assert r.status_code == 200, r.json
    ref = r.json["identity"]
    assert ref == {"kind": "upload", "name": "photo-eileen"}
    assert r.json["fit"]["reprojection_error_px"] < 3.5     # 3.0 px with the pixel-corrected shape (docs/photo.md)
    face = face_from_photo(portrait)
    header, arrays = decode(mesh(client, "edfm", {"factor": 1.5}, **ref).data)
    assert header["textured"]
    np.testing.assert_array_equal(arrays["colors"], face.colors.astype(np.float32).ravel())
    np.testing.assert_array_equal(arrays["positions"], generators.caricaturize(
        "edfm", face.vertices, factor=1.5).astype(np.float32).ravel())

    two = np.ascontiguousarray(np.concatenate([portrait, portrait[:, ::-1]], axis=1))
    for body, message in [(_png(data.coffee()), "no face found in the photo"),
                          (_png(two), "2 faces found"),
                          (_png(np.asarray(Image.fromarray(portrait).resize((154, 154), Image.LANCZOS))), "the face is too small"),
                          (b"not an image", "eileen.jpg: not a readable image")]:
        bad = client.post("/api/upload-photo", data={"photo": (io.BytesIO(body), "eileen.jpg")},
                          content_type="multipart/form-data")
        assert bad.status_code == 400 and message in bad.json["error"], (message, bad.json)
    assert client.post("/api/upload-photo", data={}, content_type="multipart/form-data").status_code == 400


def test_preset_files(tmp_path):
    table = build_table(methods=["original", "sela", "geo1"], params={"sela": {"gamma": 0.2}},
                        seed=3, identities=2, base={"size": 64, "seed": 9, "params": {"x": {}}})
    assert table == {"size": 64, "seed": 3, "identities": 2, "methods": ["sela", "geo1"],
                     "params": {"sela": {"gamma": 0.2}}}
    path = write_preset(tmp_path, "p1", table)
    with path.open("rb") as fh:
        assert tomllib.load(fh)["build"] == table
    assert presets.list_presets(tmp_path) == ["p1"]
    assert presets.read_preset(tmp_path, "p1") == table
    with pytest.raises(BadInput, match="exists"):
        write_preset(tmp_path, "p1", table)
    write_preset(tmp_path, "p1", {**table, "seed": 4}, overwrite=True)
    assert presets.read_preset(tmp_path, "p1")["seed"] == 4
    with pytest.raises(BadInput, match="preset name"):
        write_preset(tmp_path, "../evil", table)
    # a table the build would refuse is never written
    bad = {**table, "params": {"sela": {"gamma": 50.0}}}
    with pytest.raises(BadInput, match=r"would not build: sela: parameter gamma=50.0 is outside its range"):
        write_preset(tmp_path, "p2", bad)
    assert presets.list_presets(tmp_path) == ["p1"] and not list(tmp_path.glob(".*tmp"))


def test_save_preset_through_the_api(client, live):
    r = client.post("/api/presets", json={"name": "api_preset", "methods": ["sela", "deep"],
                                          "params": {"sela": {"gamma": 0.35}, "deep": {"strength": 1.5}},
                                          "seed": 0, "identities": 12})
    assert r.status_code == 200, r.json
    build = tomllib.loads(r.json["toml"])["build"]
    # deep's seed is the build's own (seed + identity index): not written
    assert build["params"] == {"sela": {"gamma": 0.35}, "deep": {"strength": 1.5}}
    assert r.json["command"].startswith("caristudy stimuli build --config ")
    again = client.post("/api/presets", json={"name": "api_preset", "methods": ["sela"], "params": {}})
    assert again.status_code == 400 and "exists" in again.json["error"]
    params, message = out_of_range("sela", "gamma", 1.5)
    refused = client.post("/api/presets", json={"name": "x", "methods": ["sela"], "params": {"sela": params}})
    assert refused.status_code == 400 and message in refused.json["error"]
    assert client.get("/api/presets").json["presets"] == ["api_preset"]


def built_meshes(out) -> dict:
    """{(identity, method): vertices} of a built stimulus set."""
    from generators.faces import read_mesh
    from stimuli.manifest import read_manifest

    return {(row["identity"], row["method"]): read_mesh(out / row["mesh_file"])[0]
            for row in read_manifest(out) if row["mesh_file"]}


@pytest.mark.slow
def test_faces_folder_builds_what_the_studio_shows(tmp_path, study_faces):
    from generators.faces import load_face_model, write_mesh
    from stimuli import build_set, load_config
    from stimuli.studio import create_app

    _, vertices = study_faces
    folder = tmp_path / "faces"
    for i, name in enumerate(["anna", "ben", "carl"]):
        write_mesh(folder / f"{name}.ply", vertices[i + 4], load_face_model().faces)
    app = create_app({"FACES": str(folder), "PRESETS_DIR": str(tmp_path / "presets")})
    c = app.test_client()
    listed = c.get("/api/identities").json
    assert [x["label"] for x in listed] == ["id01 (anna)", "id02 (ben)", "id03 (carl)"]
    body = {"identity": {"kind": "folder", "index": 0}, "method": "edfm", "params": {"factor": 2.5}}
    _, arrays = decode(c.post("/api/mesh", json=body).data)
    saved = c.post("/api/presets", json={"name": "folder", "methods": ["edfm"],
                                         "params": {"edfm": {"factor": 2.5}}}).json
    config = load_config(saved["path"], size=32, identities=1)
    assert config.faces == folder.resolve() and config.methods == ("edfm",)
    report = build_set(config, tmp_path / "set", workers=1, progress=False)
    assert not report.failures
    built = built_meshes(tmp_path / "set")[("id01", "edfm")]
    # edfm depends on the population the generators get: equal meshes mean the
    # studio picked the face set the build picks
    np.testing.assert_array_equal(arrays["positions"], built.astype(np.float32).ravel())
    studio = app.extensions["caristudy_studio"].studio
    np.testing.assert_array_equal(studio.caricature(studio.parse_identity(body["identity"]), "edfm",
                                                    {"factor": 2.5}).vertices, built)


def test_studio_command_bad_input(tmp_path):
    from click.testing import CliRunner

    from caristudy.cli import cli

    runner = CliRunner()
    assert runner.invoke(cli, ["studio", "--help"]).exit_code == 0
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", "caristudy.cli", "studio", "--faces", str(tmp_path / "none")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip().startswith("error: --faces") and "no such folder" in out.stderr
    assert "Traceback" not in out.stderr


def test_studio_command_serves_on_localhost(tmp_path):
    import subprocess
    import sys
    import urllib.request

    proc = subprocess.Popen([sys.executable, "-m", "caristudy.cli", "studio", "--port", "0", "--no-warm-up",
                             "--presets", str(tmp_path)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("caricature studio on http://127.0.0.1:"), line
        url = line.split()[3].rstrip("/")
        with urllib.request.urlopen(url + "/", timeout=30) as r:
            assert r.status == 200 and b'id="viewer"' in r.read()
        with urllib.request.urlopen(url + "/static/studio/vendor/three.module.js", timeout=30) as r:
            assert b"Copyright 2010-" in r.read(400)
    finally:
        proc.terminate()
        proc.wait(10)


def test_started_from_a_study_file(tmp_path):
    from stimuli.config import load_config
    from stimuli.studio import create_app

    study = tmp_path / "study.toml"
    study.write_text('title = "mine"\n[build]\nidentities = 3\nseed = 7\nsize = 64\nyaw = 20.0\n'
                     'cartoon = false\nmethods = ["sela", "edfm"]\n[build.params.sela]\ngamma = 0.2\n')
    app = create_app({"CONFIG": str(study), "PRESETS_DIR": str(tmp_path / "p")})
    c = app.test_client()
    state = c.get("/api/state").json
    assert (state["seed"], state["count"], state["study_yaw"]) == (7, 3, 20.0)
    assert state["params"] == {"sela": {"gamma": 0.2}}
    assert len(c.get("/api/identities").json) == 3
    saved = c.post("/api/presets", json={"name": "from_study", "methods": ["sela"],
                                         "params": {"sela": {"gamma": 0.25}}, "seed": 7, "identities": 3}).json
    build = tomllib.loads(saved["toml"])["build"]
    # the study's render settings are kept, what was tuned replaces the rest
    assert {k: build[k] for k in ("size", "yaw", "cartoon")} == {"size": 64, "yaw": 20.0, "cartoon": False}
    assert build["methods"] == ["sela"] and build["params"] == {"sela": {"gamma": 0.25}}
    config = load_config(saved["path"])
    assert config.render.size == 64 and config.identities == 3 and config.seed == 7
    bad = tmp_path / "bad.toml"
    bad.write_text("[build]\nmethods = ['nope']\n")
    with pytest.raises(BadInput, match="unknown method 'nope'"):
        create_app({"CONFIG": str(bad)})
