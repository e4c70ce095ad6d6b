"""From a photo to a textured face of the face set (the 3D-CariNet capability).

MediaPipe's face mesh finds 468 landmarks, a regularised least-squares fit
places the face set's PCA identity and a pinhole camera on them, and the photo
is projected onto the fitted mesh as per-vertex colour in one of 3D-CariNet's
four texture styles.  The result is a member of the face set's topology, so
every caricature method applies to it.  Needs the ``photo`` extra
(``pip install 'caricature-study[photo]'``: MediaPipe 0.10.14, OpenCV).

Public API
----------
face_from_photo(image, *, texture_style="natural") -> PhotoFace
PhotoFace                     -- vertices, faces, colors, camera, reprojection_error_px, ...
TEXTURE_STYLES, apply_style   -- "natural", "green", "orange", "black-and-white"
load_photo, detect_landmarks, detect_faces, Landmarks, mediapipe_available
fit_landmarks, landmark_model, Fit
                              -- fit_landmarks(..., image=photo) also corrects the shape from the
                                 face crop's pixels (generators.photo.image_regressor)
Camera                        -- the fitted pinhole camera (generators.camera.Camera)
load_correspondence, build_correspondence, Correspondence
                              -- where the landmarks sit on the face set (built from renders
                                 the caller passes: render_views)
draw_mesh                     -- the fitted mesh over the photo (PIL image)
"""
from generators.camera import Camera
from generators.photo.correspondence import Correspondence, build_correspondence, load_correspondence
from generators.photo.fit import Fit, fit_landmarks, landmark_model
from generators.photo.landmarks import (Landmarks, detect_faces, detect_landmarks, load_photo,
                                        mediapipe_available)
from generators.photo.overlay import draw_mesh
from generators.photo.photoface import PhotoFace, face_from_photo
from generators.photo.texture import TEXTURE_STYLES, apply_style

__all__ = ["face_from_photo", "PhotoFace", "TEXTURE_STYLES", "apply_style", "load_photo",
           "detect_landmarks", "detect_faces", "Landmarks", "mediapipe_available", "fit_landmarks",
           "landmark_model", "Camera", "Fit", "load_correspondence", "build_correspondence",
           "Correspondence", "draw_mesh"]
