"""Renders of a mean face for the photo pipeline's landmark correspondence.

``generators.photo.correspondence`` finds where MediaPipe's landmarks sit on a
face set's surface by running the detector on renders of its mean face from
several views; it renders nothing itself and takes
:func:`render_landmark_views` (its ``RenderViews``) from the caller.
"""
from __future__ import annotations

import numpy as np

from generators.camera import Camera
from stimuli.cartoon import Cartoon
from stimuli.render import Framing, Renderer, RenderSettings, render_camera


def pitch_matrix(degrees: float) -> np.ndarray:
    """(3, 3) rotation about +x by ``degrees`` (positive turns +y towards +z: the face looks down)."""
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def render_landmark_views(vertices, faces, views, size: int) -> list:
    """Render ``vertices`` at each ``(yaw, pitch)`` of ``views`` (degrees), without cartoonization.

    Every view shares one framing (the mesh's bounding sphere); pitch turns
    the mesh about the framing's centre before the yaw.

    Returns
    -------
    list of ``(image (size, size, 3) uint8, camera, background)``: ``camera``
    (:class:`generators.camera.Camera`) maps the given, unpitched vertices to
    the image's pixels; ``background`` is the sRGB floats of the background.
    """
    vertices = np.asarray(vertices, float)
    faces = np.asarray(faces, np.int64)
    framing = Framing.of(vertices)
    settings = RenderSettings(size=int(size), cartoon=Cartoon.off())
    centre = np.asarray(framing.centre)
    out = []
    with Renderer(settings=settings) as renderer:
        for yaw, pitch in views:
            pitched = (vertices - centre) @ pitch_matrix(pitch).T + centre
            image = renderer.render(pitched, faces, yaw=yaw, framing=framing)
            camera = render_camera(framing, yaw, settings.size)
            camera = Camera(rotation=camera.rotation @ pitch_matrix(pitch), translation=camera.translation,
                            focal_px=camera.focal_px, principal=camera.principal, centre=camera.centre,
                            image_size=camera.image_size)
            out.append((image, camera, settings.background))
    return out
