"""Dense facial landmarks from a photo with MediaPipe's face mesh.

MediaPipe 0.10.14 is the last release whose wheel carries its models
(``face_detection_*.tflite``, ``face_landmark.tflite``) and the
``mp.solutions`` API; it is an optional dependency (``caricature-study[photo]``).

Two steps, because the face mesh's own detector is the short-range model and
misses faces that fill less than about a fifth of the frame:

1. faces are found with both detectors (full range for small or several faces,
   short range for close-ups) and merged; none, several or a tiny one is
   refused with :class:`BadInput` naming the problem;
2. the face mesh runs on a square crop around the one face, resized to
   ``CROP_SIZE``, and its 468 landmarks are mapped back to photo pixels.
"""
from __future__ import annotations

import contextlib
import os
import sys
import threading
import warnings
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from caristudy_common.errors import BadInput

N_LANDMARKS = 468               # the face mesh's landmarks (the 10 iris points are not used)
MIN_FACE_PX = 40                # narrower detected faces are refused: too few pixels to fit or texture
MIN_DETECTION_SCORE = 0.5
SECOND_FACE_MIN_PX = MIN_FACE_PX  # other faces at least this wide make the photo ambiguous
MERGE_IOU = 0.3                 # detections of the two detectors overlapping this much are one face
CROP_SCALE = 2.2                # crop side / detected box side (the mesh model wants margin)
CROP_SIZE = 384                 # face mesh input crop, px
MIN_PHOTO_PX = 32
MAX_PHOTO_PX = 12000
INSTALL_HINT = "install the photo extra: pip install 'caricature-study[photo]'"


@dataclass(frozen=True)
class Landmarks:
    """MediaPipe face mesh landmarks of one face, in photo pixels.

    points : (468, 2) float64, x right, y down, pixel centres at integer + 0.5
    depth : (468,) float64, MediaPipe's relative depth in pixels (smaller = nearer the camera)
    box : (4,) float64, detected face box x0, y0, x1, y1
    score : float, detection confidence
    image_size : (height, width)
    """

    points: np.ndarray
    depth: np.ndarray
    box: np.ndarray
    score: float
    image_size: tuple

    @property
    def face_width_px(self) -> float:
        return float(self.box[2] - self.box[0])


def mediapipe_available() -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec("mediapipe") is not None
    except (ImportError, ValueError):
        return False


def _mediapipe():
    os.environ.setdefault("GLOG_minloglevel", "2")  # MediaPipe's C++ log lines on stderr
    try:
        import mediapipe as mp
    except ImportError as exc:
        raise BadInput(f"photos need MediaPipe, which is not installed ({INSTALL_HINT})") from exc
    return mp


class _Detector:
    """MediaPipe graphs, created once per process (they are not thread-safe: one lock)."""

    def __init__(self):
        mp = _mediapipe()
        self.lock = threading.Lock()
        self.full_range = mp.solutions.face_detection.FaceDetection(
            model_selection=1, min_detection_confidence=MIN_DETECTION_SCORE)
        self.short_range = mp.solutions.face_detection.FaceDetection(
            model_selection=0, min_detection_confidence=MIN_DETECTION_SCORE)
        self.mesh = mp.solutions.face_mesh.FaceMesh(
            static_image_mode=True, max_num_faces=1, refine_landmarks=False,
            min_detection_confidence=MIN_DETECTION_SCORE)


@lru_cache(maxsize=1)
def _detector() -> _Detector:
    with quiet_native_stderr():
        return _Detector()


@contextlib.contextmanager
def quiet_native_stderr():
    """Silence what MediaPipe's C++ side (TFLite, absl) writes straight to file descriptor 2.

    Its start-up notices would otherwise precede every message of the
    command line; Python's own ``sys.stderr`` writes are flushed first and
    restored after.
    """
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # pytest's capture, notebooks: nothing to silence
        yield
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), fd)
            yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)


def load_photo(path) -> np.ndarray:
    """Read a photo file as (h, w, 3) uint8 RGB, honouring its EXIF orientation."""
    from PIL import Image, ImageOps, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise BadInput(f"{path}: no such file")
    try:
        with Image.open(path) as im:
            im = ImageOps.exif_transpose(im)
            return check_photo(np.asarray(im.convert("RGB")), str(path))
    except (UnidentifiedImageError, OSError) as exc:
        raise BadInput(f"{path}: not a readable image ({exc})") from None


def check_photo(image, what: str = "photo") -> np.ndarray:
    """Validate an image array; returns it as contiguous (h, w, 3) uint8 RGB.

    Grey images are repeated to three channels, an alpha channel is dropped and
    float images are taken to lie in [0, 1].
    """
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise BadInput(f"{what}: expected an RGB image (h, w, 3), got shape {img.shape}")
    img = img[..., :3]
    if img.dtype.kind == "f":
        if not np.isfinite(img).all():
            raise BadInput(f"{what}: the image has non-finite pixel values")
        img = np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
    elif img.dtype != np.uint8:
        if img.dtype.kind not in "ui":
            raise BadInput(f"{what}: unsupported pixel type {img.dtype}")
        img = np.clip(img, 0, 255).astype(np.uint8)
    h, w = img.shape[:2]
    if min(h, w) < MIN_PHOTO_PX or max(h, w) > MAX_PHOTO_PX:
        raise BadInput(f"{what}: {w}x{h} px is outside the supported size "
                       f"({MIN_PHOTO_PX} to {MAX_PHOTO_PX} px a side)")
    return np.ascontiguousarray(img)


def _boxes(result, width: int, height: int) -> list:
    out = []
    for d in result.detections or ():
        b = d.location_data.relative_bounding_box
        x0, y0 = b.xmin * width, b.ymin * height
        out.append((np.array([x0, y0, x0 + b.width * width, y0 + b.height * height]), float(d.score[0])))
    return out


def _iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def detect_faces(image) -> list:
    """Faces in a photo: list of (box x0, y0, x1, y1 in px, score), largest first."""
    img = check_photo(image)
    det = _detector()
    h, w = img.shape[:2]
    with det.lock, warnings.catch_warnings(), quiet_native_stderr():
        warnings.simplefilter("ignore", UserWarning)  # protobuf's GetPrototype deprecation
        found = _boxes(det.full_range.process(img), w, h) + _boxes(det.short_range.process(img), w, h)
    merged = []
    for box, score in sorted(found, key=lambda bs: -bs[1]):
        if all(_iou(box, other) < MERGE_IOU for other, _ in merged):
            merged.append((box, score))
    return sorted(merged, key=lambda bs: -(bs[0][2] - bs[0][0]))


def detect_landmarks(image, what: str = "photo") -> Landmarks:
    """The 468 face mesh landmarks of the one face in a photo.

    Raises
    ------
    BadInput if the photo shows no face, several faces (wider than
    ``SECOND_FACE_MIN_PX``), or a face narrower than ``MIN_FACE_PX``.
    """
    img = check_photo(image, what)
    faces = detect_faces(img)
    if not faces:
        raise BadInput(f"{what}: no face found in the photo")
    big = [f for f in faces if f[0][2] - f[0][0] >= SECOND_FACE_MIN_PX]
    if len(big) > 1:
        widths = ", ".join(f"{f[0][2] - f[0][0]:.0f}" for f in big)
        raise BadInput(f"{what}: {len(big)} faces found (widths {widths} px); "
                       "crop the photo to one face")
    box, score = faces[0]
    width = box[2] - box[0]
    if width < MIN_FACE_PX:
        raise BadInput(f"{what}: the face is too small ({width:.0f} px wide, "
                       f"at least {MIN_FACE_PX} px needed)")
    crop, origin, scale = _crop(img, box)
    det = _detector()
    with det.lock, warnings.catch_warnings(), quiet_native_stderr():
        warnings.simplefilter("ignore", UserWarning)
        result = det.mesh.process(crop)
    if not result.multi_face_landmarks:
        raise BadInput(f"{what}: a face was detected but its landmarks could not be placed "
                       "(is it turned away, covered or blurred?)")
    lm = result.multi_face_landmarks[0].landmark
    xyz = np.array([[p.x, p.y, p.z] for p in lm[:N_LANDMARKS]], dtype=np.float64) * CROP_SIZE
    points = origin + xyz[:, :2] * scale
    return Landmarks(points=points, depth=xyz[:, 2] * scale, box=np.asarray(box, float),
                     score=score, image_size=img.shape[:2])


def _crop(img: np.ndarray, box) -> tuple:
    """Square crop around a box, resized to CROP_SIZE, edge-padded where it leaves the photo.

    Returns the crop, its top-left corner in the photo and photo px per crop px:
    photo = origin + scale * crop in continuous pixel coordinates (both
    cv2.resize and MediaPipe's normalised coordinates use pixel areas).
    """
    import cv2

    cx, cy = (box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0
    side = int(np.ceil(CROP_SCALE * max(box[2] - box[0], box[3] - box[1])))
    x0, y0 = int(np.floor(cx - side / 2.0)), int(np.floor(cy - side / 2.0))
    h, w = img.shape[:2]
    pad = max(0, -x0, -y0, x0 + side - w, y0 + side - h)
    src = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_REPLICATE) if pad else img
    patch = src[y0 + pad:y0 + pad + side, x0 + pad:x0 + pad + side]
    interp = cv2.INTER_AREA if side > CROP_SIZE else cv2.INTER_CUBIC
    crop = cv2.resize(patch, (CROP_SIZE, CROP_SIZE), interpolation=interp)
    return np.ascontiguousarray(crop), np.array([x0, y0], float), side / CROP_SIZE
