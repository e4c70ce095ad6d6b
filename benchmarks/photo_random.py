"""Portraits from anywhere: shape recovery under randomised rendering, and a held-out set-up.

``benchmarks/photo_shape.py`` renders its photos the way the pixel regressor's
training renders were made (plain grey background, the renderer's lights or
one light baked into the albedo, a 25 degree lens, plain skin or the
astronaut's texture).  Here each photo gets its own set-up, drawn with a seed
(:func:`sample_setup`):

- background: a plain colour, a two-colour gradient, smooth coloured noise,
  stripes, or one of scikit-image's textures (brick, grass, gravel), composited
  behind the face with the render's own antialiased coverage;
- light: the renderer's three directional lights replaced by a key light
  (direction up to 70 degrees from the camera's axis, any turn about it,
  intensity 1.5-5, a colour temperature from candle-warm to daylight-cool),
  a fill from the other side (0-1.5) and a rim from above-behind (0-1.2), and
  an ambient term (0-0.6) of its own colour;
- lens and framing: field of view 20-60 degrees, the camera as far as makes the
  face's bounding sphere fill 45-95 % of the frame's half height (so a wide lens
  is close: perspective as in a selfie), the face off-centre by up to 15 %;
- head pose: yaw +-25 degrees (as the benchmark's), pitch +-10, roll +-8;
- skin: a plain skin colour (lightness and hue of the range of human skin,
  drawn), or the identity's own procedural albedo texture
  (``generators.faces.albedo.identity_texture``: tone by ancestry, brows,
  lips, eyelids, beard), never the astronaut's texture the benchmark shares
  with the old training renders;
- one photo in seven or so (``SAMPLER["studio"]``) the benchmark's way instead (:data:`STUDIO`:
  the renderer's own lights, its grey background, its 25 degree lens, lossless), so that the
  updated model keeps what it knew;
- image: rendered at one of a few sizes, resized by 0.8-1.25 (any size
  180-880 px), then JPEG-compressed at quality 25-95 (or left lossless, 1 in 5).

**The held-out set-up** (:data:`HELD_OUT`), never drawn by the sampler and used
neither in training nor in choosing anything: scikit-image's coffee photo as the
background (a photograph; the sampler draws only the textures above and
synthetic backgrounds), a warm key light from the lower left
(direction (-0.45, -0.35, 0.82), 2700 K-like colour, intensity 2.6), a cool
weak fill, ambient 0.35, a 50 degree lens with the face's bounding sphere filling 70 % of the frame,
416 px, JPEG quality 50, and a plain olive-brown skin (0.62, 0.47, 0.36).
Identities: seed ``HELD_OUT_SEED`` (no other set's).

    python benchmarks/photo_random.py --render-train [--chunks N]   # the cached training set
    python benchmarks/photo_random.py --train                       # update the pixel regressor
    python benchmarks/photo_random.py --evaluate held-out|random [--identities 12 --views 2]

The training renders are cached per chunk under the derived-data cache
(``photo_random/<key>/chunkNNN.npz``, the key a hash of the sampler's
parameters and the chunk size), chunk ``c`` drawn with seed ``RANDOM_SEED + c``.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import pathlib
import sys
import time

import numpy as np

_HERE = pathlib.Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if pathlib.Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))
sys.path.insert(1, str(_HERE))

import photo_shape  # noqa: E402  (benchmarks/photo_shape.py: similarity_rms, held_out_identities)

RANDOM_SEED = 70000          # chunk c of the randomised training set: seed RANDOM_SEED + c
CHUNK_IDENTITIES = 12
CHUNK_VIEWS = 2
RANDOM_EVAL_SEED = 60606     # identities (and set-ups) of the randomised evaluation
HELD_OUT_SEED = 80808        # identities of the held-out set-up
RENDER_SIZES = (224, 320, 448, 576, 704)
SAMPLER = {
    "backgrounds": ("plain", "gradient", "noise", "stripes", "brick", "grass", "gravel"),
    "key_polar_deg": (0.0, 70.0), "key_intensity": (1.5, 5.0), "fill_intensity": (0.0, 1.5),
    "rim_intensity": (0.0, 1.2), "ambient": (0.0, 0.6), "kelvin": (2500.0, 9000.0),
    "fov_deg": (20.0, 60.0), "fill_fraction": (0.45, 0.95), "offset": 0.15,
    "yaw_deg": (-25.0, 25.0), "pitch_deg": (-10.0, 10.0), "roll_deg": (-8.0, 8.0),
    "resize": (0.8, 1.25), "jpeg": (25, 95), "lossless": 0.2, "textured": 0.5, "studio": 0.15,
}
# the benchmark's way (benchmarks/photo_shape.py), drawn with probability SAMPLER["studio"] so that
# the updated model keeps what it knew: the renderer's own lights, grey background, 25 degree lens,
# lossless; plain skin or the identity's texture (never the astronaut's)
STUDIO = {"background": "grey", "key_dir": (0.5, 0.6, 1.0), "key_rgb": (1.0, 1.0, 1.0), "key_intensity": 3.2,
          "fill_dir": (-0.8, 0.1, 0.6), "fill_rgb": (1.0, 1.0, 1.0), "fill_intensity": 0.7, "rim_intensity": 0.8,
          "ambient": 0.03, "ambient_rgb": (1.0, 1.0, 1.0), "fov_deg": 25.0, "fill_fraction": 0.92,
          "offset_xy": (0.0, 0.0), "jpeg": None, "studio": True}
HELD_OUT = {
    "background": "coffee", "key_dir": (-0.45, -0.35, 0.82), "key_rgb": (1.0, 0.80, 0.60), "key_intensity": 2.6,
    "fill_dir": (0.8, 0.1, 0.6), "fill_rgb": (0.75, 0.85, 1.0), "fill_intensity": 0.4, "rim_intensity": 0.0,
    "ambient": 0.35, "ambient_rgb": (1.0, 0.9, 0.8), "fov_deg": 50.0, "fill_fraction": 0.7, "offset_xy": (0.0, 0.0),
    "render_size": 448, "size": 416, "jpeg": 50, "skin": "plain", "skin_rgb": (0.62, 0.47, 0.36),
}


def sampler_key() -> str:
    """Hash of everything that decides the randomised training renders (the cache's key)."""
    blob = json.dumps({"sampler": SAMPLER, "sizes": RENDER_SIZES, "chunk": [CHUNK_IDENTITIES, CHUNK_VIEWS],
                       "seed": RANDOM_SEED, "studio": STUDIO, "version": 3}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:12]


def kelvin_rgb(kelvin: float) -> tuple:
    """Approximate linear-ish RGB (max 1) of a black body at ``kelvin`` (Tanner Helland's fit)."""
    t = kelvin / 100.0
    r = 1.0 if t <= 66 else np.clip(1.2929 * (t - 60) ** -0.1332, 0, 1)
    g = np.clip(0.3901 * np.log(t) - 0.6318, 0, 1) if t <= 66 else np.clip(1.1298 * (t - 60) ** -0.0755, 0, 1)
    b = 1.0 if t >= 66 else (0.0 if t <= 19 else np.clip(0.5432 * np.log(t - 10) - 1.1962, 0, 1))
    rgb = np.array([r, g, b], float)
    return tuple((rgb / rgb.max()).tolist())


def _unit(polar_deg: float, turn: float) -> tuple:
    p = np.deg2rad(polar_deg)
    return (float(np.sin(p) * np.cos(turn)), float(np.sin(p) * np.sin(turn)), float(np.cos(p)))


def random_skin(rng) -> tuple:
    """A plain skin colour: lightness from very dark to very light, hue from olive to pink."""
    light = rng.uniform(0.25, 0.95)
    warm = rng.uniform(0.0, 1.0)
    r = np.clip(light * (1.0 + 0.08 * warm), 0, 1)
    g = np.clip(light * (0.78 - 0.10 * warm + rng.normal(0, 0.02)), 0, 1)
    b = np.clip(light * (0.66 - 0.14 * warm + rng.normal(0, 0.03)), 0, 1)
    return (float(r), float(g), float(b))


def sample_setup(rng) -> dict:
    """One photo's set-up (see the module's docstring); never the held-out set-up's background."""
    s = SAMPLER
    key_turn = rng.uniform(0, 2 * np.pi)
    setup = {
        "background": str(rng.choice(s["backgrounds"])), "bg_seed": int(rng.integers(2**31)),
        "key_dir": _unit(rng.uniform(*s["key_polar_deg"]), key_turn),
        "key_rgb": kelvin_rgb(rng.uniform(*s["kelvin"])), "key_intensity": float(rng.uniform(*s["key_intensity"])),
        "fill_dir": _unit(rng.uniform(30.0, 80.0), key_turn + np.pi + rng.uniform(-0.6, 0.6)),
        "fill_rgb": kelvin_rgb(rng.uniform(*s["kelvin"])), "fill_intensity": float(rng.uniform(*s["fill_intensity"])),
        "rim_intensity": float(rng.uniform(*s["rim_intensity"])),
        "ambient": float(rng.uniform(*s["ambient"])), "ambient_rgb": kelvin_rgb(rng.uniform(*s["kelvin"])),
        "fov_deg": float(rng.uniform(*s["fov_deg"])), "fill_fraction": float(rng.uniform(*s["fill_fraction"])),
        "offset_xy": tuple(rng.uniform(-s["offset"], s["offset"], 2).tolist()),
        "render_size": int(rng.choice(RENDER_SIZES)),
        "jpeg": None if rng.uniform() < s["lossless"] else int(rng.integers(s["jpeg"][0], s["jpeg"][1] + 1)),
        "skin": "texture" if rng.uniform() < s["textured"] else "plain", "skin_rgb": random_skin(rng),
    }
    setup["size"] = int(round(setup["render_size"] * rng.uniform(*s["resize"])))
    if rng.uniform() < s["studio"]:
        setup.update(STUDIO, skin_rgb=photo_shape.SKIN)
    return setup


def pose_angles(rng) -> dict:
    s = SAMPLER
    return {"yaw": float(rng.uniform(*s["yaw_deg"])), "pitch": float(rng.uniform(*s["pitch_deg"])),
            "roll": float(rng.uniform(*s["roll_deg"]))}


def background_image(kind: str, size: int, seed: int) -> np.ndarray:
    """(size, size, 3) uint8 background of ``kind`` (seeded)."""
    import cv2

    rng = np.random.default_rng(seed)
    if kind == "grey":           # the study renderer's background
        return np.full((size, size, 3), 240, np.uint8)
    if kind in ("brick", "grass", "gravel", "coffee"):
        from skimage import data

        img = np.asarray(getattr(data, kind)())
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        if kind != "coffee":       # tint the grey textures
            img = np.clip(img * rng.uniform(0.5, 1.2, 3), 0, 255).astype(np.uint8)
            side = min(img.shape[:2])
            c = int(rng.integers(side // 3, side + 1))
            y0, x0 = (int(rng.integers(0, img.shape[i] - c + 1)) for i in (0, 1))
            img = img[y0:y0 + c, x0:x0 + c]
        else:
            side = min(img.shape[:2])
            y0, x0 = (img.shape[0] - side) // 2, (img.shape[1] - side) // 2
            img = img[y0:y0 + side, x0:x0 + side]
        return cv2.resize(np.ascontiguousarray(img), (size, size), interpolation=cv2.INTER_AREA)
    a, b = rng.uniform(0, 1, 3), rng.uniform(0, 1, 3)
    if kind == "plain":
        return np.broadcast_to(np.rint(a * 255).astype(np.uint8), (size, size, 3)).copy()
    yy, xx = np.mgrid[0:size, 0:size] / max(size - 1, 1)
    if kind == "gradient":
        ang = rng.uniform(0, 2 * np.pi)
        t = np.clip(0.5 + (np.cos(ang) * (xx - 0.5) + np.sin(ang) * (yy - 0.5)), 0, 1)[..., None]
    elif kind == "noise":
        n = cv2.GaussianBlur(rng.standard_normal((size, size)), (0, 0), size * rng.uniform(0.02, 0.15))
        t = np.clip(0.5 + 0.5 * n / max(float(n.std()), 1e-9) / 2.0, 0, 1)[..., None]
    elif kind == "stripes":
        ang, period = rng.uniform(0, np.pi), rng.uniform(0.03, 0.25)
        t = (0.5 + 0.5 * np.sign(np.sin(2 * np.pi * (np.cos(ang) * xx + np.sin(ang) * yy) / period)))[..., None]
    else:
        raise ValueError(f"unknown background {kind!r}")
    return np.rint(255 * ((1 - t) * a + t * b)).astype(np.uint8)


def _rotation(yaw, pitch, roll) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("YXZ", [yaw, pitch, roll], degrees=True).as_matrix()


class PhotoStudio:
    """Renders photos of faces under a set-up with the study renderer.

    The renderer's camera and lights are changed per photo (its pyrender scene:
    the field of view, the three directional lights' directions, colours and
    intensities, the ambient light); the face is rendered once over black and
    once over white, which gives its exact antialiased coverage, and the
    background image is composited behind it (eye and mouth openings are
    painted dark, as ``generators.photo.correspondence.paint_holes`` does).
    """

    def __init__(self):
        self._renderers = {}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for pair in self._renderers.values():
            for r in pair:
                r.__exit__(None, None, None)
        self._renderers = {}

    def _pair(self, size):
        from stimuli.cartoon import Cartoon
        from stimuli.render import Renderer, RenderSettings

        if size not in self._renderers:
            self._renderers[size] = tuple(
                Renderer(settings=RenderSettings(size=size, cartoon=Cartoon.off(), background=bg))
                for bg in ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)))
        return self._renderers[size]

    @staticmethod
    def _light(r, setup):
        from stimuli.render import _look_rotation

        scene = r._scene
        scene.ambient_light = np.asarray(setup["ambient_rgb"], float) * setup["ambient"]
        nodes = sorted(scene.light_nodes, key=lambda n: id(n))
        lights = ((setup["key_dir"], setup["key_rgb"], setup["key_intensity"]),
                  (setup["fill_dir"], setup["fill_rgb"], setup["fill_intensity"]),
                  ((0.0, 0.8, -0.6), (1.0, 1.0, 1.0), setup["rim_intensity"]))
        for node, (direction, rgb, intensity) in zip(nodes, lights):
            pose = np.eye(4)
            pose[:3, :3] = _look_rotation(np.asarray(direction, float))
            scene.set_pose(node, pose)
            node.light.color = np.asarray(rgb, float)
            node.light.intensity = float(intensity)

    def photo(self, truth, faces, setup: dict, pose: dict, texture=None, uv=None) -> dict:
        """Render ``truth`` (n, 3) under ``setup`` and ``pose``; returns the photo (uint8) and the
        key light's direction in the face's frame (x right, y up: the light regressor's target)."""
        import cv2
        from scipy import ndimage

        from generators.photo.correspondence import HOLE_RGB
        from stimuli.render import Framing

        rot = _rotation(pose["yaw"], pose["pitch"], pose["roll"])
        centre = truth.mean(axis=0)
        verts = (truth - centre) @ _rotation(0.0, pose["pitch"], pose["roll"]).T + centre
        radius = float(np.linalg.norm(verts - centre, axis=1).max())
        tan_half = np.tan(np.deg2rad(setup["fov_deg"]) / 2)
        distance = radius / (setup["fill_fraction"] * tan_half)
        ox, oy = setup["offset_xy"]
        shift = np.array([ox, oy, 0.0]) * distance * tan_half
        from stimuli.render import yaw_matrix
        framing = Framing(tuple((centre - yaw_matrix(pose["yaw"]).T @ shift).tolist()), radius, distance)
        size = setup["render_size"]
        out = []
        for r in self._pair(size):
            r._camera.camera.yfov = np.deg2rad(setup["fov_deg"])
            self._light(r, setup)
            if setup["skin"] == "texture":
                out.append(r.render(verts, faces, yaw=pose["yaw"], framing=framing, texture=texture, uv=uv))
            else:
                out.append(r.render(verts, faces, yaw=pose["yaw"], framing=framing, color=setup["skin_rgb"]))
        black, white = (o.astype(np.float32) for o in out)
        alpha = np.clip(1.0 - (white - black).mean(axis=2) / 255.0, 0.0, 1.0)
        empty = alpha < 0.5 / 255
        labels, _ = ndimage.label(empty)
        edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
        holes = empty & ~np.isin(labels, edge[edge > 0])
        bg = background_image(setup["background"], size, setup.get("bg_seed", 0)).astype(np.float32)
        img = black + (1.0 - alpha[..., None]) * bg
        img[holes] = HOLE_RGB
        img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        if setup["size"] != size:
            img = cv2.resize(img, (setup["size"], setup["size"]),
                             interpolation=cv2.INTER_AREA if setup["size"] < size else cv2.INTER_LINEAR)
        if setup["jpeg"] is not None:
            ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(setup["jpeg"])])
            img = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
        # the key light's direction in the face's frame (camera frame turned back by the head's rotation)
        d = rot.T @ (np.asarray(setup["key_dir"], float) / np.linalg.norm(setup["key_dir"]))
        # the renderer's own lights are "from the camera" (0, 0), as in the stored model's training
        return {"image": img, "light_xy": np.zeros(2) if setup.get("studio") else d[:2].copy()}


def identity_textures(identities, truths, faces, seed: int):
    from generators.faces.albedo import identity_texture

    return [identity_texture(v, faces, i.race, i.gender, seed + k) for k, (i, v) in enumerate(zip(identities, truths))]


def render_set(n_identities: int, views: int, seed: int, held_out: bool = False):
    """Photos of ``n_identities`` identities (seed ``seed``), ``views`` each, under random set-ups
    (or the held-out one).  Returns (truths, photos: list of dicts)."""
    from generators.faces import default_face_set, load_face_model
    from generators.faces.albedo import mask_uv
    from generators.faces.sampling import identity_vertices, sample_identities

    fm = load_face_model()
    faces = default_face_set().faces
    ids = sample_identities(fm, n_identities, seed=seed)
    truths = identity_vertices(ids, fm)
    rng = np.random.default_rng([seed, 7])
    uv = mask_uv()
    textures = None
    photos = []
    with PhotoStudio() as studio:
        for i, truth in enumerate(truths):
            for v in range(views):
                setup = dict(HELD_OUT) if held_out else sample_setup(rng)
                pose = pose_angles(rng)
                tex = None
                if setup["skin"] == "texture":
                    textures = textures or identity_textures(ids, truths, faces, seed)
                    tex = textures[i]
                shot = studio.photo(truth, faces, setup, pose, tex, uv)
                photos.append({"identity": i, **shot, **pose, "setup": setup})
    return truths, photos


def chunk_samples(chunk: int, model) -> dict:
    """The pixel regressor's training samples from one chunk of randomised photos."""
    from caristudy_common.errors import BadInput
    from generators.faces import load_face_model
    from generators.faces.sampling import identity_vertices, sample_identities
    from generators.photo import detect_landmarks, fit_landmarks
    from generators.photo.calibrate import default_regressor, predict_shape
    from generators.photo.image_regressor import aligned_crop

    seed = RANDOM_SEED + chunk
    fm = load_face_model()
    truths, photos = render_set(CHUNK_IDENTITIES, CHUNK_VIEWS, seed)
    true_a, *_ = np.linalg.lstsq(model.basis, (truths - model.mean).reshape(len(truths), -1).T, rcond=None)
    reg = default_regressor(model)
    keys = ("crop", "points", "depth", "box", "score", "image_size", "geo", "ridge", "rot", "true", "identity",
            "light_xy", "yaw", "fit_yaw", "fov_deg", "studio")
    rec = {k: [] for k in keys}
    for p in photos:
        try:
            lm = detect_landmarks(p["image"])
        except BadInput as exc:
            print(f"  left out (chunk {chunk}, identity {p['identity']}): {exc}", flush=True)
            continue
        geo = fit_landmarks(lm, model, shape_regressor=None)
        ridge = predict_shape(reg, lm.points, lm.depth, geo.coefficients, float(lm.image_size[1]), model)
        row = {"crop": aligned_crop(p["image"], lm.points), "points": lm.points, "depth": lm.depth, "box": lm.box,
               "score": lm.score, "image_size": lm.image_size, "geo": geo.coefficients, "ridge": ridge,
               "rot": geo.camera.rotation, "true": true_a[:, p["identity"]],
               "identity": chunk * CHUNK_IDENTITIES + p["identity"], "light_xy": p["light_xy"],
               "yaw": p["yaw"], "fit_yaw": geo.camera.angles_deg["yaw"], "fov_deg": p["setup"]["fov_deg"],
               "studio": bool(p["setup"].get("studio", False))}
        for k in keys:
            rec[k].append(row[k])
    del fm
    return {k: np.array(v) for k, v in rec.items()}


def cache_folder() -> pathlib.Path:
    from caristudy_common.paths import cache_dir

    return cache_dir("photo_random", sampler_key())


def render_train(chunks: int):
    from generators.faces import default_face_set
    from generators.photo import landmark_model

    model = landmark_model(default_face_set())
    folder = cache_folder()
    for c in range(chunks):
        path = folder / f"chunk{c:03d}.npz"
        if path.exists():
            continue
        t0 = time.perf_counter()
        samples = chunk_samples(c, model)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **samples)
        tmp.rename(path)
        print(f"chunk {c}: {len(samples['crop'])} renders in {time.perf_counter() - t0:.0f} s -> {path}", flush=True)


def load_train(chunks: int | None = None) -> dict:
    from generators.photo.image_regressor import mask_crop

    folder = cache_folder()
    paths = sorted(folder.glob("chunk[0-9][0-9][0-9].npz"))
    if chunks is not None:
        paths = paths[:chunks]
    parts = []
    for path in paths:
        with np.load(path) as z:
            part = {k: z[k] for k in z.files}
        part["crop"] = np.stack([mask_crop(c, p) for c, p in zip(part["crop"], part["points"])])
        parts.append(part)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def geometric_fits(data, model, **fit_options) -> np.ndarray:
    """(m, K) the geometric fit's coefficients of each cached detection (``fit_options`` to
    ``fit_landmarks``, e.g. estimate_focal=True)."""
    from generators.photo import fit_landmarks
    from generators.photo.landmarks import Landmarks

    out = []
    for i in range(len(data["points"])):
        lm = Landmarks(points=data["points"][i], depth=data["depth"][i], box=data["box"][i],
                       score=float(data["score"][i]), image_size=tuple(int(v) for v in data["image_size"][i]))
        out.append(fit_landmarks(lm, model, shape_regressor=None, **fit_options).coefficients)
    return np.array(out)


def train(out: pathlib.Path, chunks: int | None = None, folds: int = 5, seed: int = 0):
    """Two candidates, written to ``out``: (a) "retrained": the landmark regressor retrained on the
    randomised renders, and the pixel regressor updated towards the stored one with that
    regressor's cross-fitted estimates (each render's estimate from a regressor that did not see
    its identity); (b) "kept": the stored landmark regressor kept, the pixel regressor updated
    with its estimates.  ``out/<candidate>_shape.npz`` / ``_image.npz``."""
    from dataclasses import replace

    from generators.faces import default_face_set
    from generators.photo import landmark_model
    from generators.photo import calibrate
    from generators.photo.calibrate import MirrorMaps, shape_features, train_shape_regressor
    from generators.photo.image_regressor import DATA_FILE, ImageRidge, update_image_ridge
    from generators.photo.ridge import group_folds, model_key, standardised_ridge

    t0 = time.perf_counter()
    model = landmark_model(default_face_set())
    data = load_train(chunks)
    maps = MirrorMaps.of(model)
    m = len(data["crop"])
    ids = data["identity"]
    print(f"{m} randomised renders of {len(np.unique(ids))} identities", flush=True)
    geo = data["geo"]
    x = np.stack([shape_features(data["points"][i], data["depth"][i], geo[i], model) for i in range(m)])
    xm = np.stack([shape_features(*maps.detection(data["points"][i], data["depth"][i], geo[i],
                                                  float(data["image_size"][i][1])), model) for i in range(m)])
    y, ym = data["true"], np.stack([maps.coefficients(t) for t in data["true"]])
    shape = train_shape_regressor(np.vstack([x, xm]), np.vstack([y, ym]), np.concatenate([ids, ids]), model.basis,
                                  model_key(model))
    print(f"landmark regressor: ridge weight {shape.alpha}, cross-validated vertex RMS "
          f"{1e3 * shape.cv_rms_m:.2f} mm (median)", flush=True)
    # cross-fitted estimates: as a new photo's, from a regressor that did not see the identity
    fold = group_folds(ids, folds, seed)
    base = np.zeros_like(y)
    for f in range(folds):
        tr, te = fold != f, fold == f
        params = standardised_ridge(np.vstack([x[tr], xm[tr]]), np.vstack([y[tr], ym[tr]]), shape.alpha)
        reg = replace(shape, feature_mean=params[0], feature_scale=params[1], weights=params[2],
                      target_mean=params[3])
        direct, mirrored = reg.predict(x[te]), reg.predict(xm[te])
        base[te] = 0.5 * (direct + np.stack([maps.coefficients(v) for v in mirrored]))
    prior = ImageRidge.load(DATA_FILE)
    out.mkdir(parents=True, exist_ok=True)
    shape.save(out / "retrained_shape.npz")
    for name, estimate in (("retrained", base), ("kept", data["ridge"])):
        print(f"{name}: updating the pixel regressor ({prior.n_train} renders of {prior.n_identities} "
              "identities)", flush=True)
        image = update_image_ridge(prior, data["crop"], estimate, data["rot"], y, ids, model.basis, model.mean,
                                   lights=data["light_xy"], progress=True)
        image.save(out / f"{name}_image.npz")
        print(f"{name}: {time.perf_counter() - t0:.0f} s: prior weight {image.alpha}, cross-validated vertex RMS "
              f"{image.cv_rms_mm:.2f} mm (landmarks' estimate {image.base_cv_rms_mm:.2f}, mean face "
              f"{image.mean_cv_rms_mm:.2f}) -> {out}", flush=True)


def candidates(folder: pathlib.Path | None) -> dict:
    """{name: (shape regressor, image regressor)}: "stored" (the files in generators/photo/data)
    and, from ``folder`` (:func:`train`), "retrained" and "kept"."""
    from generators.photo import calibrate
    from generators.photo import image_regressor as ir

    out = {"stored": (calibrate.ShapeRegressor.load(calibrate.DATA_FILE), ir.ImageRidge.load(ir.DATA_FILE))}
    if folder is not None:
        if (folder / "retrained_image.npz").exists():
            out["retrained"] = (calibrate.ShapeRegressor.load(folder / "retrained_shape.npz"),
                                ir.ImageRidge.load(folder / "retrained_image.npz"))
        if (folder / "kept_image.npz").exists():
            out["kept"] = (out["stored"][0], ir.ImageRidge.load(folder / "kept_image.npz"))
    return out


def benchmark_photos(n: int, views: int):
    """benchmarks/photo_shape.py's photos (its seed, lights, sizes, the astronaut's texture)."""
    from generators.faces import default_face_set

    truths = photo_shape.held_out_identities(n, photo_shape.EVAL_SEED)
    photos = photo_shape.render_photos(truths, default_face_set().faces, views, photo_shape.EVAL_SEED,
                                       photo_shape.astronaut_texture())
    for p in photos:
        p.update(pitch=0.0, roll=0.0, setup={"background": "grey", "skin": p["variant"], "fov_deg": 25.0,
                                             "size": p["size"], "jpeg": None, "key_intensity": 3.2,
                                             "ambient": 0.03})
    return truths, photos


def evaluate(which: str, n: int, views: int, models: dict, sheet: pathlib.Path | None = None) -> dict:
    """Median (over identities of the median over their photos) RMS after a similarity, mm, of the
    mean face, the geometric fit, and each candidate's landmarks' estimate and full fit
    (``models``: :func:`candidates`) on ``which``: "held-out" (the held-out set-up, seed
    HELD_OUT_SEED), "random" (random set-ups, seed RANDOM_EVAL_SEED) or "benchmark"
    (benchmarks/photo_shape.py's photos).  ``sheet``: also draw the first photos with the first
    candidate's fit over them."""
    from caristudy_common.errors import BadInput
    from generators.faces import default_face_set
    from generators.photo import detect_landmarks, fit_landmarks, landmark_model

    face_set = default_face_set()
    model = landmark_model(face_set)
    if which == "benchmark":
        truths, photos = benchmark_photos(n, views)
    else:
        held = which == "held-out"
        truths, photos = render_set(n, views, HELD_OUT_SEED if held else RANDOM_EVAL_SEED, held_out=held)
    rows, shown = [], []
    for p in photos:
        try:
            lm = detect_landmarks(p["image"])
        except BadInput as exc:
            print(f"  missed (identity {p['identity']}): {exc}")
            continue
        truth = truths[p["identity"]]
        row = {"identity": p["identity"], "mean": 1e3 * photo_shape.similarity_rms(face_set.stats.mean, truth),
               "geometric": 1e3 * photo_shape.similarity_rms(
                   fit_landmarks(lm, model, shape_regressor=None).vertices, truth)}
        first = None
        for name, (shape, image) in models.items():
            row[f"{name} landmarks"] = 1e3 * photo_shape.similarity_rms(
                fit_landmarks(lm, model, shape_regressor=shape, image_regressor=None).vertices, truth)
            fit = fit_landmarks(lm, model, shape_regressor=shape, image=p["image"], image_regressor=image)
            row[name] = 1e3 * photo_shape.similarity_rms(fit.vertices, truth)
            first = first or (fit, row[name])
        rows.append(row)
        if sheet is not None and len(shown) < 8:
            shown.append((p, first[0], {"default": first[1], "mean": row["mean"]}))
    ids = sorted({r["identity"] for r in rows})
    med = {k: float(np.median([np.median([r[k] for r in rows if r["identity"] == i]) for i in ids]))
           for k in rows[0] if k != "identity"}
    print(f"{which}: {len(ids)} identities, {len(rows)} of {len(photos)} photos detected; median RMS (mm, and x the "
          f"mean face's {med['mean']:.2f} mm):", flush=True)
    for k, v in med.items():
        print(f"    {k}: {v:.2f} mm, {v / med['mean']:.2f}x", flush=True)
    if sheet is not None:
        draw_sheet(shown, face_set.faces, sheet, which)
    return med


def draw_sheet(shown, faces, path, which):
    """Two rows per photo group: the photos, and the fitted mesh drawn over them."""
    from PIL import Image, ImageDraw

    from generators.photo.overlay import draw_mesh

    tile = 220
    cols = []
    for p, fit, row in shown:
        img = Image.fromarray(p["image"]).resize((tile, tile), Image.LANCZOS)
        over = draw_mesh(p["image"], fit.vertices, faces, fit.camera, alpha=0.45).convert("RGB")
        over = over.resize((tile, tile), Image.LANCZOS)
        col = Image.new("RGB", (tile, 2 * tile + 46), "white")
        col.paste(img, (0, 0))
        col.paste(over, (0, tile))
        s = p["setup"]
        d = ImageDraw.Draw(col)
        d.text((3, 2 * tile + 2), f"{s['background']}, {s['skin']}, fov {s['fov_deg']:.0f}, {s['size']} px, "
                                  f"jpeg {s['jpeg']}", fill="black")
        d.text((3, 2 * tile + 16), f"yaw {p['yaw']:.0f} pitch {p['pitch']:.0f}; key light "
                                   f"{s['key_intensity']:.1f}, ambient {s['ambient']:.2f}", fill="black")
        d.text((3, 2 * tile + 30), f"fit {row['default']:.2f} mm, mean face {row['mean']:.2f} mm", fill="black")
        cols.append(col)
    sheet = Image.new("RGB", (tile * len(cols), 2 * tile + 46 + 20), "white")
    ImageDraw.Draw(sheet).text((4, 4), f"{which} set-up: photo (top), fitted mesh over it (bottom)", fill="black")
    for i, col in enumerate(cols):
        sheet.paste(col, (i * tile, 20))
    sheet.save(path)
    print(f"sheet -> {path}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--render-train", action="store_true")
    parser.add_argument("--chunks", type=int, default=None)
    parser.add_argument("--train", action="store_true")
    parser.add_argument("--evaluate", choices=("held-out", "random", "benchmark"), action="append", default=[])
    parser.add_argument("--identities", type=int, default=12)
    parser.add_argument("--views", type=int, default=2)
    parser.add_argument("--out", type=pathlib.Path, default=None,
                        help="folder of the trained candidates (--train writes, --evaluate reads them)")
    parser.add_argument("--sheet", type=pathlib.Path, default=None, help="draw the first photos of each evaluation "
                        "with the fitted mesh over them to SHEET (with the set's name appended)")
    args = parser.parse_args(argv)
    if args.render_train:
        render_train(args.chunks or 100)
    if args.train:
        if args.out is None:
            parser.error("--train needs --out")
        train(args.out, args.chunks)
    models = candidates(args.out) if args.evaluate else {}
    for which in args.evaluate:
        sheet = None if args.sheet is None else args.sheet.with_name(f"{args.sheet.stem}_{which}.png")
        evaluate(which, args.identities, args.views, models, sheet)


if __name__ == "__main__":
    main()
