"""Albedo textures and eyeballs of the built-in facial mask."""
import numpy as np
import pytest

from generators.faces import albedo, anny_data, eyes, load_face_model, study_faces


@pytest.fixture(scope="module")
def study():
    names, vertices, identities = study_faces()
    return np.asarray(vertices), identities, load_face_model()


def test_mask_uv_lies_in_one_island_and_follows_the_subdivision(study):
    _, _, model = study
    coarse = albedo.coarse_mask_uv()
    base = anny_data.load_base_mesh()
    head = anny_data.quad_labels(base) == anny_data.HEAD_LABEL
    lo, hi = base.quad_uv[head].min(axis=0), base.quad_uv[head].max(axis=0)
    assert coarse.shape == (len(model.template), 2)
    assert (coarse >= lo - 0.01).all() and (coarse <= hi + 0.01).all()   # the head island only
    uv = albedo.mask_uv()
    assert uv.shape == (model.n_vertices, 2) and (uv > 0).all() and (uv < 1).all()
    # fine UVs are the coarse ones through the same Loop matrix, in the texture's crop frame
    fine = np.asarray(model.subdivision @ coarse)
    scale = np.ptp(fine, axis=0) / np.ptp(uv, axis=0)
    np.testing.assert_allclose(scale[0], scale[1], rtol=1e-9)
    np.testing.assert_allclose(fine, (fine - uv * scale).mean(axis=0) + uv * scale, atol=1e-9)
    # no triangle flips in UV (one island, no seam inside the mask)
    t = uv[model.faces]
    d1, d2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    assert (np.sign(cross) == np.sign(np.median(cross))).mean() > 0.999


def _texel_means(study, i):
    vertices, identities, model = study
    tex = albedo.identity_texture(vertices[i], model.faces, identities[i].race, identities[i].gender, i)
    maps = albedo.albedo_maps()
    brow = np.asarray(maps.raster @ albedo.brow_weights(vertices[i], model.faces)).reshape(tex.shape[:2])
    covered = np.asarray(maps.raster.sum(axis=1)).reshape(tex.shape[:2]) > 0.99
    skin = covered & (maps.lips < 0.05) & (maps.eyelids < 0.05) & (brow < 0.05)
    return tex.astype(float), skin, maps.lips > 0.8, brow > 0.8


def test_lips_are_redder_and_brows_darker_than_the_skin(study):
    for i in range(len(study[1])):
        tex, skin, lips, brow = _texel_means(study, i)
        s, l, b = tex[skin].mean(axis=0), tex[lips].mean(axis=0), tex[brow].mean(axis=0)
        assert lips.sum() > 200 and brow.sum() > 200
        assert l[0] / l.sum() > s[0] / s.sum() + 0.02, (i, s, l)     # redder
        assert b.sum() < 0.8 * s.sum(), (i, s, b)                      # darker


def test_skin_tone_follows_the_ethnic_mix():
    african, asian, caucasian = (albedo.skin_tone(w) for w in np.eye(3))
    np.testing.assert_allclose(african, albedo.SKIN_COLORS["african"])
    assert african.sum() < asian.sum() < caucasian.sum()
    np.testing.assert_allclose(albedo.skin_tone([1, 1, 0]), (african + asian) / 2)


def test_textures_differ_between_identities_and_repeat_for_a_seed(study):
    vertices, identities, model = study
    a = albedo.identity_texture(vertices[0], model.faces, identities[0].race, identities[0].gender, 0)
    again = albedo.identity_texture(vertices[0], model.faces, identities[0].race, identities[0].gender, 0)
    np.testing.assert_array_equal(a, again)
    tones = [albedo.skin_tone(i.race) for i in identities]
    assert np.ptp([t.sum() for t in tones]) > 0.3   # light and dark identities in the default set


def test_eyeballs_sit_behind_the_openings_and_grow_with_them(study):
    vertices, _, model = study
    v = vertices[0]
    ev, ef, ec = eyes.eyeballs(v, model.faces)
    half = len(ev) // 2
    _, loops, _ = albedo.openings(model.faces, v)
    radii = []
    for part, loop in ((ev[:half], loops[0]), (ev[half:], loops[1])):
        centre = part.mean(axis=0)
        c, axes, scale = eyes.opening_frame(v[loop])
        assert (centre - c) @ axes[2] < 0            # behind the opening
        assert np.linalg.norm((centre - c)[:2]) < 2 * scale
        radii.append(np.linalg.norm(part - centre, axis=1).mean())
        assert 0.010 < radii[-1] < 0.02                # an eyeball of about 1.5 cm radius
    assert ef.max() < len(ev) and ec.shape == ev.shape
    # a caricature with bigger eyes (the eye region scaled up about its centre) gets bigger eyeballs
    bigger = v.copy()
    for loop in loops:
        c = v[loop].mean(axis=0)
        near = np.linalg.norm(v - c, axis=1) < 0.03
        bigger[near] = c + 1.3 * (v[near] - c)
    ev2, _, _ = eyes.eyeballs(bigger, model.faces)
    r2 = np.linalg.norm(ev2[:half] - ev2[:half].mean(axis=0), axis=1).mean()
    assert r2 == pytest.approx(1.3 * radii[0], rel=0.02)


def test_iris_is_dark_for_african_and_asian_mixes():
    assert eyes.iris_color([1, 0, 0], 5) == pytest.approx(eyes.DARK_IRIS)
    assert eyes.iris_color([0, 1, 0], 5) == pytest.approx(eyes.DARK_IRIS)
    lights = {eyes.iris_color([0, 0, 1], s) for s in range(20)}
    assert len(lights) > 1


def test_builtin_face_sets_carry_the_mask_uv():
    from caristudy_common.errors import BadInput
    from generators.faces import FaceSet, default_face_set

    fs = default_face_set()
    np.testing.assert_array_equal(fs.uv, albedo.mask_uv())
    np.testing.assert_array_equal(fs.caricatures.uv, fs.uv)
    assert fs.with_caricatures(fs.caricatures).uv is fs.uv
    with pytest.raises(BadInput, match="texture coordinates"):
        FaceSet(fs.vertices[:2], fs.faces, fs.regions, fs.border, uv=fs.uv[:10])
