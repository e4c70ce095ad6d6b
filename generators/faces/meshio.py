"""Reading and writing single meshes (PLY / OBJ) without reordering vertices."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from caristudy_common.errors import BadInput

MESH_SUFFIXES = (".ply", ".obj")


def mesh_files(folder) -> list:
    """The OBJ/PLY files of a folder, sorted by name.

    Raises
    ------
    BadInput when ``folder`` is not a folder or holds no mesh.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise BadInput(f"{folder}: not a folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise BadInput(f"{folder}: no .ply or .obj meshes in this folder")
    return files


def read_mesh(path) -> tuple:
    """Read a triangle mesh, keeping the file's vertex order.

    Returns
    -------
    vertices : (n, 3) float64
    faces : (f, 3) int64

    Raises
    ------
    BadInput if the file is missing, not a mesh, or not made of triangles.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise BadInput(f"{path}: no such file")
    try:
        mesh = trimesh.load(path, process=False, maintain_order=True, force="mesh")
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise BadInput(f"{path}: not a readable mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise BadInput(f"{path}: not a triangle mesh (no vertices or no faces)")
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def write_mesh(path, vertices, faces, vertex_colors=None) -> Path:
    """Write a mesh (format from the suffix, .ply or .obj); returns the path."""
    import trimesh

    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise BadInput(f"{path}: unsupported mesh format (use one of {', '.join(MESH_SUFFIXES)})")
    path.parent.mkdir(parents=True, exist_ok=True)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int32)
    if path.suffix.lower() == ".ply":
        _write_ply_double(path, vertices, faces, vertex_colors)
        return path
    mesh = trimesh.Trimesh(vertices, faces, process=False, vertex_colors=vertex_colors)
    mesh.export(path)
    return path


def _write_ply_double(path, vertices, faces, vertex_colors=None):
    """Binary PLY with float64 coordinates (trimesh's exporter writes float32,
    which would lose the 1e-9 round trip the generators' tests rely on)."""
    from plyfile import PlyData, PlyElement

    fields = [("x", "f8"), ("y", "f8"), ("z", "f8")]
    if vertex_colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.empty(len(vertices), dtype=fields)
    vert["x"], vert["y"], vert["z"] = vertices.T
    if vertex_colors is not None:
        colors = np.asarray(vertex_colors)
        if colors.dtype.kind == "f":
            colors = np.clip(np.rint(colors * 255), 0, 255)
        colors = colors.astype(np.uint8)
        vert["red"], vert["green"], vert["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    face = np.empty(len(faces), dtype=[("vertex_indices", "i4", (3,))])
    face["vertex_indices"] = faces
    PlyData([PlyElement.describe(vert, "vertex"), PlyElement.describe(face, "face")]).write(str(path))
