"""Pictures that show a fit: the fitted mesh drawn over the photo through the fitted camera.

A small software renderer (painter's algorithm: triangles far to near, flat
Lambert shading), so it needs no GL context and draws in the photo's own
pixel grid with the photo's camera; the study renderer in ``stimuli`` is for
the stimuli themselves.
"""
from __future__ import annotations

import numpy as np

from generators.operators import vertex_normals

LIGHT_DIRECTION = (-0.4, 0.5, 1.0)   # camera space, towards the light
MESH_RGB = (0.55, 0.75, 1.0)
LANDMARK_RGB = (255, 40, 40)


def draw_mesh(image, vertices, faces, camera, *, alpha: float = 0.55, colors=None,
              wireframe: bool = False, landmarks=None, scale: int = 1):
    """The photo with the mesh drawn over it; returns a PIL image.

    Parameters
    ----------
    image : (h, w, 3) uint8 photo
    vertices, faces : the fitted mesh; camera : its :class:`Camera`
    alpha : opacity of the mesh
    colors : (n, 3) per-vertex sRGB floats (default a flat blue, shaded)
    wireframe : draw triangle edges as well
    landmarks : (L, 2) points to mark (e.g. the detected landmarks)
    scale : upsampling of the output (for small faces)
    """
    from PIL import Image, ImageDraw

    h, w = image.shape[:2]
    base = Image.fromarray(np.asarray(image)).resize((w * scale, h * scale), Image.LANCZOS).convert("RGBA")
    layer = Image.new("RGBA", base.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(layer)
    px = camera.project(vertices) * scale
    cam = camera.camera_space(vertices)
    normals = vertex_normals(np.asarray(vertices, float), faces) @ camera.rotation.T
    fn = normals[faces].mean(axis=1)
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    towards = -cam[faces].mean(axis=1)
    towards /= np.linalg.norm(towards, axis=1, keepdims=True)
    front = (fn * towards).sum(axis=1) > 0
    light = np.asarray(LIGHT_DIRECTION) / np.linalg.norm(LIGHT_DIRECTION)
    shade = 0.35 + 0.65 * np.clip(fn @ light, 0.0, 1.0)
    base_rgb = (np.asarray(colors, float)[faces].mean(axis=1) if colors is not None
                else np.tile(MESH_RGB, (len(faces), 1)))
    rgb = np.clip(base_rgb * shade[:, None], 0.0, 1.0)
    order = np.argsort(cam[faces][:, :, 2].mean(axis=1))  # most negative z = farthest first
    a = int(round(255 * alpha))
    for f in order:
        if not front[f]:
            continue
        pts = [tuple(p) for p in px[faces[f]]]
        fill = tuple(int(round(255 * c)) for c in rgb[f]) + (a,)
        draw.polygon(pts, fill=fill, outline=(20, 30, 60, min(255, a + 60)) if wireframe else None)
    out = Image.alpha_composite(base, layer).convert("RGB")
    if landmarks is not None:
        d = ImageDraw.Draw(out)
        r = max(1, scale // 2)
        for x, y in np.asarray(landmarks) * scale:
            d.ellipse([x - r, y - r, x + r, y + r], fill=LANDMARK_RGB)
    return out
