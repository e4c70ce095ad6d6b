"""From a photo to a textured face of the face set: landmarks, fit, texture."""
from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from caristudy_common.errors import BadInput
from generators.photo import fit as fit_mod
from generators.photo.landmarks import (INSTALL_HINT, Landmarks, check_photo, detect_landmarks, load_photo,
                                        mediapipe_available)
from generators.photo.texture import MeshTexturing, apply_style, check_style, texture_from_photo


@dataclass(frozen=True, eq=False)
class PhotoFace:
    """A face fitted to a photo, in the face set's topology.

    vertices : (n, 3) float64, metres, the face set's frame (+x the person's left, +y up, facing +z)
    faces : (f, 3) int64, the face set's triangles
    colors : (n, 3) float64 sRGB in [0, 1], in ``texture_style``
    natural_colors : (n, 3) the colours as photographed (before the style)
    texture_style : one of ``TEXTURE_STYLES``
    observed : (n,) in [0, 1], how much of each vertex's colour comes from the photo itself
    camera : :class:`generators.camera.Camera`
    landmarks : :class:`generators.photo.landmarks.Landmarks`
    reprojection_error_px : mean landmark reprojection error (px), weighted by reliability
    landmark_errors_px : (468,) each landmark's error
    coefficients : (K,) standardised PCA coefficients of the identity
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    natural_colors: np.ndarray
    texture_style: str
    observed: np.ndarray
    camera: fit_mod.Camera
    landmarks: Landmarks
    reprojection_error_px: float
    landmark_errors_px: np.ndarray
    coefficients: np.ndarray

    def with_style(self, texture_style: str) -> "PhotoFace":
        """The same face in another texture style."""
        check_style(texture_style)
        return replace(self, colors=apply_style(self.natural_colors, texture_style),
                       texture_style=texture_style)

    def rgba(self) -> np.ndarray:
        """(n, 4) float colours for ``stimuli.render.Renderer.render(vertex_colors=...)``."""
        return np.column_stack([self.colors, np.ones(len(self.colors))])

    def colors_uint8(self) -> np.ndarray:
        return np.clip(np.rint(self.colors * 255.0), 0, 255).astype(np.uint8)

    def summary(self) -> dict:
        """JSON-serialisable description (camera, fit quality, style)."""
        return {"reprojection_error_px": round(self.reprojection_error_px, 3),
                "median_landmark_error_px": round(float(np.median(self.landmark_errors_px)), 3),
                "face_width_px": round(self.landmarks.face_width_px, 1),
                "texture_style": self.texture_style,
                "observed_fraction": round(float(np.mean(self.observed > 0.5)), 3),
                "camera": self.camera.as_dict(),
                "coefficients": np.round(self.coefficients, 6).tolist()}

    def write(self, path) -> Path:
        """Write the coloured mesh (PLY keeps the face set's vertex order; OBJ too)."""
        from generators.faces import write_mesh

        return write_mesh(path, self.vertices, self.faces, vertex_colors=self.colors_uint8())


@lru_cache(maxsize=4)
def _texturing_for(face_set) -> MeshTexturing:
    return MeshTexturing.of(face_set.stats.mean, face_set.faces, face_set.regions)


def face_from_photo(image, *, texture_style: str = "natural", face_set=None,
                    focal_px: float | None = None, shape_prior: float = fit_mod.SHAPE_PRIOR,
                    render_views=None, name: str | None = None,
                    shape_regressor="default", image_regressor="default") -> PhotoFace:
    """Fit a face of the face set (default: the built-in one) to the one face in a photo.

    Parameters
    ----------
    image : (h, w, 3) uint8 RGB array, or the path of an image file
    texture_style : "natural", "green", "orange" or "black-and-white" (3D-CariNet's styles)
    face_set : FaceSet whose PCA and topology the face is fitted in (default ``default_face_set()``)
    focal_px : focal length in pixels when known; default a normal lens (see ``fit.FOCAL_GUESS``)
    shape_prior : pull towards the population mean (see ``fit.SHAPE_PRIOR``)
    render_views : renders the face set's mean face when its topology has no landmark
        correspondence yet (``generators.photo.correspondence.RenderViews``, e.g.
        ``stimuli.landmark_views.render_landmark_views``); the built-in face set needs none
    name : how error messages call an image given as an array (default "photo")
    shape_regressor : see :func:`generators.photo.fit.fit_landmarks` (None: the geometric fit's shape)
    image_regressor : see :func:`generators.photo.fit.fit_landmarks` (None: the landmarks' estimate
        without the image regressor's correction)

    Raises
    ------
    BadInput for an unreadable image, no face, several faces or a tiny face
    (the message names the problem), or MediaPipe not being installed.
    """
    check_style(texture_style)
    if not mediapipe_available():
        raise BadInput(f"photos need MediaPipe, which is not installed ({INSTALL_HINT})")
    if isinstance(image, (str, Path)):
        what = str(image)
        img = load_photo(image)
    else:
        what = name or "photo"
        img = check_photo(image, what)
    if face_set is None:
        from generators.faces import default_face_set

        face_set = default_face_set()
    model = fit_mod.landmark_model(face_set, render_views=render_views)
    landmarks = detect_landmarks(img, what)
    fitted = fit_mod.fit_landmarks(landmarks, model, shape_prior=shape_prior, focal_px=focal_px,
                                    shape_regressor=shape_regressor, image=img,
                                    image_regressor=image_regressor)
    natural, observed, _ = texture_from_photo(img, fitted.vertices, fitted.camera, landmarks.points,
                                              _texturing_for(face_set))
    return PhotoFace(vertices=fitted.vertices, faces=face_set.faces,
                     colors=apply_style(natural, texture_style), natural_colors=natural,
                     texture_style=texture_style, observed=observed, camera=fitted.camera,
                     landmarks=landmarks, reprojection_error_px=fitted.reprojection_error_px,
                     landmark_errors_px=fitted.errors_px, coefficients=fitted.coefficients)

