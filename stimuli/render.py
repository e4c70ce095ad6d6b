"""Offscreen rendering of face meshes with pyrender (Mesa EGL, no display).

The study's view (paper section 5.2): the mask rotated ``yaw`` degrees about the
vertical axis (default 30), a fixed perspective camera looking down -z, fixed
lights, smooth shading, neutral background.  Framing is decided by a
``Framing`` (centre and radius) so that an original and its caricatures share
the same scale: pass the framing of the whole group to every render.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

# pyrender pins PyOpenGL 3.1.0, which works with Mesa's software EGL.
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

STUDY_YAW_DEG = 30.0
DEFAULT_SIZE = 768
SKIN_RGBA = (0.89, 0.80, 0.74, 1.0)  # floats: pyrender divides integers by 255
BACKGROUND_RGBA = (1.0, 1.0, 1.0, 1.0)
FIELD_OF_VIEW_DEG = 25.0
FRAME_MARGIN = 1.08  # radius padding so a grown caricature is never cropped


@dataclass(frozen=True)
class Framing:
    """Where the camera looks and how much it must see.

    centre : (3,) float, point the camera aims at (before the yaw rotation)
    radius : float, radius of the sphere that must stay inside the frame
    """

    centre: tuple
    radius: float

    @classmethod
    def of(cls, *vertex_sets) -> "Framing":
        pts = np.concatenate([np.asarray(v, float).reshape(-1, 3) for v in vertex_sets])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre = (lo + hi) / 2.0
        radius = float(np.linalg.norm(pts - centre, axis=1).max())
        return cls(tuple(float(c) for c in centre), radius)


def yaw_matrix(degrees: float) -> np.ndarray:
    """(3, 3) rotation about +y by ``degrees``."""
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class Renderer:
    """A reusable offscreen renderer (creating the GL context is the costly part)."""

    def __init__(self, size: int = DEFAULT_SIZE):
        import pyrender

        self.size = int(size)
        self._pyrender = pyrender
        self._renderer = pyrender.OffscreenRenderer(self.size, self.size)

    def close(self):
        self._renderer.delete()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def render(self, vertices, faces, *, yaw: float = STUDY_YAW_DEG, framing: Framing | None = None,
               color=SKIN_RGBA, vertex_colors=None) -> np.ndarray:
        """Render one mesh; returns an (size, size, 3) uint8 RGB image."""
        import trimesh

        pyrender = self._pyrender
        vertices = np.asarray(vertices, dtype=float)
        framing = framing or Framing.of(vertices)
        centre = np.asarray(framing.centre)
        rotated = (vertices - centre) @ yaw_matrix(yaw).T
        mesh = trimesh.Trimesh(rotated, np.asarray(faces), process=False)
        normals = mesh.vertex_normals
        material = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=tuple(float(c) for c in color), metallicFactor=0.0,
            roughnessFactor=0.7, doubleSided=True)
        primitive = pyrender.Primitive(
            positions=rotated.astype(np.float32), normals=normals.astype(np.float32),
            indices=np.asarray(faces, dtype=np.uint32),
            color_0=None if vertex_colors is None else np.asarray(vertex_colors, np.float32),
            material=material, mode=pyrender.constants.GLTF.TRIANGLES)
        scene = pyrender.Scene(bg_color=BACKGROUND_RGBA, ambient_light=(0.12, 0.12, 0.12))
        scene.add(pyrender.Mesh([primitive]))
        fov = np.radians(FIELD_OF_VIEW_DEG)
        distance = framing.radius * FRAME_MARGIN / np.sin(fov / 2.0)
        camera_pose = np.eye(4)
        camera_pose[2, 3] = distance
        scene.add(pyrender.PerspectiveCamera(yfov=fov, znear=distance / 10, zfar=distance * 10),
                  pose=camera_pose)
        key = np.eye(4)
        key[:3, :3] = _look_rotation(np.array([0.5, 0.6, 1.0]))
        scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=2.2), pose=key)
        fill = np.eye(4)
        fill[:3, :3] = _look_rotation(np.array([-0.7, 0.1, 0.8]))
        scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=0.8), pose=fill)
        color_img, _ = self._renderer.render(scene)
        return np.ascontiguousarray(color_img[..., :3])


def _look_rotation(direction_to_light: np.ndarray) -> np.ndarray:
    """Rotation whose -z axis points from the light towards the origin."""
    z = direction_to_light / np.linalg.norm(direction_to_light)
    up = np.array([0.0, 1.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def contact_sheet(images, labels=None, columns: int | None = None, cell: int = 256):
    """Tile images (H, W, 3 uint8) into one PIL image with optional labels."""
    from PIL import Image, ImageDraw

    images = list(images)
    columns = columns or min(len(images), 6)
    rows = int(np.ceil(len(images) / columns))
    label_h = 18 if labels else 0
    sheet = Image.new("RGB", (columns * cell, rows * (cell + label_h)), "white")
    draw = ImageDraw.Draw(sheet)
    for i, img in enumerate(images):
        r, c = divmod(i, columns)
        tile = Image.fromarray(np.asarray(img)).resize((cell, cell), Image.LANCZOS)
        sheet.paste(tile, (c * cell, r * (cell + label_h) + label_h))
        if labels:
            draw.text((c * cell + 4, r * (cell + label_h) + 2), str(labels[i]), fill="black")
    return sheet
