"""Facial Deformation Tables: per-region quadratic (rubber-sheet) transformations.

Obaid et al. (2009, 2010) represent an expression E by one second-degree
polynomial transformation per muscle region (their eqs. 1-4, in 2D).  Here the
same model works on 3D mask vertices in the normalised face frame
(:mod:`generators.expressions.frame`).  For region r with centre c_r and local
coordinates q = u - c_r = (x, y, z), the table holds a (3, 10) matrix A_r(E)
over the monomials

    m(q) = (1, x, y, z, x^2, y^2, z^2, xy, xz, yz)

and maps u to c_r + A_r(E) m(q).  The neutral face N is the identity table
(A_r(N) m(q) = q).  Vertices blend the regions with their smooth weights,
``u' = sum_r w_r(u) (c_r + A_r m(q_r))``, and the strength t interpolates the
coefficients exactly as eqs. 5-6:

    A_r(t) = (1 - t) A_r(N) + t A_r(E),   t = 0 neutral, 1 the expression, > 1 exaggerated.

Because the map is linear in its coefficients this equals
``u + t * sum_r w_r D_r m(q_r)`` with the displacement table D_r = A_r(E) - A_r(N);
:func:`express` evaluates it in that form, so t = 0 returns the input bit for bit.

Fitting (:func:`fit_tables`): for each expression the 16 displacement tables
are solved together by linear least squares, with the same blend weights as at
application time, from neutral -> expression vertex pairs (the built-in
template and sampled identities, each with the expression's blend targets
added, as MakeHuman does), plus a small ridge towards the identity so that
regions with few vertices stay well posed.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from caristudy_common.cache import LRUCache
from caristudy_common.errors import BadInput
from generators.expressions import recipes
from generators.expressions.frame import Openings, face_frame, find_openings
from generators.expressions.regions import BLEND_SIGMA, REGION_NAMES, edge_graph, region_labels, soft_weights

DATA_DIR = Path(__file__).resolve().parent / "data"
TABLES_FILE = DATA_DIR / "fdt.json"
REGIONS_FILE = DATA_DIR / "regions.npz"
TABLES_VERSION = 1
MONOMIALS = ("1", "x", "y", "z", "x^2", "y^2", "z^2", "xy", "xz", "yz")
N_MONOMIALS = len(MONOMIALS)
# Identity table in the monomial basis: the rows of q = (x, y, z).
IDENTITY_TABLE = np.zeros((3, N_MONOMIALS))
IDENTITY_TABLE[0, 1] = IDENTITY_TABLE[1, 2] = IDENTITY_TABLE[2, 3] = 1.0
RIDGE = 1e-3            # ridge weight relative to the mean diagonal of the normal equations
MAX_STRENGTH = 2.0      # beyond this the smile and anger fold hundreds of triangles (docs/expressions.md)
TRAIN_IDENTITIES = 16   # sampled identities added to the template when fitting
TRAIN_SEED = 101
HELDOUT_IDENTITIES = 8  # identities only used to report the residual
HELDOUT_SEED = 202


def monomials(q: np.ndarray) -> np.ndarray:
    """(..., 3) local coordinates -> (..., 10) second-degree monomials (MONOMIALS order)."""
    x, y, z = q[..., 0], q[..., 1], q[..., 2]
    one = np.ones_like(x)
    return np.stack([one, x, y, z, x * x, y * y, z * z, x * y, x * z, y * z], axis=-1)


def canonical_expression(name: str) -> str:
    """Canonical expression name (``smile`` -> ``happy``); BadInput for unknown names."""
    key = str(name).strip().lower()
    key = recipes.ALIASES.get(key, key)
    if key != recipes.NEUTRAL and key not in recipes.EXPRESSIONS:
        known = ", ".join((recipes.NEUTRAL,) + recipes.EXPRESSIONS + tuple(recipes.ALIASES))
        raise BadInput(f"unknown expression {name!r}; known expressions: {known}")
    return key


def check_strength(t) -> float:
    """Validated expression strength t in [0, MAX_STRENGTH]."""
    try:
        value = float(t)
    except (TypeError, ValueError):
        raise BadInput(f"expression strength must be a number, got {t!r}") from None
    if not np.isfinite(value) or not 0.0 <= value <= MAX_STRENGTH:
        raise BadInput(f"expression strength must be in [0, {MAX_STRENGTH}] "
                       f"(0 neutral, 1 the expression, > 1 exaggerated), got {t!r}")
    return value


@dataclass(frozen=True)
class RegionModel:
    """Regions of one mask topology.

    openings : the mask's boundary loops (they define the face frame)
    labels : (n,) hard region index;  weights : (n, 16) smooth weights, rows sum to 1
    centres : (16, 3) region centres in face-frame units (weighted means on the reference)
    """

    openings: Openings
    labels: np.ndarray
    weights: np.ndarray
    centres: np.ndarray

    @classmethod
    def build(cls, reference: np.ndarray, faces: np.ndarray, labels: np.ndarray | None = None,
              sigma: float = BLEND_SIGMA) -> "RegionModel":
        reference = np.asarray(reference, dtype=float)
        openings = find_openings(reference, faces)
        u = face_frame(reference, openings).to_frame(reference)
        if labels is None:
            labels, graph = region_labels(reference, faces, openings)
        else:
            graph = edge_graph(u, np.asarray(faces))
        weights = soft_weights(labels, graph, sigma)
        centres = (weights.T @ u) / weights.sum(axis=0)[:, None]
        return cls(openings, np.asarray(labels), weights, centres)

    def design(self, u: np.ndarray) -> np.ndarray:
        """(n, 16 * 10) blended monomials: column r * 10 + k is w_r * m_k(u - c_r)."""
        q = u[:, None, :] - self.centres[None, :, :]            # (n, R, 3)
        return (self.weights[:, :, None] * monomials(q)).reshape(len(u), -1)


@dataclass(frozen=True)
class DeformationTables:
    """The Facial Deformation Tables of every expression.

    displacement : {expression: (16, 3, 10) array D_r = A_r(E) - identity}
    meta : provenance, recipes and residuals (as stored in ``fdt.json``)
    """

    displacement: dict
    meta: dict = field(default_factory=dict)

    def table(self, expression: str, t: float = 1.0) -> np.ndarray:
        """Full coefficients A_r(t) = (1 - t) A_r(N) + t A_r(E), shape (16, 3, 10) (eqs. 5-6)."""
        expression = canonical_expression(expression)
        if expression == recipes.NEUTRAL:
            return np.broadcast_to(IDENTITY_TABLE, (len(REGION_NAMES), 3, N_MONOMIALS)).copy()
        full = IDENTITY_TABLE[None] + self.displacement[expression]
        return (1.0 - t) * IDENTITY_TABLE[None] + t * full

    def to_json(self) -> dict:
        out = dict(self.meta)
        out["expressions"] = {}
        for name, d in self.displacement.items():
            entry = dict(self.meta.get("expressions", {}).get(name, {}))
            full = IDENTITY_TABLE[None] + d
            entry["table"] = {region: {axis: [float(f"{c:.10g}") for c in full[r, a]]
                                       for a, axis in enumerate(("x'", "y'", "z'"))}
                              for r, region in enumerate(REGION_NAMES)}
            out["expressions"][name] = entry
        return out

    @classmethod
    def from_json(cls, data: dict) -> "DeformationTables":
        disp = {}
        for name, entry in data["expressions"].items():
            full = np.array([[entry["table"][region][axis] for axis in ("x'", "y'", "z'")]
                             for region in REGION_NAMES], dtype=float)
            disp[name] = full - IDENTITY_TABLE[None]
        meta = {k: v for k, v in data.items()}
        return cls(disp, meta)


def save(tables: DeformationTables, regions: RegionModel, topology_key: str,
         tables_file: Path = TABLES_FILE, regions_file: Path = REGIONS_FILE) -> None:
    tables_file.parent.mkdir(parents=True, exist_ok=True)
    tables_file.write_text(json.dumps(tables.to_json(), indent=1) + "\n")
    np.savez_compressed(regions_file, labels=regions.labels.astype(np.int8),
                        region_names=np.array(REGION_NAMES), topology_key=np.array(topology_key),
                        sigma=np.array(tables.meta.get("blend_sigma", BLEND_SIGMA)))


@lru_cache(maxsize=4)
def load_tables(tables_file: str = str(TABLES_FILE)) -> DeformationTables:
    """The stored tables (``data/fdt.json``)."""
    path = Path(tables_file)
    if not path.exists():
        raise RuntimeError(f"{path} is missing; rebuild it with generators.expressions.fit_and_save()")
    return DeformationTables.from_json(json.loads(path.read_text()))


def builtin_reference():
    """Fine template (metres) and triangles of the built-in mask."""
    from generators.faces import load_face_model

    model = load_face_model()
    return model.fine(model.template), model.faces


@lru_cache(maxsize=1)
def builtin_regions() -> RegionModel:
    """Regions of the built-in topology, from the stored labels."""
    from generators.faces.faceset import topology_key

    reference, faces = builtin_reference()
    labels = None
    sigma = BLEND_SIGMA
    if REGIONS_FILE.exists():
        data = np.load(REGIONS_FILE)
        if str(data["topology_key"]) == topology_key(faces, len(reference)):
            labels = data["labels"].astype(np.int64)
            sigma = float(data["sigma"])
    return RegionModel.build(reference, faces, labels=labels, sigma=sigma)


_REGION_CACHE = LRUCache(None)   # topology key -> RegionModel of a user face set (a few per process)


def regions_for(face_set=None, n_vertices: int | None = None) -> RegionModel:
    """Region model of a face set's topology (built-in when ``face_set`` is None)."""
    if face_set is None:
        return builtin_regions()
    from generators.faces.faceset import topology_key

    reference, faces = builtin_reference()
    key = face_set.topology_key
    if key == topology_key(faces, len(reference)):
        return builtin_regions()
    return _REGION_CACHE.get_or_build(
        key, lambda: RegionModel.build(np.asarray(face_set.vertices).mean(axis=0), face_set.faces))


def displacement_field(vertices: np.ndarray, expression: str, regions: RegionModel,
                       tables: DeformationTables) -> np.ndarray:
    """World displacement (n, 3) of the full expression (t = 1) at each vertex."""
    v = np.asarray(vertices, dtype=float)
    frame = face_frame(v, regions.openings)
    u = frame.to_frame(v)
    d = tables.displacement[expression]                                  # (R, 3, 10)
    du = regions.design(u) @ d.transpose(0, 2, 1).reshape(-1, 3)         # (n, R * 10) @ (R * 10, 3)
    return frame.vector_to_world(du)


def express(vertices, expression: str, t: float = 1.0, *, face_set=None,
            tables: DeformationTables | None = None) -> np.ndarray:
    """Give a face an expression of strength t.

    Parameters
    ----------
    vertices : (n, 3) array, one mask of the face set (any position, rotation, scale)
    expression : 'happy' (alias 'smile'), 'sad', 'fear', 'surprise', 'anger', 'disgust' or 'neutral'
    t : float in [0, MAX_STRENGTH]; 0 returns the input unchanged, 1 the expression,
        t > 1 exaggerates it (coefficients extrapolated, paper eqs. 5-6)
    face_set : FaceSet whose topology the vertices have (None = the built-in face set)
    tables : DeformationTables, default the stored ones

    Returns
    -------
    (n, 3) float64 array (a new array, also for t = 0)

    Raises
    ------
    BadInput for an unknown expression, a strength outside its range, or vertices
    that do not match the face set's topology.
    """
    expression = canonical_expression(expression)
    t = check_strength(t)
    regions = regions_for(face_set)
    v = np.array(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape != (len(regions.weights), 3):
        raise BadInput(f"expressions need ({len(regions.weights)}, 3) vertices of this face set's "
                       f"topology, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise BadInput("input mesh has non-finite coordinates")
    if expression == recipes.NEUTRAL or t == 0.0:
        return v
    tables = tables or load_tables()
    return v + t * displacement_field(v, expression, regions, tables)


def evaluate_table(vertices: np.ndarray, table: np.ndarray, regions: RegionModel) -> np.ndarray:
    """Apply full coefficients A_r (16, 3, 10) the way eqs. 3-6 read:
    u' = sum_r w_r (c_r + A_r m(u - c_r)), in the input's face frame."""
    v = np.asarray(vertices, dtype=float)
    frame = face_frame(v, regions.openings)
    u = frame.to_frame(v)
    q = u[:, None, :] - regions.centres[None]
    mapped = regions.centres[None] + np.einsum("rak,nrk->nra", table, monomials(q))
    return frame.from_frame(np.einsum("nr,nra->na", regions.weights, mapped))
