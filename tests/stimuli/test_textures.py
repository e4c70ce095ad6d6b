"""The paper's textured facial masks: texture on every default original, skin tones that
differ between identities, the flat option, eyes as an option, user textures kept."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from PIL import Image

from caristudy_common.errors import BadInput
from stimuli.build import build_set
from stimuli.config import config_from_dict
from tests.stimuli.chroma import chromaticity_spread, face_pixels, median_chromaticity

SIZE = 192
# the flat skin colour spreads ~0.004 (shading alone); lips, brows and the rest of the
# texture must lift every image well above it
TEXTURED_MIN_SPREAD = 0.012
FLAT_MAX_SPREAD = 0.008


def _originals(out):
    with (out / "manifest.csv").open(newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["method"] == "original"]
    return [np.asarray(Image.open(out / r["file"]).convert("RGB")) for r in rows]


@pytest.fixture(scope="module")
def default_originals(tmp_path_factory):
    out = tmp_path_factory.mktemp("textured")
    report = build_set(config_from_dict({"methods": [], "size": SIZE}), out, workers=1, progress=False)
    assert not report.failures and report.rendered == 12
    return out, _originals(out)


def test_every_default_original_shows_texture(default_originals):
    _, images = default_originals
    spreads = [chromaticity_spread(im) for im in images]
    assert min(spreads) > TEXTURED_MIN_SPREAD, spreads


def test_skin_tones_differ_between_identities(default_originals):
    _, images = default_originals
    medians = np.array([median_chromaticity(im) for im in images])
    lightness = np.array([np.median(face_pixels(im).mean(axis=1)) for im in images])
    assert np.ptp(medians[:, 0]) > 0.008         # the flat set differs by ~0.0006
    assert np.ptp(lightness) > 60                # light and dark skins, in 8-bit levels
    colours = np.array([np.median(face_pixels(im), axis=0) for im in images])
    pairs = np.abs(colours[:, None] - colours[None]).max(axis=2) + 255 * np.eye(len(colours))
    assert (pairs >= 3).all(), pairs             # no two identities share a skin colour


def test_a_rebuild_redoes_nothing(default_originals):
    out, _ = default_originals
    again = build_set(config_from_dict({"methods": [], "size": SIZE}), out, workers=1, progress=False)
    assert again.rendered == 0 and again.generated == 0


def test_flat_albedo_is_one_skin_colour(tmp_path):
    cfg = config_from_dict({"methods": [], "size": SIZE, "identities": 3, "albedo": "flat"})
    assert not build_set(cfg, tmp_path / "flat", workers=1, progress=False).failures
    images = _originals(tmp_path / "flat")
    assert max(chromaticity_spread(im) for im in images) < FLAT_MAX_SPREAD
    medians = np.array([median_chromaticity(im) for im in images])
    assert np.ptp(medians[:, 0]) < 0.003


def test_eyes_fill_the_openings(tmp_path):
    imgs = {}
    for eyes in (False, True):
        cfg = config_from_dict({"methods": [], "size": 256, "identities": 1, "eyes": eyes})
        assert not build_set(cfg, tmp_path / str(eyes), workers=1, progress=False).failures
        imgs[eyes] = _originals(tmp_path / str(eyes))[0].astype(int)
    from scipy.ndimage import binary_fill_holes

    bg = np.rint(np.array([0.94] * 3) * 255)
    face = np.abs(imgs[False] - bg).max(axis=2) > 3
    openings = binary_fill_holes(face) & ~face   # background showing through the eyes and mouth
    assert openings.sum() > 50
    seen = imgs[True][openings]                  # the same pixels with eyes
    filled = np.abs(seen - bg).max(axis=1) > 3
    assert filled.mean() > 0.6                 # the eyes are most of the openings
    lum = seen[filled].mean(axis=1)
    assert (lum < 60).sum() > 10 and (lum > 150).sum() > 10   # pupils/irises and sclera


@pytest.mark.parametrize("build, text", [({"albedo": "photo"}, "albedo"), ({"eyes": "yes"}, "eyes")])
def test_bad_albedo_and_eyes_values_are_refused(build, text):
    with pytest.raises(BadInput, match=text):
        config_from_dict(dict(build))


def test_a_user_obj_texture_is_kept(tmp_path):
    import trimesh

    from generators.faces import load_face_model, study_faces
    from generators.faces.albedo import mask_uv

    _, vertices, _ = study_faces(n=1)
    green = np.zeros((64, 64, 3), np.uint8)
    green[..., 1] = 200
    green[..., 0] = 40
    folder = tmp_path / "faces"
    folder.mkdir()
    mesh = trimesh.Trimesh(vertices[0], load_face_model().faces, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=mask_uv(), image=Image.fromarray(green)))
    mesh.export(folder / "a.obj")
    cfg = config_from_dict({"methods": [], "size": 128, "faces": str(folder)})
    assert not build_set(cfg, tmp_path / "set", workers=1, progress=False).failures
    px = face_pixels(_originals(tmp_path / "set")[0])
    assert np.median(px[:, 1]) > 1.5 * np.median(px[:, 0])   # green, not skin


def test_eyes_on_faces_without_openings_are_refused(tmp_path):
    import trimesh

    folder = tmp_path / "blobs"
    folder.mkdir()
    for i in range(2):
        trimesh.creation.icosphere(subdivisions=2, radius=0.1 + 0.01 * i).export(folder / f"b{i}.ply")
    # region weights given, so the face set loads; it has no openings for eyes
    (folder / "faceset.json").write_text(json.dumps({"regions": [[0, 0, 0, 1]] * 162, "border": []}))
    cfg = config_from_dict({"methods": [], "size": 64, "faces": str(folder), "eyes": True})
    with pytest.raises(BadInput, match="eyes = true"):
        build_set(cfg, tmp_path / "set", workers=1, progress=False)
