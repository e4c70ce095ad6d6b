"""The studio's state, without Flask: where faces come from, the caricatures and
quality flags it has computed (kept in small caches), and the offending
triangles behind the flags.  Which face a request means is
:mod:`stimuli.studio.identities`; the thresholds the page colours the flags
with are :mod:`stimuli.studio.limits`.

The identities and the face set the generators use are chosen exactly as
``caristudy stimuli build`` chooses them (``stimuli/build.py``), so that a
mesh tuned here is the mesh the build makes from the saved preset:

- built-in faces: identity ``i`` of ``study_faces(n=count, seed=seed)`` (the
  sample depends on both: the 4 female / 8 male split is drawn for ``count``);
- ``--faces DIR``: the folder's meshes in name order; the generators get the
  face set the build's own rule picks (``stimuli.build``: the built-in one, or
  the folder when its topology differs, or ``--population`` /
  ``--caricatures`` when given);
- a method that takes a ``seed`` (deep) gets ``build seed + identity index``
  unless the seed is set explicitly.
"""
from __future__ import annotations

import hashlib
import json
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import generators
from caristudy_common.cache import LRUCache
from caristudy_common.contract import ORIGINAL
from caristudy_common.errors import BadInput
from caristudy_common.jsonable import jsonable
from stimuli.studio.identities import (BUILTIN, DEFAULT_COUNT, FOLDER, MAX_COUNT, UPLOAD, IdentityRef,
                                       folder_option, parse_int)

MAX_UPLOADS = 16
MAX_CACHED_IDENTITIES = 1200  # built-in identities kept in memory over all samples
RESULT_CACHE_SIZE = 96       # caricatures kept (about 180 kB each)
FLAGS_CACHE_SIZE = 64


@dataclass
class Result:
    """One generated mesh and how it was made."""

    vertices: np.ndarray
    given: dict           # parameters passed to caricaturize (what a preset saves, plus auto seed)
    values: dict          # all resolved values (defaults filled in)
    seconds: float
    auto_seed: bool = False


class Studio:
    """The studio's state: where faces come from, and the caches.

    Parameters
    ----------
    faces : folder of OBJ/PLY meshes in one topology (None: built-in identities)
    population, caricatures : folders for the generators' face set (see the module docstring)
    seed : build seed (identity sampling; stochastic methods get seed + index)
    count : number of identities of the built-in sample
    """

    def __init__(self, faces=None, population=None, caricatures=None, seed: int = 0,
                 count: int = DEFAULT_COUNT):
        self.faces_dir = folder_option(faces, "--faces")
        self.population_dir = folder_option(population, "--population")
        self.caricatures_dir = folder_option(caricatures, "--caricatures")
        if self.caricatures_dir is not None and self.population_dir is None and self.faces_dir is None:
            raise BadInput("--caricatures needs --population too (the face set it belongs to)")
        self.seed = parse_int({"seed": seed}, "seed", 0, 0)
        self.count = parse_int({"count": count}, "count", DEFAULT_COUNT, 1, MAX_COUNT)
        self._lock = threading.RLock()        # generators build lazy caches: one call at a time
        self._flags_lock = threading.Lock()   # flags are slow: never in front of a mesh
        self._inputs: dict = {}
        self._folder_set = None
        self._generator_set = "unset"
        self._uploads: dict = OrderedDict()
        self._upload_colors: dict = {}   # upload name -> (n, 3) float sRGB of a face fitted to a photo
        self._results = LRUCache(RESULT_CACHE_SIZE)
        self._flags = LRUCache(FLAGS_CACHE_SIZE)
        self._normals = LRUCache(FLAGS_CACHE_SIZE)   # face normals of the originals
        self._topologies: dict = {}

    # -- faces ---------------------------------------------------------------

    @property
    def source(self) -> str:
        return FOLDER if self.faces_dir is not None else BUILTIN

    def _folder_faces(self):
        if self._folder_set is None:
            from generators.faces import FaceSet

            self._folder_set = FaceSet.from_folder(self.faces_dir)
        return self._folder_set

    def generator_face_set(self):
        """The face set the generators get (None = their built-in default), as the build picks it."""
        if self._generator_set == "unset":
            with self._lock:
                if self._generator_set == "unset":
                    self._generator_set = self._pick_generator_set()
        return self._generator_set

    def _pick_generator_set(self):
        """The build's own rule (``stimuli.build``), so that the two never disagree."""
        from generators.faces import FaceSet, load_face_model
        from stimuli import build as build_module
        from stimuli.config import config_from_dict

        table = {key: str(folder) for key, folder in (("faces", self.faces_dir),
                                                      ("population", self.population_dir),
                                                      ("caricatures", self.caricatures_dir)) if folder}
        config = config_from_dict(table, where="studio")
        if self.faces_dir is not None:
            fs = self._folder_faces()
            triangles, n_vertices = fs.faces, fs.n_vertices
        else:
            triangles = load_face_model().faces
            n_vertices = int(triangles.max()) + 1
        spec, _ = build_module._population_spec(config, np.asarray(triangles), n_vertices)
        if spec is None:
            return None
        return FaceSet.from_folder(spec["population"], caricatures=spec.get("caricatures"))

    def quality_face_set(self):
        fs = self.generator_face_set()
        if fs is None:
            from generators.faces import default_face_set
            fs = default_face_set()
        return fs

    def parse_identity(self, data) -> IdentityRef:
        """An :class:`IdentityRef` from the page's JSON (BadInput names the bad field)."""
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise BadInput(f"identity must be an object, got {data!r}")
        kind = data.get("kind", self.source)
        if kind == UPLOAD:
            name = str(data.get("name", ""))
            if name not in self._uploads:
                raise BadInput(f"no uploaded mesh named {name!r} (upload it first)")
            return IdentityRef(UPLOAD, name=name)
        if kind == FOLDER:
            if self.faces_dir is None:
                raise BadInput("this studio has no --faces folder")
            n = len(self._folder_faces())
            return IdentityRef(FOLDER, index=parse_int(data, "index", 0, 0, n - 1))
        if kind != BUILTIN:
            raise BadInput(f"identity kind must be builtin, folder or upload, got {kind!r}")
        count = parse_int(data, "count", self.count, 1, MAX_COUNT)
        return IdentityRef(BUILTIN, seed=parse_int(data, "seed", self.seed, 0),
                           count=count, index=parse_int(data, "index", 0, 0, count - 1))

    def _builtin_inputs(self, seed: int, count: int):
        key = (seed, count)
        with self._lock:   # request threads share the samples
            if key not in self._inputs:
                from generators.faces import load_face_model, study_faces

                names, vertices, _ = study_faces(n=count, seed=seed)
                # keep a few samples, not hundreds of MB: a 1,000-identity sample is 180 MB
                while self._inputs and sum(k[1] for k in self._inputs) + count > MAX_CACHED_IDENTITIES:
                    self._inputs.pop(next(iter(self._inputs)))
                self._inputs[key] = (list(names), np.asarray(vertices, np.float64),
                                     np.asarray(load_face_model().faces, np.int64))
            return self._inputs[key]

    def identities(self, seed: int | None = None, count: int | None = None) -> list:
        """``[{"identity": {...}, "name", "label"}]`` of the current face source."""
        if self.source == FOLDER:
            fs = self._folder_faces()
            listed = [{"identity": IdentityRef(FOLDER, index=i).as_dict(), "name": f"id{i + 1:02d}",
                       "label": f"id{i + 1:02d} ({n})"} for i, n in enumerate(fs.names)]
        else:
            ref = self.parse_identity({"kind": BUILTIN, "seed": self.seed if seed is None else seed,
                                       "count": self.count if count is None else count})
            names, _, _ = self._builtin_inputs(ref.seed, ref.count)
            listed = [{"identity": IdentityRef(BUILTIN, i, ref.seed, ref.count).as_dict(), "name": n,
                       "label": f"{n} (seed {ref.seed}, {ref.count} identities)"}
                      for i, n in enumerate(names)]
        listed += [{"identity": IdentityRef(UPLOAD, name=n).as_dict(), "name": n,
                    "label": f"{n} ({'from a photo' if n in self._upload_colors else 'uploaded'})",
                    "textured": n in self._upload_colors} for n in self._uploads]
        return listed

    def original(self, ref: IdentityRef):
        """``(vertices (n, 3) float64, faces (f, 3) int64)`` of an identity."""
        if ref.kind == BUILTIN:
            _, vertices, faces = self._builtin_inputs(ref.seed, ref.count)
            return vertices[ref.index], faces
        if ref.kind == FOLDER:
            fs = self._folder_faces()
            return np.asarray(fs.vertices[ref.index], np.float64), np.asarray(fs.faces, np.int64)
        return self._uploads[ref.name]

    def add_upload(self, filename: str, data: bytes) -> IdentityRef:
        """Read an uploaded OBJ/PLY mesh (kept in memory); BadInput names the problem."""
        import tempfile

        from generators.faces import read_mesh
        from generators.faces.faceset import validate_mesh

        suffix = Path(filename or "").suffix.lower()
        if suffix not in (".ply", ".obj"):
            raise BadInput(f"{filename!r}: upload a .ply or .obj mesh")
        stem = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in Path(filename).stem)[:40] or "mesh"
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / f"upload{suffix}"
            path.write_bytes(data)
            vertices, faces = read_mesh(path)
        validate_mesh(vertices, faces, filename)
        return self._store_upload(stem, vertices, faces)

    def _store_upload(self, stem: str, vertices, faces, colors=None) -> IdentityRef:
        with self._lock:
            name = stem
            k = 2
            while name in self._uploads:
                name, k = f"{stem}-{k}", k + 1
            self._uploads[name] = (np.asarray(vertices, np.float64), np.asarray(faces, np.int64))
            if colors is not None:
                self._upload_colors[name] = np.asarray(colors, np.float64)
            while len(self._uploads) > MAX_UPLOADS:
                old, _ = self._uploads.popitem(last=False)
                self._upload_colors.pop(old, None)
        return IdentityRef(UPLOAD, name=name)

    def add_photo(self, filename: str, data: bytes, texture_style: str = "natural") -> tuple:
        """Fit a textured face of the built-in face set to an uploaded portrait.

        Returns ``(IdentityRef, summary dict)``; BadInput names the problem (not
        an image, no face, several faces, a face too small, MediaPipe missing).
        """
        import io

        from PIL import Image, ImageOps, UnidentifiedImageError

        from generators.photo import face_from_photo

        if self.faces_dir is not None:
            raise BadInput("photos are fitted in the built-in face set; this studio shows a --faces folder")
        label = filename or "photo"
        try:
            with Image.open(io.BytesIO(data)) as im:
                image = np.asarray(ImageOps.exif_transpose(im).convert("RGB"))
        except (UnidentifiedImageError, OSError) as exc:
            raise BadInput(f"{label}: not a readable image ({exc})") from None
        face = face_from_photo(image, texture_style=texture_style, name=label)
        face_summary = face.summary()
        face_summary.pop("coefficients", None)
        stem = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in Path(label).stem)[:40] or "photo"
        ref = self._store_upload(f"photo-{stem}", face.vertices, face.faces, face.colors)
        return ref, face_summary

    def colors(self, ref: IdentityRef):
        """(n, 3) sRGB colours of a face fitted to a photo, or None."""
        return self._upload_colors.get(ref.name) if ref.kind == UPLOAD else None

    # -- topology ------------------------------------------------------------

    def topology_key(self, faces) -> str:
        from generators.faces.faceset import topology_key

        f = np.asarray(faces, np.int64)
        key = topology_key(f, int(f.max()) + 1)
        if key not in self._topologies:
            self._topologies[key] = f
        return key

    def topology(self, key: str) -> dict:
        """Triangles of a topology the page was told about, with fixed vertices and regions
        when it is the generator face set's."""
        if key not in self._topologies:
            raise BadInput(f"unknown topology {key!r}")
        faces = self._topologies[key]
        fs = self.quality_face_set()
        if np.array_equal(faces, fs.faces):
            border, regions = np.asarray(fs.border, np.int64), np.asarray(fs.regions, np.float64)
        else:
            from generators import operators as op
            border, regions = op.boundary_vertices(faces), None
        return {"faces": faces, "border": border, "regions": regions}

    # -- caricatures -----------------------------------------------------------

    def methods(self) -> list:
        """What the page needs to build its knobs, one dict per method: the
        built-ins, then the installed entry points (group ``caristudy.methods``)."""
        out = []
        for m, row in generators.available_methods().items():
            entry = {"id": m, "summary": "", "study": m in generators.STUDY_METHODS,
                     "label": row.display_label, "source": row.source,
                     "presets": {}, "params": [], "error": None}
            try:
                entry["summary"] = row.summary
                entry["params"] = [_param_dict(p) for p in generators.method_params(m)]
                entry["presets"] = {p: generators.preset_values(m, p) for p in generators.method_presets(m)}
            except BadInput as exc:
                entry["error"] = str(exc)
            out.append(entry)
        return out

    def given_params(self, ref: IdentityRef, method: str, params) -> tuple:
        """Parameters for caricaturize: the page's values (blank = default), the
        build's automatic seed, validated; returns (given, resolved, auto_seed)."""
        from stimuli.methods import takes_seed

        if params is None:
            params = {}
        if not isinstance(params, dict):
            raise BadInput(f"params must be an object of name: value, got {params!r}")
        given = {str(k): v for k, v in params.items() if v is not None and v != ""}
        auto = False
        if "seed" not in given and takes_seed(method):
            given["seed"] = self.seed + (ref.index if ref.kind != UPLOAD else 0)
            auto = True
        values = generators.resolve_params(method, given)
        # numbers as their declared kind, so that the cache key, the page and a
        # saved preset all see the value caricaturize gets
        given = {k: values[k] for k in given}
        return given, values, auto

    def parse_expression(self, data):
        """``(name, strength)`` of an expression preview, or None for none / neutral / 0."""
        if data in (None, {}, ""):
            return None
        if not isinstance(data, dict):
            raise BadInput(f"expression must be an object {{name, strength}}, got {data!r}")
        from generators.expressions import NEUTRAL, canonical_expression, check_strength

        name = canonical_expression(data.get("name", NEUTRAL))
        strength = check_strength(data.get("strength", 1.0))
        return None if name == NEUTRAL or strength == 0 else (name, strength)

    def caricature(self, ref: IdentityRef, method: str, params=None, expression=None) -> Result:
        """The caricature of ``ref`` by ``method`` (cached); BadInput for bad parameters.

        ``expression`` = ``(name, strength)`` gives the result that expression
        afterwards (``generators.expressions.express``, a preview: the
        stimulus build has no expression setting).
        """

        if expression is not None:
            plain = self.caricature(ref, method, params)
            key = (ref.key, method, _canonical(plain.values), expression)
            hit = self._results.get(key)
            if hit is None:
                from generators.expressions import express

                start = time.perf_counter()
                with self._lock:
                    out = express(plain.vertices, expression[0], expression[1],
                                  face_set=self.generator_face_set())
                hit = Result(np.asarray(out, np.float64), plain.given, plain.values,
                             plain.seconds + time.perf_counter() - start, plain.auto_seed)
                self._results.put(key, hit)
            return hit
        if method == ORIGINAL:
            vertices, _ = self.original(ref)
            return Result(vertices, {}, {}, 0.0)
        generators.lookup(method)   # BadInput naming the known methods for an unknown one
        given, values, auto = self.given_params(ref, method, params)
        key = (ref.key, method, _canonical(values))
        hit = self._results.get(key)
        if hit is not None:
            return Result(hit.vertices, dict(given), dict(values), 0.0, auto)
        vertices, faces = self.original(ref)
        face_set = self.generator_face_set()
        start = time.perf_counter()
        with self._lock:
            extra = {"faces": faces} if ref.kind == UPLOAD else {}
            out = generators.caricaturize(method, vertices, face_set=face_set, **extra, **given)
        out = np.asarray(out, dtype=np.float64)
        if out.shape != vertices.shape or not np.isfinite(out).all():
            raise RuntimeError(f"{method} returned an array of shape {out.shape}"
                               f"{' with non-finite values' if out.shape == vertices.shape else ''}")
        result = Result(out, given, values, time.perf_counter() - start, auto)
        self._results.put(key, result)
        return result

    def expect_fixed(self, method: str, values: dict) -> bool:
        from generators import keeps_fixed_vertices

        return method != ORIGINAL and bool(keeps_fixed_vertices(method, values))

    def fixed_vertices(self, ref: IdentityRef) -> np.ndarray:
        _, faces = self.original(ref)
        fs = self.quality_face_set()
        if np.array_equal(faces, fs.faces):
            return np.asarray(fs.border, np.int64)
        from generators import operators as op
        return op.boundary_vertices(faces)

    def fast_flags(self, ref: IdentityRef, method: str, result: Result) -> dict:
        """The cheap flags, sent with every mesh: flipped triangles and moved
        fixed vertices, with their indices (a few milliseconds)."""
        from generators import operators as op
        from generators.quality import FIXED_TOLERANCE

        original, faces = self.original(ref)
        cached = self._normals.get(ref.key)
        if cached is None:
            cached = op.face_normals_areas(original, faces)
            self._normals.put(ref.key, cached)
        n0, a0 = cached
        n1, _ = op.face_normals_areas(result.vertices, faces)
        flipped = np.flatnonzero(np.einsum("ij,ij->i", n0, n1) < 0)
        fixed = self.fixed_vertices(ref)
        move = np.linalg.norm(result.vertices[fixed] - original[fixed], axis=1) if fixed.size else np.zeros(0)
        return {"flipped": flipped, "flipped_area_fraction": float(a0[flipped].sum() / a0.sum()),
                "moved_fixed": fixed[move > FIXED_TOLERANCE],
                "fixed_vertex_movement": float(move.max()) if move.size else 0.0,
                "expect_fixed": self.expect_fixed(method, result.values),
                "n_triangles": int(len(faces))}

    def flags(self, ref: IdentityRef, method: str, params=None, expression=None) -> dict:
        """The full quality flags (``generators.quality_flags``) of one result, with
        the offending triangles: ``flipped``, ``self_intersecting`` (triangle
        indices), ``moved_fixed`` (vertex indices).  Slow (self-intersection
        search): the page asks for them after the mesh."""
        from generators.quality import self_intersecting_pairs

        result = self.caricature(ref, method, params, expression)
        key = (ref.key, method, _canonical(result.values), expression)
        hit = self._flags.get(key)
        if hit is not None:
            return hit
        original, faces = self.original(ref)
        fs = self.quality_face_set()
        extra = {} if np.array_equal(faces, fs.faces) else {"faces": faces}
        start = time.perf_counter()
        with self._flags_lock:
            flags = generators.quality_flags(original, result.vertices, face_set=fs,
                                             expect_fixed=self.expect_fixed(method, result.values), **extra)
            pairs = self_intersecting_pairs(result.vertices, faces)
        fast = self.fast_flags(ref, method, result)
        out = jsonable(flags)
        out.update({"flipped": fast["flipped"].tolist(), "moved_fixed": fast["moved_fixed"].tolist(),
                    "self_intersecting": np.unique(np.asarray(pairs, np.int64)).tolist(),
                    "expect_fixed": fast["expect_fixed"], "seconds": time.perf_counter() - start})
        self._flags.put(key, out)
        return out

    def warm_up(self, methods=None) -> dict:
        """Load the face set and build every method's model once (first calls
        take seconds); returns {method: error or None}."""

        ref = self.parse_identity({"kind": self.source})
        report = {}
        for m in methods or generators.METHODS:
            try:
                self.caricature(ref, m, {})
                report[m] = None
            except BadInput as exc:
                report[m] = str(exc)
        return report


def _canonical(values: dict) -> str:
    return json.dumps(jsonable(values), sort_keys=True, default=str)


def _param_dict(p) -> dict:
    kind = p.kind.__name__ if isinstance(p.kind, type) else str(p.kind)
    default = p.default if isinstance(p.default, (int, float, str, bool)) or p.default is None else str(p.default)
    return {"name": p.name, "default": default, "low": p.low, "high": p.high, "kind": kind,
            "help": p.help, "choices": list(p.choices) if p.choices is not None else None}


def digest(vertices) -> str:
    """Short hash of a float64 mesh (what the page shows as the result's id)."""
    return hashlib.sha256(np.ascontiguousarray(vertices, np.float64).tobytes()).hexdigest()[:16]
