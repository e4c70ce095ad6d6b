"""The studio page in Debian's chromium (Playwright, headless, software WebGL).

What the page shows is read back through its own API (``window.studio``):
the Float32 positions on the GPU buffer, the parameters they were made with,
the flags and the offending triangles.  Screenshots go to
``$CARISTUDY_SCREENSHOTS`` when set (``docs/studio_*.png`` come from there).
"""
from __future__ import annotations

import io
import math
import tomllib

import numpy as np
import pytest

import generators
from stimuli.studio.state import digest

from .conftest import shot

pytestmark = [pytest.mark.browser]


def wait_shown(page, method):
    page.wait_for_function(f"window.studio.shown() && window.studio.shown().method === {method!r}")
    page.evaluate("window.studio.whenIdle()")


def choose(page, method):
    page.select_option("#method", method)
    wait_shown(page, method)


def knob(page, name, kind="range"):
    return page.locator(f'.knob[data-param="{name}"] input[type={kind}]')


def type_value(page, name, value):
    box = knob(page, name, "number")
    box.fill(str(value))
    box.press("Enter")
    page.evaluate("window.studio.whenIdle()")


def press(page, name, key="ArrowRight", times=1):
    slider = knob(page, name)
    slider.focus()
    for _ in range(times):
        page.keyboard.press(key)
    page.evaluate("window.studio.whenIdle()")


def shown_positions(page, cell="result") -> np.ndarray:
    return np.asarray(page.evaluate(f"window.studio.positions({cell!r})"), dtype=np.float32)


def declared(method, name):
    return next(p for p in generators.method_params(method) if p.name == name)


def defaults(method) -> dict:
    """Every declared parameter of ``method`` at its default (what the page sends untouched)."""
    return {p.name: p.default for p in generators.method_params(method)}


def expected(method, vertices, given) -> np.ndarray:
    return generators.caricaturize(method, vertices, **given).astype(np.float32).ravel()


def test_moving_a_knob_shows_what_caricaturize_returns(page, study_faces):
    _, faces = study_faces
    choose(page, "sela")
    before = shown_positions(page)
    np.testing.assert_array_equal(before, expected("sela", faces[0], {}))   # the declared defaults
    default = declared("sela", "gamma").default
    press(page, "gamma", times=2)                     # two steps of the slider
    given = page.evaluate("window.studio.shown().given")
    assert set(given) == set(defaults("sela")) and default < given["gamma"] < default + 0.05
    assert float(knob(page, "gamma", "number").input_value()) == given["gamma"]
    after = shown_positions(page)
    assert np.abs(after - before).max() > 1e-4
    np.testing.assert_array_equal(after, expected("sela", faces[0], given))

    choose(page, "geo1")                              # a regional knob of the 10-knob method
    press(page, "proportion_nose")
    given = page.evaluate("window.studio.shown().given")
    assert 0.5 < given["proportion_nose"] < 0.55 and given["curvature_full"] == 4  # Table 1: 0.5 and 4
    np.testing.assert_array_equal(shown_positions(page), expected("geo1", faces[0], given))

    choose(page, "edfm")
    type_value(page, "factor", 3.1)
    assert page.evaluate("window.studio.shown().given") == {"factor": 3.1}
    np.testing.assert_array_equal(shown_positions(page), expected("edfm", faces[0], {"factor": 3.1}))
    # the original beside it is the input itself
    np.testing.assert_array_equal(shown_positions(page, "original"), faces[0].astype(np.float32).ravel())
    latencies = page.evaluate("window.studio.latencies()")
    assert latencies and all(x["ms"] > 0 for x in latencies)


def test_out_of_range_value_is_refused_with_its_range(page):
    choose(page, "sela")
    before = shown_positions(page)
    gamma = declared("sela", "gamma")
    bad = round(gamma.high + 0.4, 6)
    type_value(page, "gamma", bad)
    message = f"sela: parameter gamma={bad} is outside its range [{gamma.low}, {gamma.high}]"
    assert page.evaluate("window.studio.error()") == message
    assert page.locator("#error").is_visible() and page.locator("#error").inner_text() == message
    # the viewer keeps the last valid mesh, marked as such; the knob is outlined
    np.testing.assert_array_equal(shown_positions(page), before)
    label = page.locator('.cell-label[data-cell="result"]')
    assert "stale" in label.get_attribute("class") and message in label.inner_text()
    assert "invalid" in page.locator('.knob[data-param="gamma"]').get_attribute("class")
    shown_range = page.locator('.knob[data-param="gamma"] .range').inner_text()
    assert shown_range == f"[{gamma.low:g}, {gamma.high:g}]"
    shot(page, "refused")
    type_value(page, "gamma", 0.2)
    assert page.evaluate("window.studio.error()") == ""
    assert not page.locator("#error").is_visible()
    assert page.evaluate("window.studio.shown().given")["gamma"] == 0.2


def test_saved_preset_builds_the_stimuli_that_were_tuned(page, live, tmp_path):
    from stimuli import build_set, load_config

    from .test_api import built_meshes

    page.fill("#count", "1")                          # a one-identity build samples its own identity
    page.locator("#count").press("Enter")
    page.wait_for_function("window.studio.state().identity.count === 1")
    page.evaluate("window.studio.whenIdle()")
    choose(page, "sela")
    type_value(page, "gamma", 0.2)
    sela_shown = shown_positions(page)
    choose(page, "geo1")
    type_value(page, "curvature_full", 6)
    press(page, "proportion_mouth", "ArrowLeft")
    geo1_shown = shown_positions(page)
    geo1_given = page.evaluate("window.studio.shown().given")
    assert 0.7 < geo1_given["proportion_mouth"] < 0.75     # one step below Table 1's 0.75

    page.fill("#preset-name", "tuned")
    for box in page.locator("#save-methods input").all():
        box.set_checked(box.get_attribute("value") in ("sela", "geo1"))
    page.click("#save")
    page.wait_for_selector("#saved:not([hidden])")
    path = live.presets_dir / "tuned.toml"
    assert page.locator("#saved-path").inner_text() == str(path)
    page.locator("#saved").scroll_into_view_if_needed()
    shot(page, "preset")
    build = tomllib.loads(path.read_text())["build"]
    assert build["seed"] == 0 and build["identities"] == 1 and build["methods"] == ["sela", "geo1"]
    assert build["params"]["sela"] == {**defaults("sela"), "gamma": 0.2}
    assert build["params"]["geo1"] == geo1_given

    config = load_config(path, size=32)
    report = build_set(config, tmp_path / "set", workers=1, progress=False)
    assert not report.failures
    meshes = built_meshes(tmp_path / "set")
    np.testing.assert_array_equal(meshes[("id01", "sela")].astype(np.float32).ravel(), sela_shown)
    np.testing.assert_array_equal(meshes[("id01", "geo1")].astype(np.float32).ravel(), geo1_shown)
    # and exactly (float64) the meshes the studio made
    ref = live.studio.parse_identity({"seed": 0, "count": 1, "index": 0})
    np.testing.assert_array_equal(live.studio.caricature(ref, "geo1", geo1_given).vertices,
                                  meshes[("id01", "geo1")])

    # the preset loads back into the knobs
    page.select_option("#method", "sela")
    type_value(page, "gamma", 0.45)
    page.select_option("#load-preset", "tuned")
    page.wait_for_function("window.studio.state().params.gamma === 0.2")
    page.evaluate("window.studio.whenIdle()")
    np.testing.assert_array_equal(shown_positions(page), sela_shown)


def test_grids_show_every_method_and_several_identities(page, study_faces):
    _, faces = study_faces
    choose(page, "sela")
    type_value(page, "gamma", 0.25)
    page.click('#modes button[data-mode="methods"]')
    page.evaluate("window.studio.whenIdle()")
    cells = {c["id"]: c for c in page.evaluate("window.studio.cells()")}
    assert list(cells) == ["original", "m:edfm", "m:sela", "m:geo1", "m:geo2", "m:deep"]
    assert cells["m:sela"]["given"] == {**defaults("sela"), "gamma": 0.25}
    for m in ("edfm", "sela", "geo1", "geo2"):
        c = cells[f"m:{m}"]
        assert c["method"] == m and c["error"] is None
        assert c["digest"] == digest(generators.caricaturize(m, faces[0], **c["given"]))
    deep = cells["m:deep"]
    assert (deep["error"] or "").startswith("deep:") or deep["digest"], deep
    if deep["error"]:
        assert deep["error"] in deep["label"]      # the reason is on the page, in its cell
    shot(page, "grid_methods")

    page.click('#modes button[data-mode="identities"]')
    page.select_option("#grid-count", "4")
    page.evaluate("window.studio.whenIdle()")
    cells = page.evaluate("window.studio.cells()")
    assert [c["id"] for c in cells] == ["i:0", "i:1", "i:2", "i:3"]
    for i, c in enumerate(cells):
        assert c["method"] == "sela" and c["identity"]["index"] == i
        assert c["digest"] == digest(generators.caricaturize("sela", faces[i], gamma=0.25))
    # a knob moved in the grid updates every cell
    type_value(page, "gamma", 0.15)
    cells = page.evaluate("window.studio.cells()")
    assert all(c["given"]["gamma"] == 0.15 for c in cells)
    assert cells[3]["digest"] == digest(generators.caricaturize("sela", faces[3], gamma=0.15))
    shot(page, "grid_identities")


LABEL_PX = 40


def red_pixels(page) -> int:
    from PIL import Image

    image = np.asarray(Image.open(io.BytesIO(page.locator("#viewer canvas").screenshot())).convert("RGB"),
                       dtype=int)
    image = image[LABEL_PX:]                          # below the cell labels (their badges are red too)
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    return int(np.count_nonzero((r > 180) & (g < 90) & (b < 90)))


def test_study_view_flags_and_highlighted_triangles(page):
    choose(page, "geo2")
    page.wait_for_function("window.studio.flags() !== null", timeout=60000)
    flags = page.evaluate("window.studio.flags()")
    offending = page.evaluate("window.studio.offending()")
    assert flags["flipped_triangles"] == len(flags["flipped"]) > 0
    assert offending["flipped"] == flags["flipped"]
    assert offending["crossing"] == flags["self_intersecting"]
    table = page.locator("#flags-table").inner_text()
    assert f"{flags['flipped_triangles']} / {flags['n_triangles']}" in table
    assert ("flagged" if not flags["ok"] else "ok") in table
    # rows are coloured with the generators' own thresholds: nothing red when ok
    assert (page.locator("#flags-table .bad").count() == 0) == flags["ok"]

    page.click("#front-view")
    cam = page.evaluate("window.studio.camera()")
    assert cam["position"][0] == pytest.approx(cam["target"][0], abs=1e-9)
    page.click("#study-view")
    cam = page.evaluate("window.studio.camera()")
    dx, dz = (cam["position"][0] - cam["target"][0], cam["position"][2] - cam["target"][2])
    assert math.degrees(math.atan2(-dx, dz)) == pytest.approx(30.0, abs=1e-6)
    page.wait_for_timeout(300)
    shot(page, "compare")
    highlighted = red_pixels(page)
    assert highlighted > 0                             # the flipped triangles are drawn red
    page.uncheck("#highlight")
    page.wait_for_timeout(300)
    assert red_pixels(page) < highlighted / 10

    # orbiting with the mouse turns the camera; the study view brings it back
    box = page.locator("#viewer canvas").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] / 2 + 120, box["y"] + box["height"] / 2, steps=5)
    page.mouse.up()
    moved = page.evaluate("window.studio.camera()")
    assert moved["position"] != cam["position"]
    page.click("#study-view")
    assert page.evaluate("window.studio.camera()")["position"] == pytest.approx(cam["position"], abs=1e-9)

    # the region weights the regional knobs act on, tinted (eyes blue, nose green, mouth red)
    page.check("#regions")
    page.wait_for_timeout(300)
    from PIL import Image
    image = np.asarray(Image.open(io.BytesIO(page.locator("#viewer canvas").screenshot())).convert("RGB"),
                       dtype=int)[LABEL_PX:]
    blue = (image[..., 2] > image[..., 0] + 60) & (image[..., 2] > image[..., 1] + 30)
    assert np.count_nonzero(blue) > 500
    shot(page, "regions")



def test_user_meshes_from_disk(page, study_faces, tmp_path):
    import trimesh

    from generators.faces import load_face_model, read_mesh, write_mesh

    _, faces = study_faces
    mine = write_mesh(tmp_path / "from disk.ply", faces[5], load_face_model().faces)
    page.set_input_files("#upload", str(mine))
    page.wait_for_function("window.studio.state().identity.kind === 'upload'")
    page.evaluate("window.studio.whenIdle()")
    assert page.evaluate("window.studio.state().identity") == {"kind": "upload", "name": "from_disk"}
    assert "from_disk (uploaded)" in page.locator("#identity").inner_text()
    np.testing.assert_array_equal(shown_positions(page, "original"), faces[5].astype(np.float32).ravel())
    np.testing.assert_array_equal(shown_positions(page), expected("edfm", faces[5], {}))

    # another topology: only sela runs on it; the others say why, on the page
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    other = write_mesh(tmp_path / "ball.obj", np.asarray(ball.vertices) + [0, 0.7, 0], np.asarray(ball.faces))
    page.set_input_files("#upload", str(other))
    page.wait_for_function("window.studio.state().identity.name === 'ball'")
    page.evaluate("window.studio.whenIdle()")
    assert "needs the face set's topology" in page.evaluate("window.studio.error()")
    choose(page, "sela")
    assert page.evaluate("window.studio.error()") == ""
    v, f = read_mesh(other)                             # as the server read it (OBJ is text)
    np.testing.assert_array_equal(shown_positions(page), generators.caricaturize(
        "sela", v, faces=f, gamma=0.3).astype(np.float32).ravel())
    bad = tmp_path / "notes.txt"
    bad.write_text("hello")
    page.set_input_files("#upload", str(bad))
    page.wait_for_function("window.studio.error().includes('upload a .ply or .obj mesh')")


def test_expression_preview(page, study_faces):
    from generators.expressions import MAX_STRENGTH, express

    _, faces = study_faces
    choose(page, "geo2")
    page.select_option("#expression", "happy")
    page.evaluate("window.studio.whenIdle()")
    caricature = generators.caricaturize("geo2", faces[0])
    np.testing.assert_array_equal(shown_positions(page), express(caricature, "happy", 1.0).astype(np.float32).ravel())
    box = page.locator("#strength-value")
    box.fill("1.5")
    box.press("Enter")
    page.evaluate("window.studio.whenIdle()")
    assert page.evaluate("window.studio.shown().expression") == ["happy", 1.5]
    np.testing.assert_array_equal(shown_positions(page), express(caricature, "happy", 1.5).astype(np.float32).ravel())
    assert "happy 1.5" in page.locator('.cell-label[data-cell="result"]').inner_text()
    shot(page, "expression")
    box.fill(str(MAX_STRENGTH + 1))
    box.press("Enter")
    page.wait_for_function("window.studio.error().includes('strength')")
    page.select_option("#expression", "neutral")
    page.evaluate("window.studio.whenIdle()")
    np.testing.assert_array_equal(shown_positions(page), caricature.astype(np.float32).ravel())


def test_portrait_photo_becomes_a_textured_face_to_caricature(page, live, tmp_path):
    """Upload a portrait, see the textured fitted face, tune a method on it, save the preset."""
    pytest.importorskip("mediapipe", reason="photos need the photo extra (MediaPipe)")
    from PIL import Image
    from skimage import data

    from generators.photo import face_from_photo

    photo = tmp_path / "astronaut.png"
    Image.fromarray(data.astronaut()).save(photo)
    page.set_input_files("#upload-photo", str(photo))
    page.wait_for_function("window.studio.state().identity.kind === 'upload'")
    page.evaluate("window.studio.whenIdle()")
    assert page.evaluate("window.studio.state().identity") == {"kind": "upload", "name": "photo-astronaut"}
    assert "photo-astronaut (from a photo)" in page.locator("#identity").inner_text()
    assert "landmark error" in page.locator("#photo-fit").inner_text()
    face = face_from_photo(str(photo))
    np.testing.assert_array_equal(shown_positions(page, "original"), face.vertices.astype(np.float32).ravel())
    assert page.evaluate("window.studio.textured('original')") and page.evaluate("window.studio.textured()")
    shown_colours = np.asarray(page.evaluate("window.studio.textureColors()"), np.float32)
    np.testing.assert_array_equal(shown_colours, face.colors.astype(np.float32).ravel())
    # the texture is the photo's: lips redder than the face's mean
    assert shown_colours.reshape(-1, 3).std(axis=0).min() > 0.02
    shot(page, "photo")

    choose(page, "geo1")                              # tune a method on the photo's face
    type_value(page, "curvature_full", 5)
    given = page.evaluate("window.studio.shown().given")
    assert given["curvature_full"] == 5
    np.testing.assert_array_equal(shown_positions(page), expected("geo1", face.vertices, given))
    assert page.evaluate("window.studio.textured()")  # the caricature keeps the texture

    page.fill("#preset-name", "from_photo")
    for box in page.locator("#save-methods input").all():
        box.set_checked(box.get_attribute("value") == "geo1")
    page.click("#save")
    page.wait_for_selector("#saved:not([hidden])")
    build = tomllib.loads((live.presets_dir / "from_photo.toml").read_text())["build"]
    assert build["methods"] == ["geo1"] and build["params"]["geo1"] == given

    # a photo without a face is refused with its cause, and the page keeps working
    coffee = tmp_path / "coffee.png"
    Image.fromarray(data.coffee()).save(coffee)
    page.set_input_files("#upload-photo", str(coffee))
    page.wait_for_function("window.studio.error().includes('no face found in the photo')")
