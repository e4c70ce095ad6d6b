"""Building a blinded stimulus set: caricatures of N identities x methods, rendered.

Steps (``build_set``):

1. the identities (built-in study faces or a user folder) and, per identity
   and method, a *generation key* (input mesh, method, parameters, seed, face
   set, generator code);
2. meshes whose key matches the previous build's manifest are reused, the
   others are generated in the worker pool;
3. once every mesh of an identity is there, its framing is fitted over all of
   them (an original and its caricatures share scale and centre, a grown
   caricature is never cropped) and each image gets a *render key* (mesh,
   framing, render settings, render code); images whose key matches are
   reused, the others are rendered by the workers under blinded names;
4. ``manifest.csv``, ``methods.json`` (each method's id, label, source and
   parameters), the meshes (PLY), ``contact_sheet.png`` (rows identities,
   columns methods, for the experimenter) and ``build.json``.

A method may be a generator (built-in, entry point, a study file's
``callable`` or ``base`` variant) or an external source: a folder of meshes
(one per identity, treated as generated meshes from step 3 on: the same
framing, texture, camera, lighting and cartoonization as the identity's
other images, and quality flags) or of pre-rendered images (converted to the
set's size and format, see :mod:`stimuli.external`).

A cell that fails, or whose result trips the quality flags, is kept in the
manifest (``status`` failed / flagged) and listed in the report.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import multiprocessing
import os
import secrets
import shutil
import signal
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from caristudy_common.errors import BadInput
from caristudy_common.paths import cache_dir, writable_folder
from stimuli import external as ext
from stimuli import manifest as mf
from stimuli import worker
from stimuli.config import BuildConfig
from stimuli.methods import METHODS_FILE, METHODS_FORMAT, ORIGINAL, generator_row, resolve_params, takes_seed
from stimuli.render import Framing

BUILD_INFO = "build.json"
CONTACT_SHEET = "contact_sheet.png"
CONTACT_CELL = 256
DEFAULT_MAX_WORKERS = 4
_PACKAGE_ROOT = Path(__file__).resolve().parent.parent


@dataclass(eq=False)
class Cell:
    """One (identity, method) of the set and what the build learnt about it."""

    identity: str
    method: str
    index: int
    source: str
    params: dict = field(default_factory=dict)
    seed: int | None = None
    generation_key: str = ""
    vertices: np.ndarray | None = None
    quality: dict = field(default_factory=dict)
    status: str = mf.OK
    error: str = ""
    error_kind: str = ""
    mesh_file: str = ""
    mesh_sha256: str = ""
    framing: Framing | None = None
    render_key: str = ""
    image_id: str = ""
    file: str = ""
    image_sha256: str = ""
    generated: bool = False
    rendered: bool = False
    awaiting: bool = False  # its mesh is still to be generated in this build

    def row(self, code_version: str, render_settings: dict) -> dict:
        return {"image_id": self.image_id, "identity": self.identity, "method": self.method,
                "file": self.file, "params": self.params, "seed": "" if self.seed is None else self.seed,
                "status": self.status, "quality": self.quality, "mesh_file": self.mesh_file,
                "mesh_sha256": self.mesh_sha256, "image_sha256": self.image_sha256,
                "code_version": code_version, "render_settings": render_settings,
                "framing": self.framing.as_dict() if self.framing else "", "source": self.source,
                "error": self.error, "generation_key": self.generation_key,
                "render_key": self.render_key}


@dataclass
class BuildReport:
    """What a build did (``summary()`` is what the command prints)."""

    out: Path
    cells: list
    seconds: float
    code_version: str
    workers: int
    face_set: str = "built-in"  # the face set the generators used
    phase_seconds: dict = field(default_factory=dict)  # worker seconds per step, summed over tasks
    warnings: list = field(default_factory=list)  # e.g. pre-rendered images that cannot match the others

    @property
    def failures(self) -> list:
        return [c for c in self.cells if c.status == mf.FAILED]

    @property
    def flagged(self) -> list:
        return [c for c in self.cells if c.status == mf.FLAGGED]

    @property
    def generated(self) -> int:
        return sum(c.generated for c in self.cells)

    @property
    def rendered(self) -> int:
        return sum(c.rendered for c in self.cells)

    def summary(self) -> list:
        """Lines for the end of the build: counts, then every failure and flag, grouped by method."""
        n_ident = len({c.identity for c in self.cells})
        n_meth = len({c.method for c in self.cells})
        images = sum(1 for c in self.cells if c.file)
        lines = [f"stimulus set {self.out}: {images} images ({n_ident} identities x {n_meth} "
                 f"methods incl. original); generated {self.generated}, rendered {self.rendered}, "
                 f"reused {images - self.rendered}; {self.seconds:.1f} s with {self.workers} worker(s)"]
        if self.phase_seconds:
            wall = {k: v for k, v in self.phase_seconds.items() if not k.endswith("_cpu")}
            lines.append("worker time (summed over tasks): " + ", ".join(
                f"{k} {v:.1f} s (CPU {self.phase_seconds.get(k + '_cpu', 0.0):.1f} s)"
                for k, v in wall.items()))
        by_reason: dict = {}
        for c in self.failures:
            by_reason.setdefault((c.method, c.error), []).append(c.identity)
        for (method, reason), idents in by_reason.items():
            lines.append(f"NOT PRODUCED: {method} for {_count(idents)} ({_id_range(idents)}): {reason}")
        by_method: dict = {}
        for c in self.flagged:
            by_method.setdefault(c.method, []).append(c)
        for method, flagged in by_method.items():
            idents = [c.identity for c in flagged]
            lines.append(f"FLAGGED (quality flags tripped): {method} for {_count(idents)} "
                         f"({_id_range(idents)}); {flagged[0].identity}: {mf.flag_summary(flagged[0].quality)}")
        lines += [f"WARNING: {w}" for w in self.warnings]
        return lines


def build_set(config: BuildConfig, out, *, workers: int | None = None, progress: bool = True) -> BuildReport:
    """Build (or update) the stimulus set of ``config`` in folder ``out``.

    Parameters
    ----------
    config : BuildConfig
    out : output folder (created; must be writable)
    workers : worker processes (default: the CPU count, at most 4); 1 runs in this process
    progress : show a tqdm progress bar

    Returns
    -------
    BuildReport; failures and flags are in it, never raised (see ``--strict``).

    Raises
    ------
    BadInput for an unwritable folder or unreadable face meshes.  An exception
    raised while the workers run (a worker's death, or KeyboardInterrupt /
    a stop signal turned into an exception by the caller) ends the workers
    before it propagates: none outlives the build.
    """
    from tqdm import tqdm

    start = time.perf_counter()
    out = writable_folder(out)
    workers = workers or min(os.cpu_count() or 1, DEFAULT_MAX_WORKERS)
    if workers < 1:
        raise BadInput(f"--workers must be at least 1, got {workers}")
    inputs = _read_inputs(config, out)
    cells = _plan(config, inputs.names, inputs.vertices, inputs.sources, inputs.versions,
                  inputs.face_set_key, inputs.external)
    pool = _Pool(workers, worker.init, (inputs.triangles, config.render, inputs.face_set_spec, inputs.salt,
                                        str(out / mf.IMAGES_DIR), config.method_rows))
    schedule = _Schedule(config, out, inputs, cells, pool)
    bar = tqdm(total=len(schedule.to_generate) + len(cells), desc="stimuli", unit="task",
               disable=not progress, leave=False)
    try:
        schedule.run(bar)
    except BrokenProcessPool as exc:
        raise RuntimeError(f"a build worker died ({exc}); rerun the build, finished images are kept") from None
    except BaseException:
        pool.terminate()  # interrupted: the workers end now, not after their tasks
        raise
    finally:
        bar.close()
        pool.shutdown()
    return _write_outputs(config, out, inputs, cells, schedule, pool, start)


@dataclass
class _Inputs:
    """What a build reads before it plans: the identities, external sources, the
    previous build's manifest, the set's salt and the code versions."""

    names: list
    vertices: np.ndarray
    triangles: np.ndarray
    sources: list
    looks: list
    face_set_spec: dict | None
    face_set_key: str
    external: dict
    warnings: list
    versions: dict
    previous: dict
    salt: str


def _read_inputs(config: BuildConfig, out: Path) -> _Inputs:
    """Read and check everything the build starts from (before any generation)."""
    names, inputs, triangles, sources, looks, face_set_spec, face_set_key, stems = _identities(config)
    # external sources are read (and checked) before anything is generated
    external, warnings = _external_inputs(config, names, stems, triangles)
    if config.render.eyes and config.render.style == "shaded":
        _check_eye_openings(inputs[0], triangles, config.source)
    versions = code_versions()
    previous = _previous_rows(out)
    salt = _salt(out)
    for sub in (mf.IMAGES_DIR, mf.MESHES_DIR):
        (out / sub).mkdir(exist_ok=True)
    return _Inputs(names, inputs, triangles, sources, looks, face_set_spec, face_set_key, external,
                   warnings, versions, previous, salt)


class _Schedule:
    """The build's tasks in flight and what waits on them.

    Meshes are generated method by method, a method's first caricature alone
    (``warming``): it fills the generators' disk caches (a cold geo model takes
    minutes), which every later task of the method, in any worker, then reads
    instead of fitting the same model again; the rest of the method
    (``queues``) follows at once.  An identity (``waiting``) is framed and
    rendered once none of its meshes is still awaited.  ``pending`` maps each
    future to its kind (``"gen"`` / ``"render"``) and cell.
    """

    def __init__(self, config: BuildConfig, out: Path, inputs: _Inputs, cells: list, pool: "_Pool"):
        self.config, self.out, self.inputs, self.cells, self.pool = config, out, inputs, cells, pool
        self.render_dict = config.render.as_dict()
        self.color_keys = [_look_key(look) for look in inputs.looks]
        self.by_identity: dict = {}
        for c in cells:
            self.by_identity.setdefault(c.identity, []).append(c)
        self.pending: dict = {}
        self.phase_seconds: dict = {}
        self.queues: dict = {}
        self.warming: list = []
        self.waiting = set(self.by_identity)
        self.to_generate = self._reuse_or_queue()

    def _reuse_or_queue(self) -> list:
        """Store the originals, reuse the meshes whose key matches, queue the others."""
        inputs, to_generate = self.inputs, []
        for c in self.cells:
            if c.status == mf.FAILED or _is_images(self.config, c.method):
                continue
            if c.method == ORIGINAL:
                c.vertices = inputs.vertices[c.index]
                _store_mesh(self.out, c, inputs.salt, inputs.triangles, inputs.previous)
                continue
            if not _reuse_mesh(self.out, c, inputs.previous.get((c.identity, c.method))):
                to_generate.append(c)
        for c in to_generate:
            c.awaiting = True
            self.queues.setdefault(c.method, []).append(c)
        return to_generate

    def run(self, bar) -> None:
        """Submit, collect and submit again until no task is pending."""
        self.bar = bar
        self.release_generation()
        self.schedule_ready()
        while self.pending:
            done, _ = wait(list(self.pending), return_when=FIRST_COMPLETED)
            for fut in done:
                kind, c = self.pending.pop(fut)
                result = fut.result()
                bar.update(1)
                for phase, sec in result.get("seconds", {}).items():
                    self.phase_seconds[phase] = self.phase_seconds.get(phase, 0.0) + sec
                if kind == "gen":
                    self.generated(c, result)
                else:
                    c.rendered = True
                    c.image_id, c.file, c.image_sha256 = (result["image_id"], result["file"],
                                                          result["image_sha256"])
            self.schedule_ready()

    def submit_generation(self, c: Cell) -> None:
        """One cell's mesh to the pool: a generator's task, or an external mesh's flags."""
        inputs = self.inputs
        if c.method in self.config.externals:   # an external mesh: only its quality flags to compute
            task = self.pool.submit(worker.external_mesh, c.method, inputs.vertices[c.index],
                                    inputs.external[(c.identity, c.method)]["vertices"])
        else:
            task = self.pool.submit(worker.generate, c.method, inputs.vertices[c.index], dict(c.params))
        self.pending[task] = ("gen", c)

    def release_generation(self, finished: Cell | None = None) -> None:
        """After a method's first cell, submit the rest of it; start the next method's first."""
        if finished is not None and self.warming == [finished.method]:
            self.warming.clear()
            for c in self.queues.pop(finished.method):
                self.submit_generation(c)
        if not self.warming:
            method = next((m for m, q in self.queues.items() if q), None)
            if method is not None:
                self.warming.append(method)
                self.submit_generation(self.queues[method].pop(0))

    def generated(self, c: Cell, result: dict) -> None:
        """A generation task came back: record the mesh (or the failure) and store it."""
        c.generated, c.awaiting = True, False
        self.release_generation(c)
        if result["error"]:
            c.status, c.error, c.error_kind = mf.FAILED, result["error"], result["error_kind"]
        else:
            c.vertices, c.quality = result["vertices"], result["quality"]
            c.status = mf.OK if c.quality.get("ok", True) else mf.FLAGGED
            _store_mesh(self.out, c, self.inputs.salt, self.inputs.triangles, self.inputs.previous)

    def schedule_ready(self) -> None:
        """Frame and render (or reuse) every identity none of whose meshes is awaited."""
        for ident in sorted(self.waiting):
            group = self.by_identity[ident]
            if any(c.awaiting for c in group):
                continue
            self.waiting.discard(ident)
            self._place_images(group)
            usable = [c for c in group if c.status != mf.FAILED and c.vertices is not None]
            if usable:
                self._render_group(group, Framing.of(*(c.vertices for c in usable),
                                                     yaw=self.config.render.yaw))

    def _place_images(self, group: list) -> None:
        """The identity's pre-rendered images (``[method.<id>] images``), converted."""
        inputs = self.inputs
        for c in group:
            if _is_images(self.config, c.method):
                _place_image(self.out, c, inputs.external[(c.identity, c.method)], self.config.render,
                             inputs.salt, inputs.previous.get((c.identity, c.method)))
                self.bar.update(1)

    def _render_group(self, group: list, framing: Framing) -> None:
        """Give each mesh of the identity the shared framing and its render key; reuse or render."""
        inputs = self.inputs
        for c in group:
            if _is_images(self.config, c.method):
                continue
            if c.status == mf.FAILED:
                self.bar.update(1)
                continue
            c.framing = framing
            c.render_key = _key({"mesh": c.mesh_sha256, "framing": framing.as_dict(),
                                 "render": self.render_dict, "code": inputs.versions["render"],
                                 "colors": self.color_keys[c.index]})
            if _reuse_image(self.out, c, inputs.previous.get((c.identity, c.method))):
                self.bar.update(1)
            else:
                self.pending[self.pool.submit(worker.render, c.identity, c.method, c.vertices,
                                              framing, inputs.looks[c.index])] = ("render", c)


def _write_outputs(config: BuildConfig, out: Path, inputs: _Inputs, cells: list, schedule: _Schedule,
                   pool: "_Pool", start: float) -> BuildReport:
    """Manifest, methods.json, stale files removed, contact sheet, build.json; the report."""
    versions, previous = inputs.versions, inputs.previous
    rows = [c.row(versions["code_version"], schedule.render_dict) for c in cells]
    mf.write_manifest(out, rows)
    write_methods(out, config, cells)
    _remove_stale(out, cells)
    if any(c.rendered for c in cells) or not (out / CONTACT_SHEET).is_file() \
            or _contact_sheet_stale(out, previous, cells):
        write_contact_sheet(out, cells, config.all_methods)
    spec = inputs.face_set_spec
    report = BuildReport(out=out, cells=cells, seconds=time.perf_counter() - start,
                         code_version=versions["code_version"], workers=pool.size,
                         face_set="built-in" if spec is None else json.dumps(spec),
                         phase_seconds={k: round(v, 2) for k, v in sorted(schedule.phase_seconds.items())},
                         warnings=inputs.warnings)
    _write_info(out, config, report, inputs.salt)
    return report


# -- planning -----------------------------------------------------------------

def _identities(config: BuildConfig):
    """names, input vertices (n, v, 3), triangles, sources, per-identity looks
    (albedo and iris, see :func:`_look_key`), face set spec for the workers, face set key,
    and the face files' stems (None for the built-in faces)."""
    textured = config.render.albedo == "textured"
    if config.faces is None:
        from generators.faces import load_face_model, study_faces

        names, vertices, identities = study_faces(n=config.identities, seed=config.seed)
        triangles = load_face_model().faces
        sources = [f"built-in study identity {i + 1} (seed {config.seed})" for i in range(len(names))]
        spec, key = _population_spec(config, triangles, len(vertices[0]))
        looks = [builtin_look(vertices[i], triangles, ident, _look_seed(config.seed, i), textured=textured)
                 for i, ident in enumerate(identities)]
        return names, np.asarray(vertices, float), np.asarray(triangles), sources, looks, spec, key, None
    from generators.faces import FaceSet
    from generators.faces.meshio import MESH_SUFFIXES, mesh_files

    folder = _registered(config.faces) if config.register else config.faces
    fs = FaceSet.from_folder(folder)
    n = len(fs) if config.identities is None else config.identities
    if n > len(fs):
        raise BadInput(f"{config.source}: identities = {n} but {config.faces} holds {len(fs)} meshes")
    # FaceSet.from_folder reads the same files in the same (sorted) order
    files = mesh_files(folder)[:n]
    names = [f"id{i + 1:02d}" for i in range(n)]
    sources = [str(f) for f in files]
    if config.register:
        scans = {p.stem: p for p in config.faces.iterdir() if p.suffix.lower() in MESH_SUFFIXES}
        sources = [f"{scans[f.stem]} registered to the built-in topology" for f in files]
    looks = [_mesh_look(f, fs.n_vertices) for f in files]
    spec, key = _population_spec(config, fs.faces, fs.n_vertices)
    return names, fs.vertices[:n], np.asarray(fs.faces), sources, looks, spec, key, [f.stem for f in files]


def _registered(scans: Path) -> Path:
    """The scans of ``scans`` registered to the built-in topology, cached by the folder's content.

    The registration runs once per content of the folder (a few seconds per
    scan); its face set, report and contact sheet stay in the cache, written
    to a temporary folder first so a build stopped half-way leaves no partial set.
    """
    from stimuli.registration import register_folder

    target = cache_dir("registered") / _folder_digest(scans)[:24]
    if (target / "faceset.json").is_file():
        return target
    partial = target.with_name(target.name + f".partial-{os.getpid()}")
    shutil.rmtree(partial, ignore_errors=True)
    register_folder(scans, partial)
    try:
        partial.rename(target)
    except OSError:   # another build registered the same folder meanwhile
        shutil.rmtree(partial, ignore_errors=True)
    return target


def _check_eye_openings(vertices, triangles, where: str) -> None:
    """``eyes = true`` needs two eye openings and a mouth opening in the masks."""
    from generators.faces.eyes import eyeballs

    try:
        eyeballs(vertices, triangles)
    except BadInput as exc:
        raise BadInput(f"{where}: eyes = true, but the faces cannot hold eyes: {exc}") from None


def builtin_look(vertices, triangles, identity, seed: int, *, textured: bool = True) -> dict:
    """The look of a built-in identity: its albedo texture (unless flat) and iris colour.

    Parameters
    ----------
    vertices : (n, 3) the identity's mask; triangles : the built-in triangles
    identity : generators.faces.sampling.Identity (ethnic mix and gender)
    seed : :func:`_look_seed` of the set's seed and the identity's index
    """
    from generators.faces.eyes import iris_color

    look = {"iris": iris_color(identity.race, seed)}
    if textured:
        from generators.faces.albedo import identity_texture, mask_uv

        look.update(texture=identity_texture(vertices, triangles, identity.race, identity.gender, seed),
                    uv=mask_uv())
    return look


def _look_seed(seed: int, index: int) -> int:
    """Seed of an identity's texture and iris (differs between identities and set seeds)."""
    return int(seed) * 100_003 + index


def _look_key(look: dict) -> str:
    """Content hash of a look: ``vertex_colors`` (n, 3) uint8, ``texture`` (h, w, 3) uint8
    with ``uv`` (n, 2), ``iris`` sRGB (any may be absent)."""
    h = hashlib.sha256()
    for name in ("vertex_colors", "texture", "uv", "iris"):
        value = look.get(name)
        h.update(name.encode())
        if value is not None:
            h.update(np.ascontiguousarray(value).tobytes())
    return h.hexdigest()


def _mesh_look(path: Path, n_vertices: int) -> dict:
    """The albedo a mesh file carries: vertex colours, or a texture image with per-vertex UVs.

    A caricature keeps its input's vertex order, so the input's colours or
    texture (blurred by the cartoonization) colour every caricature of the identity.
    A texture whose UVs do not give one coordinate per vertex (a UV seam splits
    vertices) cannot follow the shared topology and is not used.
    """
    import trimesh

    mesh = trimesh.load(path, process=False, maintain_order=True, force="mesh")
    visual = getattr(mesh, "visual", None)
    kind = getattr(visual, "kind", None)
    if kind == "vertex":
        colors = np.asarray(visual.vertex_colors)[:, :3]
        return {"vertex_colors": colors.astype(np.uint8)} if len(colors) == n_vertices else {}
    if kind == "texture":
        uv = getattr(visual, "uv", None)
        image = getattr(getattr(visual, "material", None), "image", None)
        if image is None:
            image = getattr(getattr(visual, "material", None), "baseColorTexture", None)
        if uv is not None and image is not None and len(uv) == n_vertices:
            return {"texture": np.asarray(image.convert("RGB")), "uv": np.asarray(uv, np.float64)}
    return {}


def _population_spec(config: BuildConfig, triangles, n_vertices):
    """Which face set the generators use, as (spec for the workers, key for the cache)."""
    population = config.population
    if population is None and config.faces is not None and not _builtin_topology(triangles, n_vertices):
        population = config.faces  # the generators need a population in the faces' own topology
    if population is None and config.caricatures is None:
        return None, "built-in"
    if population is None:
        raise BadInput(f"{config.source}: caricatures needs population too (the face set it belongs to)")
    spec = {"population": str(population),
            "caricatures": None if config.caricatures is None else str(config.caricatures)}
    return spec, _key({"population": _folder_digest(population),
                       "caricatures": _folder_digest(config.caricatures) if config.caricatures else None})


def _builtin_topology(triangles, n_vertices) -> bool:
    from generators.faces import load_face_model

    model = load_face_model()
    return n_vertices == len(model.regions) and np.array_equal(model.faces, triangles)


def _folder_digest(folder) -> str:
    h = hashlib.sha256()
    for p in sorted(Path(folder).iterdir()):
        if p.is_file():
            h.update(p.name.encode())
            h.update(mf.sha256_file(p).encode())
    return h.hexdigest()


def _plan(config, names, inputs, sources, versions, face_set_key, external) -> list:
    cells = []
    table = config.method_rows
    codes: dict = {}   # a method's code digest, read once per build
    for i, ident in enumerate(names):
        input_sha = hashlib.sha256(np.ascontiguousarray(inputs[i], dtype=np.float64).tobytes()).hexdigest()
        for method in config.all_methods:
            c = Cell(identity=ident, method=method, index=i, source=sources[i])
            if method == ORIGINAL:
                c.generation_key = _key({"input": input_sha, "method": ORIGINAL})
            elif method in config.externals:
                item = external[(ident, method)]
                c.source = item["source"]
                c.generation_key = _key({"input": input_sha, "method": method, "source": item["kind"],
                                         "file": item["sha256"], "register": item["register"],
                                         "face_set": face_set_key, "code": versions["generators"]})
            else:
                c.params = resolve_params(method, config.params.get(method, {}), table)
                if takes_seed(method, table) and "seed" not in config.params.get(method, {}):
                    c.seed = config.seed + i
                    c.params["seed"] = c.seed
                payload = {"input": input_sha, "method": method, "params": c.params,
                           "face_set": face_set_key, "code": versions["generators"]}
                row = generator_row(method, table)
                if row.source != "builtin":
                    # a method from outside the package: its own code enters the key
                    try:
                        if method not in codes:
                            codes[method] = row.code
                        payload.update(source=row.source, base=row.base, target=row.target,
                                       method_code=codes[method])
                    except BadInput as exc:   # e.g. an entry point that no longer imports
                        c.status, c.error, c.error_kind = mf.FAILED, str(exc), "bad_input"
                c.generation_key = _key(payload)
            cells.append(c)
    return cells


def _is_images(config: BuildConfig, method: str) -> bool:
    return method in config.externals and config.externals[method].kind == "images"


def _external_inputs(config: BuildConfig, names, stems, triangles) -> tuple:
    """What the external methods of ``config`` hold per identity, read and checked.

    Returns
    -------
    ({(identity, method): {"kind", "path", "sha256", "source", "register",
    "vertices" (meshes) or "image" (images)}}, warnings)

    Raises
    ------
    BadInput naming the file expected for an identity that has none, an
    unreadable file, or a mesh in another topology without ``register = true``.
    """
    out, warnings = {}, []
    for method, source in config.externals.items():
        files = ext.identity_files(method, source.kind, source.path, names, stems)
        registered = None
        if source.kind == "meshes" and source.register:
            if not _builtin_topology(triangles, int(np.asarray(triangles).max()) + 1):
                raise BadInput(f"[method.{method}] register = true registers to the built-in topology, "
                               "but this build's faces have another one")
            registered = _registered(source.path)
        notes = {}
        for ident, path in files.items():
            item = {"kind": source.kind, "path": str(path), "sha256": mf.sha256_file(path),
                    "register": source.register}
            if source.kind == "meshes":
                if registered is not None:
                    item["vertices"] = ext.read_mesh_in_topology(registered / f"{path.stem}.ply", triangles,
                                                                 method)
                    item["source"] = f"external mesh {path} registered to the built-in topology"
                else:
                    item["vertices"] = ext.read_mesh_in_topology(path, triangles, method)
                    item["source"] = f"external mesh {path}"
            else:
                item["image"], found = ext.convert_image(path, config.render.size, config.render.background)
                item["source"] = f"pre-rendered image {path}"
                if found:
                    notes[path.name] = found
            out[(ident, method)] = item
        if source.kind == "images":
            warnings.append(f"{method}: pre-rendered images from {source.path}: their camera, lighting, "
                            "framing and cartoonization are their own, not the build's")
            warnings += [f"{method}: {name}: {'; '.join(found)}" for name, found in notes.items()]
    return out, warnings


def _place_image(out: Path, c: Cell, item: dict, settings, salt: str, prev) -> None:
    """A pre-rendered image's cell: the converted image under a blinded name (kept when unchanged)."""
    c.render_key = _key({"image": item["sha256"], "size": settings.size,
                         "background": list(settings.background), "code": ext.code_digest()})
    if _reuse_image(out, c, prev):
        return
    c.rendered = True
    saved = worker.save_image(item["image"], c.identity, c.method, salt, out / mf.IMAGES_DIR)
    c.image_id, c.file, c.image_sha256 = saved["image_id"], saved["file"], saved["image_sha256"]


# -- reuse ----------------------------------------------------------------------

def _previous_rows(out: Path) -> dict:
    try:
        rows = mf.read_manifest(out)
    except BadInput:
        return {}
    return {(r["identity"], r["method"]): r for r in rows}


def _file_matches(out: Path, rel: str, sha: str) -> bool:
    return bool(rel and sha) and (out / rel).is_file() and mf.sha256_file(out / rel) == sha


def _reuse_mesh(out: Path, c: Cell, prev) -> bool:
    """Take the previous build's mesh when its generation inputs are unchanged."""
    from generators.faces import read_mesh

    if not prev or prev.get("status") == mf.FAILED or prev.get("generation_key") != c.generation_key:
        return False
    if not _file_matches(out, prev.get("mesh_file", ""), prev.get("mesh_sha256", "")):
        return False
    c.vertices, _ = read_mesh(out / prev["mesh_file"])
    c.mesh_file, c.mesh_sha256 = prev["mesh_file"], prev["mesh_sha256"]
    c.quality = json.loads(prev.get("quality") or "{}")
    c.status = prev["status"]
    return True


def _reuse_image(out: Path, c: Cell, prev) -> bool:
    if not prev or prev.get("render_key") != c.render_key or prev.get("mesh_sha256") != c.mesh_sha256:
        return False
    if not _file_matches(out, prev.get("file", ""), prev.get("image_sha256", "")):
        return False
    c.image_id, c.file, c.image_sha256 = prev["image_id"], prev["file"], prev["image_sha256"]
    return True


def _store_mesh(out: Path, c: Cell, salt: str, triangles, previous) -> None:
    """Write the cell's mesh as PLY under a blinded name (kept when unchanged)."""
    from generators.faces import write_mesh

    digest = hashlib.sha256(np.ascontiguousarray(c.vertices, dtype=np.float64).tobytes()).hexdigest()
    name = worker.blinded_id(salt, c.identity, c.method, digest)
    prev = previous.get((c.identity, c.method))
    if prev and prev.get("mesh_file") and prev.get("generation_key") == c.generation_key \
            and _file_matches(out, prev["mesh_file"], prev.get("mesh_sha256", "")):
        c.mesh_file, c.mesh_sha256 = prev["mesh_file"], prev["mesh_sha256"]
        return
    rel = f"{mf.MESHES_DIR}/{name}.ply"
    tmp = out / mf.MESHES_DIR / f".{name}.tmp.ply"
    write_mesh(tmp, c.vertices, triangles)
    os.replace(tmp, out / rel)
    c.mesh_file, c.mesh_sha256 = rel, mf.sha256_file(out / rel)


def _remove_stale(out: Path, cells) -> None:
    """Delete images and meshes of earlier builds that the new manifest no longer lists."""
    keep = {c.file for c in cells} | {c.mesh_file for c in cells}
    for sub, suffix in ((mf.IMAGES_DIR, ".png"), (mf.MESHES_DIR, ".ply")):
        for p in (out / sub).iterdir():
            stale_tmp = p.name.startswith(".") and p.name.endswith((".tmp", ".tmp.ply"))
            ours = p.suffix == suffix and mf.BLINDED_ID.match(p.stem)
            if stale_tmp or (ours and f"{sub}/{p.name}" not in keep):
                p.unlink()


# -- outputs ---------------------------------------------------------------------

def write_contact_sheet(out: Path, cells, methods) -> Path:
    """Rows identities, columns methods (original first); a missing cell is a red-framed gap."""
    from PIL import Image

    from stimuli.render import contact_sheet

    identities = list(dict.fromkeys(c.identity for c in cells))
    by_cell = {(c.identity, c.method): c for c in cells}
    images, labels = [], []
    for ident in identities:
        for m in methods:
            c = by_cell.get((ident, m))
            if c is None or not c.file:
                images.append(None)
                labels.append(f"{ident} {m} NOT PRODUCED")
                continue
            with Image.open(out / c.file) as im:
                images.append(np.asarray(im.convert("RGB").resize((CONTACT_CELL, CONTACT_CELL),
                                                                  Image.LANCZOS)))
            labels.append(f"{ident} {m}{' (flagged)' if c.status == mf.FLAGGED else ''}")
    sheet = contact_sheet(images, labels, columns=len(methods), cell=CONTACT_CELL)
    path = out / CONTACT_SHEET
    sheet.save(path)
    return path


def _contact_sheet_stale(out: Path, previous: dict, cells) -> bool:
    before = {k: r.get("image_sha256", "") for k, r in previous.items()}
    now = {(c.identity, c.method): c.image_sha256 for c in cells}
    return before != now


def method_entries(config: BuildConfig, cells) -> list:
    """The ``methods.json`` entries of a build, in its method order (see
    docs/own_study_interfaces.md): id, label, source, base / callable / path, params."""
    entries = []
    for method in config.methods:
        if method in config.externals:
            entries.append(config.externals[method].describe())
            continue
        row = generator_row(method, config.method_rows)
        entry = row.describe()
        first = next((c for c in cells if c.method == method), None)
        params = dict(first.params) if first is not None else {}
        if first is not None and first.seed is not None:
            params.pop("seed", None)
            entry["seed"] = "the build's seed + the identity's index"
        entry["params"] = params
        try:
            entry["summary"] = row.summary
            if row.code:
                entry["code_sha256"] = row.code
        except BadInput as exc:   # e.g. deep without its model: the cells say it failed
            entry["error"] = str(exc)
        entries.append(entry)
    return entries


def write_methods(out: Path, config: BuildConfig, cells) -> Path:
    """Write ``methods.json`` beside the manifest (atomically)."""
    path = out / METHODS_FILE
    tmp = out / f".{METHODS_FILE}.tmp"
    tmp.write_text(json.dumps({"format": METHODS_FORMAT, "methods": method_entries(config, cells)},
                              indent=1, default=str))
    os.replace(tmp, path)
    return path


def _write_info(out: Path, config: BuildConfig, report: BuildReport, salt: str) -> None:
    info = {
        "code_version": report.code_version,
        "config": {"source": config.source, "identities": config.identities, "seed": config.seed,
                   "faces": str(config.faces) if config.faces else None,
                   "population": str(config.population) if config.population else None,
                   "caricatures": str(config.caricatures) if config.caricatures else None,
                   "methods": list(config.all_methods), "params": config.params,
                   "render": config.render.as_dict()},
        "face_set": report.face_set, "worker_seconds": report.phase_seconds,
        "seconds": round(report.seconds, 3), "workers": report.workers,
        "generated": report.generated, "rendered": report.rendered,
        "failures": [{"identity": c.identity, "method": c.method, "error": c.error,
                      "kind": c.error_kind} for c in report.failures],
        "flagged": [{"identity": c.identity, "method": c.method, "quality": c.quality}
                    for c in report.flagged],
        "warnings": report.warnings,
        # the secret behind the blinded file names: keep this file away from participants
        "blinding_salt": salt,
    }
    tmp = out / f".{BUILD_INFO}.tmp"
    tmp.write_text(json.dumps(info, indent=1, sort_keys=True))
    os.replace(tmp, out / BUILD_INFO)


def _salt(out: Path) -> str:
    try:
        return json.loads((out / BUILD_INFO).read_text())["blinding_salt"]
    except (OSError, ValueError, KeyError, TypeError):
        return secrets.token_hex(16)


# -- versions and keys ----------------------------------------------------------------

# the stimuli modules that decide an image's pixels (part of the image cache key)
RENDER_CODE = ("render.py", "cartoon.py", "strokes.py", "feature_lines.py")
# and the generators' module that places the eyeballs (textures enter the key by content)
RENDER_GENERATOR_CODE = ("faces/eyes.py",)


@lru_cache(maxsize=1)
def code_versions() -> dict:
    """Content hashes of the code that decides a mesh (generators/) and an image (:data:`RENDER_CODE`)."""
    from caristudy_common import __version__

    def digest(paths):
        h = hashlib.sha256()
        for p in sorted(paths):
            h.update(str(p.relative_to(_PACKAGE_ROOT)).encode())
            h.update(p.read_bytes())
        return h.hexdigest()

    gen_files = [p for p in (_PACKAGE_ROOT / "generators").rglob("*")
                 if p.is_file() and "__pycache__" not in p.parts and p.suffix in (".py", ".json", ".npz", ".gz")]
    render_files = [_PACKAGE_ROOT / "stimuli" / name for name in RENDER_CODE] + \
        [_PACKAGE_ROOT / "generators" / name for name in RENDER_GENERATOR_CODE]
    gen, ren = digest(gen_files), digest(render_files)
    return {"generators": gen, "render": ren, "code_version": f"{__version__}+g{gen[:8]}.r{ren[:8]}"}


def _key(payload: dict) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:32]


def _count(idents) -> str:
    return f"{len(idents)} identit{'y' if len(idents) == 1 else 'ies'}"


def _id_range(idents) -> str:
    return ", ".join(idents) if len(idents) <= 4 else f"{idents[0]} ... {idents[-1]}"


# -- a pool that starts only when needed ------------------------------------------------

class _Pool:
    """Process pool (spawn) created on the first task; one worker runs tasks in this process."""

    def __init__(self, workers: int, initializer, initargs):
        self.workers, self._init, self._args = workers, initializer, initargs
        self._executor = None
        self._inline = False
        self.size = 0

    def submit(self, fn, *args) -> Future:
        if self.workers == 1:
            if not self._inline:
                self._init(*self._args)
                self._inline, self.size = True, 1
            fut: Future = Future()
            try:
                fut.set_result(fn(*args))
            except BaseException as exc:  # delivered through the future like a worker's error
                fut.set_exception(exc)
            return fut
        # a stop signal (turned into an exception by the caller) must not land
        # inside the executor's submit, where a worker being spawned is not yet
        # recorded and could not be ended: it waits until the submit is done
        with _signals_held():
            if self._executor is None:
                ctx = multiprocessing.get_context("spawn")
                self._executor = ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=self._init,
                                                     initargs=self._args)
                self.size = self.workers
            return self._executor.submit(fn, *args)

    def terminate(self):
        """End the worker processes now, without waiting for their tasks: the build
        was interrupted.  :meth:`shutdown` still follows.

        SIGKILL, not SIGTERM: a worker has nothing to clean up (it handles neither
        signal, and writes its images under temporary names first), and one still
        starting up would print a traceback when SIGTERM or its parent's exit
        catches it half-way.
        """
        if self._executor is None:
            return
        # the executor has no public way to stop running tasks before Python 3.14
        # (terminate_workers): its worker processes are in ``_processes``, and its
        # queue of tasks must not wait at shutdown for a task half-written to a
        # worker that is gone (its feeder thread would block for ever)
        processes = set((getattr(self._executor, "_processes", None) or {}).values())
        processes |= set(multiprocessing.active_children())
        call_queue = getattr(self._executor, "_call_queue", None)
        if call_queue is not None:
            call_queue.cancel_join_thread()
        for proc in processes:
            proc.kill()
        for proc in processes:
            proc.join()

    def shutdown(self):
        if self._executor is not None:
            self._executor.shutdown(cancel_futures=True)
        if self._inline:
            worker.close()


#: the signals a long command turns into an exception (caristudy.processes.STOP_SIGNALS)
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextlib.contextmanager
def _signals_held():
    """Within the block (main thread only), SIGINT, SIGTERM and SIGHUP are only
    noted; the first one noted is raised again after it, to the handlers of
    before (which may turn it into an exception).  A signal mask would not do:
    the kernel hands a process's signal to any thread not blocking it, and
    Python then runs the handler in the main thread wherever it is."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list = []
    old = {s: signal.signal(s, lambda signum, _frame: got.append(signum)) for s in _STOP_SIGNALS}
    try:
        yield
    finally:
        for s, handler in old.items():
            if handler is not None:  # None: set outside Python, cannot be put back
                signal.signal(s, handler)
        if got:
            signal.raise_signal(got[0])
