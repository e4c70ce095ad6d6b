"""Chromaticity spread of a rendered face (the measure behind the textured-stimuli tests)."""
import numpy as np
from scipy.ndimage import binary_erosion

BACKGROUND_TOLERANCE = 3   # 8-bit levels: pixels this close to the background are not face
RIM_PX = 2                 # antialiased rim mixes with the background: left out


def face_pixels(image: np.ndarray, background=(0.94, 0.94, 0.94)) -> np.ndarray:
    """(m, 3) float RGB of the face's pixels (not the background, not the rim)."""
    bg = np.rint(np.asarray(background) * 255)
    face = np.abs(image.astype(float) - bg).max(axis=2) > BACKGROUND_TOLERANCE
    face = binary_erosion(face, iterations=RIM_PX)
    return image[face].astype(float)


def chromaticity_spread(image: np.ndarray, q: float = 95.0) -> float:
    """q-th percentile of the face pixels' rg-chromaticity distance from their median."""
    px = face_pixels(image)
    rg = px[:, :2] / np.maximum(px.sum(axis=1, keepdims=True), 1.0)
    return float(np.percentile(np.linalg.norm(rg - np.median(rg, axis=0), axis=1), q))


def median_chromaticity(image: np.ndarray) -> np.ndarray:
    px = face_pixels(image)
    return np.median(px[:, :2] / np.maximum(px.sum(axis=1, keepdims=True), 1.0), axis=0)
