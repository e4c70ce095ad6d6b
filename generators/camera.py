"""The pinhole camera: model points to camera space, depth and image pixels.

Camera space: x right, y up, the camera at the origin looking down ``-z``;
a model point ``x`` is at ``P = R (x - c) + T`` and its depth is ``-P_z``.
Its image point is ``principal + f (P_x, -P_y) / depth`` (pixels, x right,
y down).

Pixel conventions (named, because two are in use):

- ``CONTINUOUS``: pixel ``(i, j)`` covers ``[i, i + 1) x [j, j + 1)``, its
  centre at ``+0.5`` (OpenCV's remap after a half-pixel shift, PIL's
  polygons, MediaPipe's normalised landmarks times the image size).  The photo
  fit and the landmark back-projection use it.
- ``CENTRED``: pixel centres at integers, so a rounded coordinate is an array
  index (z-buffers and line rasterisers).  ``CENTRED = CONTINUOUS - 0.5``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CONTINUOUS = "continuous"
CENTRED = "centred"
PIXEL_CONVENTIONS = (CONTINUOUS, CENTRED)
CENTRED_OFFSET = 0.5     # CONTINUOUS coordinate of the first pixel's centre


@dataclass(frozen=True)
class Camera:
    """A pinhole camera.

    rotation : (3, 3) model -> camera
    translation : (3,) camera-space position of ``centre`` (metres; z < 0 in front of the camera)
    focal_px : focal length in pixels
    principal : (2,) principal point (``CONTINUOUS`` pixels, x right, y down)
    centre : (3,) model point the rotation turns about
    image_size : (height, width) in pixels
    """

    rotation: np.ndarray
    translation: np.ndarray
    focal_px: float
    principal: np.ndarray
    centre: np.ndarray
    image_size: tuple

    @classmethod
    def looking_at(cls, centre, rotation, distance: float, size: int, fov_deg: float) -> "Camera":
        """The camera of a square ``size`` x ``size`` image with vertical field of view
        ``fov_deg``, ``distance`` in front of ``centre`` (the principal point at the
        image centre)."""
        focal = 0.5 * size / np.tan(np.radians(fov_deg) / 2.0)
        return cls(rotation=np.asarray(rotation, float), translation=np.array([0.0, 0.0, -float(distance)]),
                   focal_px=float(focal), principal=np.array([0.5 * size, 0.5 * size]),
                   centre=np.asarray(centre, float), image_size=(int(size), int(size)))

    def camera_space(self, vertices) -> np.ndarray:
        """(..., 3) points in camera space (metres); depth is ``-z``."""
        return (np.asarray(vertices, float) - self.centre) @ self.rotation.T + self.translation

    def project_camera_space(self, points, convention: str = CONTINUOUS) -> tuple:
        """Pixel x, y (each (...,)) and depth of camera-space points, in ``convention``."""
        p = np.asarray(points, float)
        depth = -p[..., 2]
        x = self.principal[0] + self.focal_px * p[..., 0] / depth
        y = self.principal[1] - self.focal_px * p[..., 1] / depth
        if convention == CENTRED:
            x, y = x - CENTRED_OFFSET, y - CENTRED_OFFSET
        elif convention != CONTINUOUS:
            raise ValueError(f"pixel convention must be one of {PIXEL_CONVENTIONS}, got {convention!r}")
        return x, y, depth

    def project(self, vertices, convention: str = CONTINUOUS) -> np.ndarray:
        """Image pixel coordinates (..., 2), x right, y down, in ``convention``."""
        x, y, _ = self.project_camera_space(self.camera_space(vertices), convention)
        return np.stack([x, y], axis=-1)

    def rays(self, pixels, convention: str = CONTINUOUS) -> tuple:
        """Camera-space rays through image points (k, 2): origins (k, 3) at the
        camera, directions (k, 3) with z = -1."""
        px = np.asarray(pixels, float).reshape(-1, 2)
        if convention == CENTRED:
            px = px + CENTRED_OFFSET
        elif convention != CONTINUOUS:
            raise ValueError(f"pixel convention must be one of {PIXEL_CONVENTIONS}, got {convention!r}")
        directions = np.column_stack([(px[:, 0] - self.principal[0]) / self.focal_px,
                                      (self.principal[1] - px[:, 1]) / self.focal_px,
                                      -np.ones(len(px))])
        return np.zeros_like(directions), directions

    def depth(self, vertices) -> np.ndarray:
        """Distance in front of the camera (metres) along its axis."""
        return -self.camera_space(vertices)[..., 2]

    def towards_camera(self, vertices) -> np.ndarray:
        """(..., 3) unit vectors in model space from each point towards the camera."""
        p = self.camera_space(vertices)
        d = -p @ self.rotation  # back to model space
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    @property
    def distance(self) -> float:
        """Camera distance from ``centre`` (metres)."""
        return float(np.linalg.norm(self.translation))

    @property
    def angles_deg(self) -> dict:
        """Head yaw (about +y; positive turns the nose to the viewer's right), pitch, roll.

        Same convention as ``stimuli.render.yaw_matrix``: a render at yaw +30
        and the fit of that render both report about +30.
        """
        from scipy.spatial.transform import Rotation

        yaw, pitch, roll = Rotation.from_matrix(self.rotation).as_euler("YXZ", degrees=True)
        return {"yaw": float(yaw), "pitch": float(pitch), "roll": float(roll)}

    def as_dict(self) -> dict:
        return {"model": "pinhole", "rotation": np.round(self.rotation, 9).tolist(),
                "translation_m": [float(t) for t in self.translation], "focal_px": float(self.focal_px),
                "principal_px": [float(c) for c in self.principal],
                "centre_m": [float(c) for c in self.centre], "image_size": list(self.image_size),
                **{f"{k}_deg": round(v, 3) for k, v in self.angles_deg.items()}}
