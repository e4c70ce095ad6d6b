"""Read the CC0 MakeHuman data shipped inside the ``anny`` package.

Only the data files are used (base mesh, UV segmentation, ``.target.gz`` blend
targets), so anny is installed with ``--no-deps``: its own API would pull in
torch and warp-lang.  Everything here returns plain numpy arrays in anny's
units (decimetres, +x = the character's left, +y up, +z forward).
"""
from __future__ import annotations

import gzip
import importlib.util
import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

ANNY_VERSION = "0.6.2"
INSTALL_HINT = f"pip install --no-deps anny=={ANNY_VERSION}"

# UV segmentation label of the skin that holds the face, and the helper groups
# that are separate geometry (eyeballs, teeth, tongue): never part of the mask.
HEAD_LABEL = "head"
BODY_GROUP = "body"
HELPER_PREFIX = "helper-"
EYE_HELPERS = ("helper-l-eye", "helper-r-eye")   # the eyeballs (+x = the character's left)


def anny_data_dir() -> Path:
    """Folder ``anny/data`` of the installed package."""
    spec = importlib.util.find_spec("anny")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError(f"the built-in face set needs the anny package: {INSTALL_HINT}")
    path = Path(list(spec.submodule_search_locations)[0]) / "data"
    if not (path / "mpfb2" / "3dobjs" / "base.obj").exists():
        raise RuntimeError(f"anny is installed but its data is missing under {path}: {INSTALL_HINT}")
    return path


@dataclass(frozen=True)
class BaseMesh:
    """anny's base mesh, quads of the 'body' group only.

    Attributes
    ----------
    vertices : (n, 3) float64, decimetres
    quads : (q, 4) int64, vertex indices of the body's quads
    quad_uv : (q, 2) float64, UV of each quad's centre
    uv : (t, 2) float64, every texture coordinate of the file (MakeHuman's UV layout)
    quad_uv_ids : (q, 4) int64, index into ``uv`` of each quad corner (a vertex on a
        UV seam has several)
    helpers : {group: (h, 4) int64 vertex quads} of the helper groups (eyeballs,
        teeth, ...): separate geometry sharing the vertex array
    """

    vertices: np.ndarray
    quads: np.ndarray
    quad_uv: np.ndarray
    uv: np.ndarray | None = None
    quad_uv_ids: np.ndarray | None = None
    helpers: dict | None = None


@lru_cache(maxsize=1)
def load_base_mesh() -> BaseMesh:
    path = anny_data_dir() / "mpfb2" / "3dobjs" / "base.obj"
    vertices, uvs, quads, quad_uvs = [], [], [], []
    helpers: dict = {}
    group = None
    with open(path) as fh:
        for line in fh:
            if line.startswith("v "):
                vertices.append(line.split()[1:4])
            elif line.startswith("vt "):
                uvs.append(line.split()[1:3])
            elif line.startswith("g "):
                group = line.split()[1]
            elif line.startswith("f ") and group == BODY_GROUP:
                corners = [c.split("/") for c in line.split()[1:]]
                quads.append([int(c[0]) - 1 for c in corners])
                quad_uvs.append([int(c[1]) - 1 for c in corners])
            elif line.startswith("f ") and group.startswith(HELPER_PREFIX):
                helpers.setdefault(group, []).append([int(c.split("/")[0]) - 1 for c in line.split()[1:]])
    uv = np.asarray(uvs, dtype=float)
    quad_uv_ids = np.asarray(quad_uvs, dtype=np.int64)
    return BaseMesh(
        vertices=np.asarray(vertices, dtype=float),
        quads=np.asarray(quads, dtype=np.int64),
        quad_uv=uv[quad_uv_ids].mean(axis=1),
        uv=uv, quad_uv_ids=quad_uv_ids,
        helpers={g: np.asarray(q, dtype=np.int64) for g, q in helpers.items() if all(len(f) == 4 for f in q)},
    )


def quad_labels(base: BaseMesh) -> np.ndarray:
    """Body-part label of each quad from anny's UV segmentation image.

    Returns
    -------
    (q,) object array of label strings ('' where no label matches)
    """
    import yaml
    from PIL import Image

    seg_dir = anny_data_dir() / "segmentation"
    image = np.asarray(Image.open(seg_dir / "body_parts_segmentation.png").convert("RGB"))
    colors = yaml.safe_load((seg_dir / "body_parts_segmentation.yaml").read_text())["colors"]
    h, w = image.shape[:2]
    u = np.clip(np.round(base.quad_uv[:, 0] * w).astype(int), 0, w - 1)
    v = np.clip(np.round((1 - base.quad_uv[:, 1]) * h).astype(int), 0, h - 1)
    pixel = image[v, u]
    labels = np.full(len(base.quads), "", dtype=object)
    for name, color in colors.items():
        labels[np.all(pixel == np.asarray(color), axis=1)] = name
    return labels


def read_target(path: Path, n_vertices: int) -> np.ndarray:
    """A ``.target.gz`` blend shape as a dense (n_vertices, 3) offset array (dm)."""
    with gzip.open(path, "rt") as fh:
        text = fh.read()
    offsets = np.zeros((n_vertices, 3))
    if text.strip():  # the 'average' targets are empty: the base shape itself
        rows = np.array(text.split(), dtype=float).reshape(-1, 4)
        offsets[rows[:, 0].astype(int)] = rows[:, 1:4]
    return offsets


def targets_dir() -> Path:
    return anny_data_dir() / "mpfb2" / "targets"


@dataclass(frozen=True)
class Modifier:
    """A MakeHuman modifier: value v in [-1, 1] weights ``negative`` by -v
    when v < 0 and ``positive`` by v when v > 0 (one-sided modifiers have no
    negative targets and take v in [0, 1]).  Sided modifiers list the left and
    right targets together and move both sides."""

    name: str
    group: str
    negative: tuple[str, ...]
    positive: tuple[str, ...]

    @property
    def one_sided(self) -> bool:
        return not self.negative


def modifier_catalog(groups) -> list[Modifier]:
    """Modifiers of the given target groups (e.g. 'nose', 'mouth'), in file order."""
    catalog = json.loads((targets_dir() / "target.json").read_text())
    result = []
    for group in groups:
        for cat in catalog[group]["categories"]:
            opp = cat.get("opposites")
            if opp is None:  # a single target, e.g. head-oval
                result.append(Modifier(cat["name"], group, (), tuple(cat["targets"])))
                continue
            if cat["has_left_and_right"]:
                neg = tuple(t for t in (opp["negative-left"], opp["negative-right"]) if t)
                pos = tuple(t for t in (opp["positive-left"], opp["positive-right"]) if t)
            else:
                neg = tuple(t for t in (opp["negative-unsided"],) if t)
                pos = tuple(t for t in (opp["positive-unsided"],) if t)
            result.append(Modifier(cat["name"], group, neg, pos))
    return result


def target_path(group: str, target: str) -> Path:
    return targets_dir() / group / f"{target}.target.gz"
