"""Held-out shape recovery from photos: RMS error of the fitted face against the mean face's.

Identities not in the population the face set's PCA was built from (sampled
from the same anny model with other seeds) are rendered as photos by the
study renderer (no cartoonization): yaw within +-25 degrees, three lights
(the renderer's own, plus a directional light from the left or from above,
baked into the albedo), image sizes 256 to 1024 px, plain-shaded or textured
(the texture is the one taken from skimage's astronaut photo, carried by the
shared topology).  Each render goes through MediaPipe and the from-photo fit;
the recovered shape is compared with the true one after a similarity
(Umeyama: rotation, translation, scale) alignment, and so is the population
mean.  Prints the per-identity medians and the median ratio.

    python benchmarks/photo_shape.py [--identities 20] [--views 3] [--calibrate] [--train-image] [--tune]

Three fits are compared: the geometric fit alone, with the landmark regressor,
and with the pixel regressor too (the default).

The evaluated identities (seed ``EVAL_SEED``) are separate from those the
shape regressor was calibrated on (``generators/photo/calibrate.py``;
``CALIBRATION_SEED``, rebuilt with ``--calibrate``), from those the pixel
regressor was trained on (``generators/photo/image_regressor.py``; seeds
``IMAGE_SEED`` + chunk, rebuilt with ``--train-image``), from the tuning's
(``TUNE_SEED``) and from the population (seed 1).
"""
import argparse
import pathlib
import sys
import time

import numpy as np

# run as a script, this folder comes first on sys.path, where benchmarks/generators.py
# would shadow the generators package
_HERE = pathlib.Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if pathlib.Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))

EVAL_SEED = 20260
CALIBRATION_SEED = 31337
CALIBRATION_IDENTITIES = 240
CALIBRATION_VIEWS = 2
TUNE_SEED = 999            # identities the refit's prior weight is chosen on (neither set above)
TUNE_IDENTITIES = 10
TUNE_PRIORS = (0.03, 0.1, 0.3, 1.0)
IMAGE_PRIORS = (0.1, 0.3, 1.0, 3.0)
# the image regressor (generators/photo/image_regressor.py): identities sampled per chunk with
# seed IMAGE_SEED + chunk (none of the seeds above), rendered like the benchmark's photos
IMAGE_SEED = 50000
IMAGE_CHUNKS = 912
# chunks from this one on are lit from a random direction (RANDOM_LIGHT_*) rather than by LIGHTS,
# so that the pixel regressor does not learn only the benchmark's three lights
IMAGE_RANDOM_LIGHT_FROM = 730
IMAGE_CHUNK_IDENTITIES = 25
IMAGE_VIEWS = 3
YAWS = (-25.0, 25.0)
SIZES = (256, 512, 768, 1024)
# direction towards the light in the face's frame (None: only the renderer's fixed lights)
LIGHTS = {"front": None, "left": (-0.8, 0.2, 0.55), "top": (0.0, 0.85, 0.5)}
# random light: with this probability only the renderer's own, else a direction this many degrees
# from the camera's axis (uniform), turned about it by a uniform angle
RANDOM_LIGHT_FRONT = 0.25
RANDOM_LIGHT_POLAR_DEG = (15.0, 65.0)
SKIN = (0.80, 0.64, 0.54)


def similarity_rms(source: np.ndarray, target: np.ndarray) -> float:
    """RMS distance (same units as the inputs) after the best similarity of source onto target."""
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    xs, xt = source - mu_s, target - mu_t
    u, d, vt = np.linalg.svd(xt.T @ xs)
    sign = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = u @ sign @ vt
    s = np.trace(np.diag(d) @ sign) / (xs**2).sum()
    return float(np.sqrt((((s * xs @ rot.T) - xt) ** 2).sum(axis=1).mean()))


def held_out_identities(n: int, seed: int) -> np.ndarray:
    """(n, v, 3) vertices of identities sampled with ``seed`` (not the population's)."""
    from generators.faces import load_face_model
    from generators.faces.sampling import identity_vertices, sample_identities

    model = load_face_model()
    return identity_vertices(sample_identities(model, n, seed=seed), model)


def light_direction(light) -> np.ndarray:
    """(2,) the x (right) and y (up) of the unit direction towards ``light`` (a name of LIGHTS or a
    direction) in the face's frame (0, 0 for None, the renderer's own light, from the camera):
    the image regressor's light target."""
    light = LIGHTS[light] if isinstance(light, str) else light
    return np.zeros(2) if light is None else (np.asarray(light, float) / np.linalg.norm(light))[:2]


def lit_colors(vertices, faces, base, light) -> np.ndarray:
    """(n, 3) albedo with a directional light baked in (``light`` None: unchanged)."""
    from generators.operators import vertex_normals

    base = np.broadcast_to(np.asarray(base, float), vertices.shape)
    if light is None:
        return np.array(base)
    normals = vertex_normals(vertices, faces)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    l = np.asarray(light, float) / np.linalg.norm(light)
    shade = 0.45 + 0.75 * np.clip(normals @ l, 0.0, None)
    return np.clip(base * shade[:, None], 0.0, 1.0)


def random_light(rng) -> tuple:
    """(name, direction or None): the renderer's own light with probability RANDOM_LIGHT_FRONT,
    else a unit direction towards the light at a uniform angle in RANDOM_LIGHT_POLAR_DEG from the
    camera's axis, turned about it uniformly."""
    if rng.uniform() < RANDOM_LIGHT_FRONT:
        return "front", None
    polar = np.deg2rad(rng.uniform(*RANDOM_LIGHT_POLAR_DEG))
    turn = rng.uniform(0.0, 2.0 * np.pi)
    return "random", (np.sin(polar) * np.cos(turn), np.sin(polar) * np.sin(turn), np.cos(polar))


def render_photos(truths, faces, views_per_identity: int, seed: int, textures=None, random_lights: bool = False):
    """Render each identity ``views_per_identity`` times at random yaw / light / size.

    The light is one of LIGHTS, or with ``random_lights`` one of :func:`random_light`'s.
    Returns list of dicts: identity index, image, yaw, light (its name), light_xy (the x and y of
    its direction, :func:`light_direction`), size, variant.
    """
    from generators.photo.correspondence import paint_holes
    from stimuli.cartoon import Cartoon
    from stimuli.render import Renderer, RenderSettings

    rng = np.random.default_rng(seed)
    out = []
    renderers = {}
    try:
        for i, truth in enumerate(truths):
            for v in range(views_per_identity):
                size = int(rng.choice(SIZES))
                yaw = float(rng.uniform(*YAWS))
                if random_lights:
                    light, direction = random_light(rng)
                else:
                    light = str(rng.choice(list(LIGHTS)))
                    direction = LIGHTS[light]
                textured = textures is not None and (i + v) % 2 == 1
                base = textures if textured else SKIN
                if size not in renderers:
                    renderers[size] = Renderer(settings=RenderSettings(size=size, cartoon=Cartoon.off()))
                    renderers[size].__enter__()
                r = renderers[size]
                image = r.render(truth, faces, yaw=yaw, vertex_colors=lit_colors(truth, faces, base, direction))
                paint_holes(image, r.settings.background)
                out.append({"identity": i, "image": image, "yaw": yaw, "light": light,
                            "light_xy": light_direction(direction), "size": size,
                            "variant": "textured" if textured else "plain"})
    finally:
        for r in renderers.values():
            r.__exit__(None, None, None)
    return out


def astronaut_texture():
    """(n, 3) natural per-vertex colours of the face fitted to skimage's astronaut (None without MediaPipe)."""
    from skimage import data

    from generators.photo import face_from_photo

    # the geometric fit's face, so that the texture does not depend on the stored regressor
    return face_from_photo(np.ascontiguousarray(data.astronaut()), shape_regressor=None).natural_colors


def evaluate(photos, truths, mean, fit_fn) -> dict:
    """Run ``fit_fn(photo) -> vertices`` on each photo (a dict of :func:`render_photos`); per-photo RMS (mm) of the fit and of the mean."""
    rows = []
    for p in photos:
        truth = truths[p["identity"]]
        t0 = time.perf_counter()
        verts = fit_fn(p)
        dt = time.perf_counter() - t0
        rows.append({**{k: p[k] for k in ("identity", "yaw", "light", "size", "variant")},
                     "fit_mm": 1e3 * similarity_rms(verts, truth), "mean_mm": 1e3 * similarity_rms(mean, truth),
                     "seconds": dt})
    return rows


def summarise(rows, label: str) -> float:
    ids = sorted({r["identity"] for r in rows})
    fit = np.array([np.median([r["fit_mm"] for r in rows if r["identity"] == i]) for i in ids])
    mean = np.array([np.median([r["mean_mm"] for r in rows if r["identity"] == i]) for i in ids])
    ratio = float(np.median(fit) / np.median(mean))
    print(f"{label}: {len(ids)} identities, {len(rows)} photos; median RMS fit {np.median(fit):.2f} mm, "
          f"mean face {np.median(mean):.2f} mm -> ratio {ratio:.2f}; fit beats the mean on "
          f"{int((fit < mean).sum())}/{len(ids)} identities")
    for key in ("variant", "light", "size"):
        for value in sorted({r[key] for r in rows}):
            sel = [r for r in rows if r[key] == value]
            print(f"    {key}={value}: {len(sel)} photos, median fit {np.median([r['fit_mm'] for r in sel]):.2f} mm"
                  f" / mean {np.median([r['mean_mm'] for r in sel]):.2f} mm")
    return ratio


def calibrate():
    """Render the calibration identities, detect, fit (no regressor), train and store the regressor."""
    from caristudy_common.errors import BadInput
    from generators.faces import default_face_set
    from generators.photo import detect_landmarks, fit_landmarks, landmark_model
    from generators.photo.calibrate import DATA_FILE, MirrorMaps, shape_features, train_shape_regressor
    from generators.photo.ridge import model_key

    t0 = time.perf_counter()
    face_set = default_face_set()
    model = landmark_model(face_set)
    maps = MirrorMaps.of(model)
    truths = held_out_identities(CALIBRATION_IDENTITIES, CALIBRATION_SEED)
    photos = render_photos(truths, face_set.faces, CALIBRATION_VIEWS, CALIBRATION_SEED, astronaut_texture())
    true_a, *_ = np.linalg.lstsq(model.basis, (truths - model.mean).reshape(len(truths), -1).T, rcond=None)
    x, y, g = [], [], []
    for p in photos:
        try:
            lm = detect_landmarks(p["image"])
        except BadInput as exc:      # a render the detector misses is left out (and said)
            print(f"  left out (identity {p['identity']}, {p['size']} px, yaw {p['yaw']:.0f}): {exc}")
            continue
        fit = fit_landmarks(lm, model, shape_regressor=None)
        x.append(shape_features(lm.points, lm.depth, fit.coefficients, model))
        y.append(true_a[:, p["identity"]])
        g.append(p["identity"])
        # and as the mirrored photo would give it (same identity group: same fold)
        x.append(shape_features(*maps.detection(lm.points, lm.depth, fit.coefficients, p["size"]), model))
        y.append(maps.coefficients(true_a[:, p["identity"]]))
        g.append(p["identity"])
    reg = train_shape_regressor(np.array(x), np.array(y), np.array(g), model.basis, model_key(model))
    reg.save(DATA_FILE)
    print(f"calibrated on {reg.n_train} samples (renders and their mirror images) of {reg.n_identities} identities in "
          f"{time.perf_counter() - t0:.0f} s: ridge weight {reg.alpha} (cross-validated vertex RMS "
          f"{1e3 * reg.cv_rms_m:.2f} mm) -> {DATA_FILE}")


def image_chunk(chunk: int, face_set, model, texture) -> dict:
    """Training samples of the image regressor from one chunk of identities (arrays per sample)."""
    from caristudy_common.errors import BadInput
    from generators.faces import load_face_model
    from generators.faces.sampling import identity_vertices, sample_identities
    from generators.photo import detect_landmarks, fit_landmarks
    from generators.photo.calibrate import default_regressor, predict_shape
    from generators.photo.image_regressor import aligned_crop

    fm = load_face_model()
    reg = default_regressor(model)
    seed = IMAGE_SEED + chunk
    truths = identity_vertices(sample_identities(fm, IMAGE_CHUNK_IDENTITIES, seed=seed), fm)
    true_a, *_ = np.linalg.lstsq(model.basis, (truths - model.mean).reshape(len(truths), -1).T, rcond=None)
    photos = render_photos(truths, face_set.faces, IMAGE_VIEWS, seed, texture,
                           random_lights=chunk >= IMAGE_RANDOM_LIGHT_FROM)
    keys = ("crop", "points", "depth", "width", "geo", "ridge", "true", "identity", "yaw", "fit_yaw",
            "size", "textured", "light", "light_xy", "rot")
    rec = {k: [] for k in keys}
    for p in photos:
        try:
            lm = detect_landmarks(p["image"])
        except BadInput as exc:
            print(f"  left out (chunk {chunk}, identity {p['identity']}): {exc}")
            continue
        geo = fit_landmarks(lm, model, shape_regressor=None)
        ridge = predict_shape(reg, lm.points, lm.depth, geo.coefficients, float(lm.image_size[1]), model)
        row = {"crop": aligned_crop(p["image"], lm.points), "points": lm.points, "depth": lm.depth,
               "width": lm.image_size[1], "geo": geo.coefficients, "ridge": ridge,
               "true": true_a[:, p["identity"]], "identity": chunk * IMAGE_CHUNK_IDENTITIES + p["identity"],
               "yaw": p["yaw"], "fit_yaw": geo.camera.angles_deg["yaw"], "size": p["size"],
               "textured": p["variant"] == "textured", "light": p["light"], "light_xy": p["light_xy"],
               "rot": geo.camera.rotation}
        for k in keys:
            rec[k].append(row[k])
    return {k: np.array(v) for k, v in rec.items()}


def train_image(cache: pathlib.Path, chunks: int = IMAGE_CHUNKS):
    """Render (or reuse from ``cache``) the image regressor's samples, train it, store it."""
    from generators.faces import default_face_set
    from generators.photo import landmark_model
    from generators.photo.calibrate import MirrorMaps
    from generators.photo.ridge import model_key
    from generators.photo.image_regressor import DATA_FILE, mask_crop, train_image_ridge

    t0 = time.perf_counter()
    face_set = default_face_set()
    model = landmark_model(face_set)
    cache.mkdir(parents=True, exist_ok=True)
    texture = None
    parts = []
    for c in range(chunks):
        path = cache / f"chunk{c:03d}.npz"
        if not path.exists():
            texture = astronaut_texture() if texture is None else texture
            np.savez_compressed(path, **image_chunk(c, face_set, model, texture))
        with np.load(path) as z:
            part = {k: z[k] for k in ("crop", "points", "ridge", "rot", "true", "identity")}
            if "light_xy" in z.files:
                part["light_xy"] = z["light_xy"]
            else:       # chunks cached before the light's direction was recorded: from its name
                part["light_xy"] = np.stack([light_direction(str(name)) for name in z["light"]])
        part["crop"] = np.stack([mask_crop(c, p) for c, p in zip(part["crop"], part["points"])])
        parts.append(part)
    data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    t1 = time.perf_counter()
    print(f"image regressor: {len(data['crop'])} renders of {len(np.unique(data['identity']))} identities "
          f"({t1 - t0:.0f} s to render or load)", flush=True)
    maps = MirrorMaps.of(model)
    reg = train_image_ridge(data["crop"], data["ridge"], data["rot"], data["true"], data["identity"], model.basis,
                            model.mean, maps.matrix, maps.offset, model_key(model),
                            lights=data["light_xy"])
    reg.save(DATA_FILE)
    print(f"image regressor trained in {time.perf_counter() - t1:.0f} s: ridge weight {reg.alpha}, cross-validated "
          f"vertex RMS (similarity removed) {reg.cv_rms_mm:.2f} mm against the landmark regressor's "
          f"{reg.base_cv_rms_mm:.2f} mm and the mean face's {reg.mean_cv_rms_mm:.2f} mm -> {DATA_FILE} "
          f"({DATA_FILE.stat().st_size / 1e6:.1f} MB)")


def tune(views: int):
    """Median ratio to the mean face and reprojection for each candidate prior weight of the refit
    (REGRESSOR_PRIOR for the landmarks' estimate, IMAGE_PRIOR for the image regressor's)."""
    from generators.faces import default_face_set
    from generators.photo import detect_landmarks, fit_landmarks, landmark_model

    face_set = default_face_set()
    model = landmark_model(face_set)
    truths = held_out_identities(TUNE_IDENTITIES, TUNE_SEED)
    photos = render_photos(truths, face_set.faces, views, TUNE_SEED, astronaut_texture())
    detected = [(p, detect_landmarks(p["image"])) for p in photos]
    mean = np.median([similarity_rms(face_set.stats.mean, truths[p["identity"]]) for p, _ in detected])
    for label, priors, with_image in (("regressor_prior", TUNE_PRIORS, False), ("image_prior", IMAGE_PRIORS, True)):
        for prior in priors:
            fits = [(p, fit_landmarks(lm, model, regressor_prior=prior, image=p["image"] if with_image else None))
                    for p, lm in detected]
            fit = np.median([similarity_rms(f.vertices, truths[p["identity"]]) for p, f in fits])
            reproj = np.median([f.reprojection_error_px for _, f in fits])
            print(f"tune: {label}={prior}: ratio {fit / mean:.3f}, median reprojection {reproj:.2f} px", flush=True)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--identities", type=int, default=20)
    parser.add_argument("--views", type=int, default=3, help="photos per identity")
    parser.add_argument("--seed", type=int, default=EVAL_SEED)
    parser.add_argument("--no-texture", action="store_true", help="plain-shaded renders only")
    parser.add_argument("--random-lights", action="store_true",
                        help="light each photo from a random direction (as the later training chunks are) "
                             "instead of the three LIGHTS: how the fit does under lights it was not tuned on")
    parser.add_argument("--calibrate", action="store_true",
                        help="rebuild generators/photo/data/shape_regressor.npz from renders of "
                             f"{CALIBRATION_IDENTITIES} other identities (seed {CALIBRATION_SEED}), then evaluate")
    parser.add_argument("--train-image", action="store_true",
                        help="render (or reuse from --cache) the image regressor's samples "
                             f"({IMAGE_CHUNKS} x {IMAGE_CHUNK_IDENTITIES} identities x {IMAGE_VIEWS} photos, seeds "
                             f"{IMAGE_SEED}+chunk), train it and store generators/photo/data/image_regressor.npz, "
                             "then evaluate")
    parser.add_argument("--cache", type=pathlib.Path, default=None,
                        help="folder of the image regressor's rendered samples (default: the user cache)")
    parser.add_argument("--tune", action="store_true",
                        help=f"scan the refit's prior weight on {TUNE_IDENTITIES} other identities (seed {TUNE_SEED})")
    args = parser.parse_args(argv)
    if args.calibrate:
        calibrate()
    if args.train_image:
        from caristudy_common.paths import cache_dir

        train_image(args.cache or cache_dir("photo_shape_image"))
    if args.tune:
        tune(args.views)

    from generators.faces import default_face_set
    from generators.photo import detect_landmarks, fit_landmarks, landmark_model

    face_set = default_face_set()
    model = landmark_model(face_set)
    truths = held_out_identities(args.identities, args.seed)
    texture = None if args.no_texture else astronaut_texture()
    photos = render_photos(truths, face_set.faces, args.views, args.seed, texture, random_lights=args.random_lights)
    mean = face_set.stats.mean
    for p in photos:          # one detection per photo, shared by the fits compared below
        p["landmarks"] = detect_landmarks(p["image"])

    fits = {"landmark fit, PCA prior only": lambda p: fit_landmarks(p["landmarks"], model, shape_regressor=None),
            "landmark fit + calibrated ridge regressor (the previous default)":
                lambda p: fit_landmarks(p["landmarks"], model, image_regressor=None),
            "landmark fit + ridge + image regressor (default)":
                lambda p: fit_landmarks(p["landmarks"], model, image=p["image"])}
    ratios = {}
    for label, fn in fits.items():
        rows = evaluate(photos, truths, mean, lambda p: fn(p).vertices)
        ratios[label] = summarise(rows, label)
    ratio = ratios["landmark fit + ridge + image regressor (default)"]
    print(f"median ratio to the mean face: {ratio:.2f} (target <= 0.5: {'met' if ratio <= 0.5 else 'NOT met'})")


if __name__ == "__main__":
    main()
