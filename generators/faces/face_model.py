"""The built-in face model: anny's facial mask with its blend targets.

Everything derived here (the mask, the subdivision matrix, the blend targets
restricted to the mask, region weights, fixed vertices) is computed once from
anny's data and cached as one ``.npz`` in the cache directory.  Identities are
linear combinations of MakeHuman's macro targets (gender, age, muscle, weight,
ethnic mix) and face modifiers; see :mod:`generators.faces.sampling`.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from caristudy_common.cache import disk_cached_arrays
from caristudy_common.paths import cache_dir
from generators.faces import anny_data
from generators.faces.mask import cut_facial_mask
from generators.faces.subdivision import subdivision_matrix

MODEL_VERSION = "3"          # bump when the derivation below changes
DM_TO_M = 0.1                # anny's decimetres -> metres
SUBDIVISION_LEVELS = 1       # ~1.95k -> ~7.66k mask vertices
REGION_NAMES = ("eyes", "nose", "mouth", "rest")
# which modifier groups define the eyes / nose / mouth regions
REGION_GROUPS = {"eyes": ("eyes",), "nose": ("nose",), "mouth": ("mouth",)}
# modifier groups sampled for identities (ears excluded: they reach onto the
# cheeks but are cut away; head translations/angles only move the head)
FACE_GROUPS = ("nose", "mouth", "eyes", "chin", "cheek", "forehead", "eyebrows", "head")
EXCLUDED_MODIFIER_PREFIXES = ("head-trans-", "head-angle-")
NOSTRIL_RADIUS_M = 0.0025    # fine vertices this close to a nostril pit are fixed
NOSTRIL_MAX_NORMAL_Y = -0.5  # a nostril pit's normal points down

# MakeHuman macro blending (gender x age x muscle x weight, and ethnic mixes)
GENDERS = ("female", "male")
AGES = ("young", "old")      # adults only: age value 0.5 (25 y) .. 1.0 (90 y)
MUSCLES = ("minmuscle", "averagemuscle", "maxmuscle")
WEIGHTS = ("minweight", "averageweight", "maxweight")
RACES = ("african", "asian", "caucasian")


@dataclass(frozen=True)
class FaceModel:
    """Linear model of the facial mask.

    Attributes
    ----------
    template : (k, 3) float64, coarse mask of anny's base mesh, decimetres
    coarse_faces : (fc, 3) int64
    subdivision : (n, k) sparse matrix, fine = subdivision @ coarse
    faces : (f, 3) int64, triangles of the fine mask
    macro_names : tuple of str;  macro_targets : (M, k, 3) float64 offsets (dm)
    modifier_names : tuple of str; modifier_neg / modifier_pos : (P, k, 3) offsets (dm)
    modifier_groups : tuple of str, group of each modifier
    one_sided : (P,) bool, modifiers taking values in [0, 1]
    regions : (n, 4) float64, fine-mesh weights of REGION_NAMES, rows sum to 1
    border : (b,) int64, fixed fine vertices (boundary loops and nostril pits)
    """

    template: np.ndarray
    coarse_faces: np.ndarray
    subdivision: sp.csr_matrix
    faces: np.ndarray
    macro_names: tuple
    macro_targets: np.ndarray
    modifier_names: tuple
    modifier_groups: tuple
    modifier_neg: np.ndarray
    modifier_pos: np.ndarray
    one_sided: np.ndarray
    regions: np.ndarray
    border: np.ndarray

    @property
    def n_vertices(self) -> int:
        return self.subdivision.shape[0]

    def fine(self, coarse_dm: np.ndarray) -> np.ndarray:
        """Coarse mask vertices (..., k, 3) in dm -> fine vertices (..., n, 3) in metres."""
        coarse = np.asarray(coarse_dm, dtype=float)
        if coarse.ndim == 2:
            return DM_TO_M * (self.subdivision @ coarse)
        m, k, _ = coarse.shape
        flat = coarse.transpose(1, 0, 2).reshape(k, m * 3)
        return DM_TO_M * (self.subdivision @ flat).reshape(-1, m, 3).transpose(1, 0, 2)


def _cache_file():
    key = hashlib.sha1(f"{anny_data.ANNY_VERSION}-{MODEL_VERSION}-{SUBDIVISION_LEVELS}".encode()).hexdigest()[:10]
    return cache_dir("faces") / f"face_model_{key}.npz"


@lru_cache(maxsize=1)
def load_face_model() -> FaceModel:
    """The built-in face model, from the cache or built from anny's data.

    A freshly built model is stored and read back before use: the stored
    subdivision matrix comes back with sorted indices (the built one has
    them unsorted), which changes the order of the sums in ``fine`` and
    with it the last bits of every vertex; reading back makes a cold cache
    give the same meshes as a warm one."""
    return _from_arrays(disk_cached_arrays(_cache_file(), lambda: _to_arrays(build_face_model()),
                                           compressed=True))


def build_face_model() -> FaceModel:
    base = anny_data.load_base_mesh()
    labels = anny_data.quad_labels(base)
    cut = cut_facial_mask(base.vertices, base.quads[labels == anny_data.HEAD_LABEL])
    ids = cut.vertex_ids
    n_base = len(base.vertices)
    template = base.vertices[ids]
    S, faces = subdivision_matrix(cut.faces, len(ids), SUBDIVISION_LEVELS)

    macro_names, macro = [], []
    mdir = anny_data.targets_dir() / "macrodetails"
    for g in GENDERS:
        for a in AGES:
            for mu in MUSCLES:
                for w in WEIGHTS:
                    name = f"universal-{g}-{a}-{mu}-{w}"
                    macro_names.append(name)
                    macro.append(anny_data.read_target(mdir / f"{name}.target.gz", n_base)[ids])
    for r in RACES:
        for g in GENDERS:
            for a in AGES:
                name = f"{r}-{g}-{a}"
                macro_names.append(name)
                macro.append(anny_data.read_target(mdir / f"{name}.target.gz", n_base)[ids])

    names, groups, neg, pos, one_sided = [], [], [], [], []
    for mod in anny_data.modifier_catalog(FACE_GROUPS):
        if mod.name.startswith(EXCLUDED_MODIFIER_PREFIXES):
            continue

        def total(targets):
            out = np.zeros((len(ids), 3))
            for t in targets:
                out += anny_data.read_target(anny_data.target_path(mod.group, t), n_base)[ids]
            return out

        names.append(mod.name)
        groups.append(mod.group)
        neg.append(total(mod.negative))
        pos.append(total(mod.positive))
        one_sided.append(mod.one_sided)
    neg, pos = np.array(neg), np.array(pos)
    groups = tuple(groups)

    regions_coarse = region_weights_from_reach(neg, pos, groups)
    regions = np.asarray(S @ regions_coarse)
    regions /= regions.sum(axis=1, keepdims=True)
    fine_template = DM_TO_M * (S @ template)
    border = fixed_vertices(fine_template, faces, regions, template, cut.faces, regions_coarse)
    return FaceModel(
        template=template, coarse_faces=cut.faces, subdivision=S.tocsr(), faces=faces,
        macro_names=tuple(macro_names), macro_targets=np.array(macro),
        modifier_names=tuple(names), modifier_groups=groups, modifier_neg=neg, modifier_pos=pos,
        one_sided=np.array(one_sided), regions=regions, border=border)


def region_weights_from_reach(neg: np.ndarray, pos: np.ndarray, groups) -> np.ndarray:
    """Soft region weights from how far each group's targets move each vertex.

    weight_r(v) = sqrt(max over the group's targets of |d(v)| / max |d|),
    rest = 1 - max_r weight_r, then rows normalised to sum to 1.
    """
    groups = np.asarray(groups)
    k = neg.shape[1]
    reach = np.zeros((k, len(REGION_NAMES)))
    for j, region in enumerate(REGION_NAMES[:-1]):
        sel = np.isin(groups, REGION_GROUPS[region])
        disp = np.concatenate([np.linalg.norm(neg[sel], axis=2), np.linalg.norm(pos[sel], axis=2)])
        peak = disp.max(axis=1, keepdims=True)
        normalised = np.divide(disp, peak, out=np.zeros_like(disp), where=peak > 0)
        reach[:, j] = np.sqrt(normalised.max(axis=0))
    reach[:, -1] = 1.0 - reach[:, :-1].max(axis=1)
    return reach / reach.sum(axis=1, keepdims=True)


def boundary_vertices(faces: np.ndarray) -> np.ndarray:
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    return np.unique(uniq[counts == 1])


def nostril_pits(template: np.ndarray, coarse_faces: np.ndarray, regions_coarse: np.ndarray) -> np.ndarray:
    """The two deepest concave points under the nose tip (one per side), coarse ids.

    Concavity is the umbrella Laplacian (mean of neighbours minus the vertex)
    along the vertex normal: positive in a pit.
    """
    import trimesh

    mesh = trimesh.Trimesh(template, coarse_faces, process=False)
    n = len(template)
    edges = mesh.edges_unique
    adj = sp.coo_matrix((np.ones(2 * len(edges)), (edges.ravel(), edges[:, ::-1].ravel())), shape=(n, n)).tocsr()
    deg = np.asarray(adj.sum(axis=1)).ravel()
    umbrella = (adj @ template) / np.maximum(deg, 1)[:, None] - template
    concavity = np.einsum("ij,ij->i", umbrella, mesh.vertex_normals)
    tip = np.argmax(np.where(regions_coarse[:, 1] > 0.5, template[:, 2], -np.inf))
    # the nostrils open downwards: their pits face down, unlike the alar creases
    facing_down = mesh.vertex_normals[:, 1] < NOSTRIL_MAX_NORMAL_Y
    candidate = (regions_coarse[:, 1] > 0.5) & (template[:, 1] < template[tip, 1]) & facing_down
    candidate[boundary_vertices(coarse_faces)] = False
    pits = []
    for side in (template[:, 0] < 0, template[:, 0] > 0):
        score = np.where(candidate & side, concavity, -np.inf)
        pits.append(int(np.argmax(score)))
    return np.array(pits)


def fixed_vertices(fine_template, faces, regions, template, coarse_faces, regions_coarse) -> np.ndarray:
    """Fixed vertices of the fine mask: its four boundary loops and the nostrils."""
    pits = DM_TO_M * template[nostril_pits(template, coarse_faces, regions_coarse)]
    near = np.zeros(len(fine_template), dtype=bool)
    for p in pits:
        near |= np.linalg.norm(fine_template - p, axis=1) < NOSTRIL_RADIUS_M
    fixed = np.zeros(len(fine_template), dtype=bool)
    fixed[boundary_vertices(faces)] = True
    return np.flatnonzero(fixed | near).astype(np.int64)


def _to_arrays(model: FaceModel) -> dict:
    S = model.subdivision.tocoo()
    return dict(
        template=model.template, coarse_faces=model.coarse_faces,
        S_row=S.row, S_col=S.col, S_val=S.data, S_shape=np.array(S.shape), faces=model.faces,
        macro_names=np.array(model.macro_names), macro_targets=model.macro_targets,
        modifier_names=np.array(model.modifier_names), modifier_groups=np.array(model.modifier_groups),
        modifier_neg=model.modifier_neg, modifier_pos=model.modifier_pos, one_sided=model.one_sided,
        regions=model.regions, border=model.border)


def _from_arrays(d: dict) -> FaceModel:
    S = sp.csr_matrix((d["S_val"], (d["S_row"], d["S_col"])), shape=tuple(d["S_shape"]))
    return FaceModel(
        template=d["template"], coarse_faces=d["coarse_faces"], subdivision=S, faces=d["faces"],
        macro_names=tuple(d["macro_names"].tolist()), macro_targets=d["macro_targets"],
        modifier_names=tuple(d["modifier_names"].tolist()),
        modifier_groups=tuple(d["modifier_groups"].tolist()),
        modifier_neg=d["modifier_neg"], modifier_pos=d["modifier_pos"], one_sided=d["one_sided"],
        regions=d["regions"], border=d["border"])
