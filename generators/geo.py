"""The paper's rule-based, user-controlled method (section 3): curvature
exaggeration (gradient-PCA EDFM) followed by proportion exaggeration (kNN
into the caricature set), each weighted per region: 10 knobs (and
``curvature_gain``, not in the paper, 1 by default).

``geo1`` and ``geo2`` are the two presets of Table 1 used in the study.

The input is rigidly aligned onto the population mean (the statistics live in
that frame), edited and mapped back, so the method is equivariant under
rotations and translations.  The curvature module keeps the face set's fixed
vertices in place; the proportion module moves the whole face, borders
included (``c = s_hat + delta``, equation 1 of the paper).
"""
from __future__ import annotations

import hashlib
import weakref

import numpy as np

from caristudy_common.cache import atomic_savez, build_lock
from caristudy_common.paths import cache_dir
from generators import operators as op
from generators.alignment import in_frame
from generators.curvature_pca import (MAX_FACTOR, CurvatureModel, exaggerate_curvature,
                                      fit_curvature_model, graph_laplacian_solver,
                                      reconstruction_shifts)
from generators.faces import REGION_NAMES
from caristudy_common.params import Param
from caristudy_common.threads import one_blas_thread
from generators.proportion import DEFAULT_K, ProportionModel, fit_proportion_model

SUMMARY = "gradient-PCA curvature EDFM + kNN caricature proportions, 10 regional knobs (paper sec. 3)"
MODEL_VERSION = "5"           # bump when the fitted model changes
GEO_REGIONS = (*REGION_NAMES, "full")   # eyes, nose, mouth, rest, full face
MAX_PROPORTION = 3.0
# The regions' soft weights are smoothed (one implicit diffusion step of this
# length, relative to sqrt(face area): ~1.5 cm) before they mask the regional
# PCAs and kNN deformations: a regional deformation of a caricature (a big
# nose) otherwise leaves a step where the region's weight falls off.
REGION_SMOOTHING = 0.075
# The curvature knobs enter the paper's formula as they are, t' = t *
# max(gain * f * sigma, 1), with gain = 1 by default.  With Table 1's values
# this folds the eyelids, nostrils and lips of the built-in faces (geo2: 1.6-14 %
# of the area flipped): the built-in population is synthetic and low-rank
# (95 % of its standardized gradient variance in 74 components), so the
# components that f = 8 amplifies hold ~97 % of a study face's gradient
# deviation, which grows 3-6x.  docs/generators.md ("geo: why Table 1 folds
# this mesh") shows it and what was ruled out.  ``curvature_gain`` < 1 is an
# explicit, documented way to tame it.
MAX_CURVATURE = MAX_FACTOR    # largest curvature knob (the fit keeps sigma >= 1 / MAX_FACTOR)
DEFAULT_GAIN = 1.0

# Table 1 of the paper, exactly
PRESETS = {
    "geo1": {"curvature": {"eyes": 0.5, "nose": 0.0, "mouth": 0.0, "rest": 0.0, "full": 4.0},
             "proportion": {"eyes": 1.0, "nose": 0.5, "mouth": 0.75, "rest": 0.0, "full": 0.75}},
    "geo2": {"curvature": {"eyes": 0.0, "nose": 0.0, "mouth": 3.0, "rest": 2.0, "full": 8.0},
             "proportion": {"eyes": 0.0, "nose": 1.75, "mouth": 0.0, "rest": 0.0, "full": 0.0}},
}


def knob(module: str, region: str) -> str:
    """Parameter name of one knob, e.g. ``curvature_nose``."""
    return f"{module}_{region}"


def preset_values(name: str) -> dict:
    """A preset as flat parameter values ({'curvature_eyes': 0.5, ...})."""
    return {knob(m, r): v for m, table in PRESETS[name].items() for r, v in table.items()}


def geo_params(defaults: dict | None = None) -> tuple:
    """The 10 knobs, k and the curvature gain, with ``defaults`` overriding
    the zero defaults."""
    defaults = defaults or {}
    out = []
    for r in GEO_REGIONS:
        where = "the full face" if r == "full" else f"the {r} region"
        name = knob("curvature", r)
        out.append(Param(name, defaults.get(name, 0.0), 0.0, MAX_CURVATURE,
                         help=f"curvature (gradient-PCA EDFM) factor f for {where}: scores "
                              "t * max(f * sigma, 1); <= 1 has no effect"))
    for r in GEO_REGIONS:
        where = "the full face" if r == "full" else f"the {r} region"
        name = knob("proportion", r)
        out.append(Param(name, defaults.get(name, 0.0), 0.0, MAX_PROPORTION,
                         help=f"proportion (kNN caricature deformation) amount for {where}"))
    out.append(Param("k", defaults.get("k", DEFAULT_K), 1, None, kind=int,
                     help="neighbours of the kNN regressor (cosine metric)"))
    out.append(Param("curvature_gain", defaults.get("curvature_gain", DEFAULT_GAIN), 0.0, 1.0,
                     help="not in the paper, 1 = the paper's formula: every curvature knob f "
                          "acts as gain * f"))
    return tuple(out)


PARAMS = geo_params()


class GeoModel:
    """Everything fitted once per face set: gradient PCAs, kNN data, and the
    factorized reconstruction (shared by every face of the topology)."""

    def __init__(self, face_set, curvature: CurvatureModel, proportion: ProportionModel):
        self.mean = np.asarray(face_set.stats.mean, float)
        self.curvature = curvature
        self.proportion = proportion
        fixed = np.asarray(face_set.border, np.int64)
        self.solver = op.cached(
            ("edge-laplacian", face_set.topology_key, op.array_key(fixed)),
            lambda: graph_laplacian_solver(face_set.faces, face_set.n_vertices, fixed))
        self.shifts = reconstruction_shifts(curvature, self.solver)

    def caricaturize(self, vertices, params: dict) -> np.ndarray:
        gain = float(params.get("curvature_gain", DEFAULT_GAIN))
        curv = {r: gain * params[knob("curvature", r)] for r in GEO_REGIONS}
        prop = {r: params[knob("proportion", r)] for r in GEO_REGIONS}

        def edit(aligned):
            shaped = exaggerate_curvature(aligned, self.curvature, self.solver, curv, self.shifts)
            delta = self.proportion.deformation(aligned, prop, int(params["k"]))
            return shaped if delta is None else shaped + delta

        return in_frame(np.asarray(vertices, float), self.mean, edit)


def geo(vertices, faces=None, *, model: GeoModel, **params) -> np.ndarray:
    """The 10-knob caricature of ``vertices`` (n, 3) with a fitted ``model``;
    ``params`` are checked against :data:`PARAMS` (missing knobs are 0).
    ``faces`` is unused (the model fixes the topology)."""
    from caristudy_common.params import resolve

    return model.caricaturize(vertices, resolve("geo", PARAMS, params))


@one_blas_thread()  # the same bits on every machine (caristudy_common.threads)
def caricaturize(vertices, *, face_set, **params) -> np.ndarray:
    """The registry's entry point: the 10-knob caricature of ``vertices`` (n, 3,
    the face set's topology) with ``face_set``'s fitted model (missing knobs are 0)."""
    from caristudy_common.params import resolve

    return geo_model(face_set).caricaturize(vertices, resolve("geo", PARAMS, params))


_MODELS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def geo_model(face_set, *, progress: bool = True) -> GeoModel:
    """The fitted model of ``face_set``: from memory, the disk cache, or fitted
    (about a minute of CPU for the default set; the cache key is the content
    of the population, the caricature set and the regions)."""
    model = _MODELS.get(face_set)
    if model is not None:
        return model
    if face_set.caricatures is None:
        from caristudy_common.errors import BadInput
        raise BadInput("geo needs a caricature set in the face set's topology")
    smooth = smoothed_regions(face_set)
    vertex_w = {r: smooth[:, j] for j, r in enumerate(REGION_NAMES)}
    vertex_w["full"] = np.ones(face_set.n_vertices)
    face_w = {r: w[face_set.faces].mean(axis=1) for r, w in vertex_w.items()}
    car = face_set.caricatures.vertices
    path = cache_dir("generators") / f"geo_{_content_key(face_set)}.npz"
    with build_lock(path):  # a second process missing the same model waits for this one's file
        if path.exists():
            with np.load(path) as d:
                curvature = CurvatureModel.from_arrays(d)
                proportion = ProportionModel.from_arrays(d, face_set.stats.mean, face_set.stats.std, car)
        else:
            curvature = fit_curvature_model(face_set.vertices, face_set.faces, face_w, progress=progress)
            proportion = fit_proportion_model(face_set.vertices, car, vertex_w, face_set.stats.mean,
                                              face_set.stats.std)
            atomic_savez(path, {**curvature.arrays(), **proportion.arrays()})
    model = GeoModel(face_set, curvature, proportion)
    _MODELS[face_set] = model
    return model


def smoothed_regions(face_set) -> np.ndarray:
    """(n, 4) region weights after one diffusion step on the mean face (rows
    still sum to 1: the step preserves constants)."""
    import scipy.sparse as sp

    mean = face_set.stats.mean
    area = op.face_areas(mean, face_set.faces).sum()
    mass = sp.diags(op.vertex_areas(mean, face_set.faces))
    step = mass + (REGION_SMOOTHING ** 2 * area) * op.cotangent_laplacian(mean, face_set.faces)
    solver = op.ConstrainedSolver(step, [])
    w = solver.solve(mass @ face_set.regions, np.zeros((0, face_set.regions.shape[1])))
    w = np.clip(w, 0.0, None)
    return w / w.sum(axis=1, keepdims=True)


def _content_key(face_set) -> str:
    h = hashlib.blake2b(digest_size=10)
    for a in (face_set.vertices, face_set.caricatures.vertices, face_set.faces, face_set.regions):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(f"{MODEL_VERSION}-{MAX_FACTOR}-{REGION_SMOOTHING}".encode())
    return h.hexdigest()
