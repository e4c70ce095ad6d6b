"""The documentation's pictures of the photo pipeline (``python docs/figures/photo.py --out docs``).

- ``photo_overlay.png``: the astronaut photo, the fitted mesh drawn over it
  through the fitted camera (with MediaPipe's landmarks), the same for the
  mirrored photo;
- ``photo_textured.png``: the textured face at the study's 30 degree view in
  the four texture styles (cartoonized, as in the study), and without
  cartoonization;
- ``photo_caricatures.png``: the textured face and its caricatures by the
  study's five methods (a method whose model is missing is left out, named);
- ``photo_pose.png``: renders of a face that is not in the population at
  -30, 0 and +30 degrees of yaw with the mesh fitted to each render drawn over it.
"""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from caristudy_common.errors import BadInput

CELL = 320
CROP_MARGIN = 0.3    # crop around the face, fraction of its box size


def _crop_box(face, scale):
    """A square around the projected mesh, moved (and shrunk if need be) to stay inside the photo."""
    h, w = (s * scale for s in face.camera.image_size)
    px = face.camera.project(face.vertices) * scale
    (x0, y0), (x1, y1) = px.min(axis=0), px.max(axis=0)
    side = min(max(x1 - x0, y1 - y0) * (1 + 2 * CROP_MARGIN), w, h)
    left = float(np.clip((x0 + x1 - side) / 2, 0, w - side))
    top = float(np.clip((y0 + y1 - side) / 2, 0, h - side))
    return tuple(int(round(v)) for v in (left, top, left + side, top + side))


def overlay_figure(photo, face, mirrored_face):
    from PIL import Image

    from generators.photo.overlay import draw_mesh
    from stimuli.render import contact_sheet

    scale = 4
    box = _crop_box(face, scale)
    big = np.asarray(Image.fromarray(photo).resize((photo.shape[1] * scale, photo.shape[0] * scale),
                                                   Image.LANCZOS))
    plain = Image.fromarray(big).crop(box)
    over = draw_mesh(photo, face.vertices, face.faces, face.camera, alpha=0.5, scale=scale,
                     landmarks=face.landmarks.points).crop(box)
    wire = draw_mesh(photo, face.vertices, face.faces, face.camera, alpha=0.25, scale=scale,
                     wireframe=True).crop(box)
    flipped = np.ascontiguousarray(photo[:, ::-1])
    mbox = _crop_box(mirrored_face, scale)
    mirror = draw_mesh(flipped, mirrored_face.vertices, mirrored_face.faces, mirrored_face.camera,
                       alpha=0.5, scale=scale).crop(mbox)
    images = [np.asarray(i) for i in (plain, over, wire, mirror)]
    labels = ["photo (skimage astronaut)",
              f"fit + landmarks ({face.reprojection_error_px:.2f} px)",
              "fitted mesh, wireframe",
              f"mirrored photo ({mirrored_face.reprojection_error_px:.2f} px)"]
    return contact_sheet(images, labels, columns=4, cell=CELL)


def textured_figure(face):
    from stimuli.cartoon import Cartoon
    from stimuli.render import Framing, Renderer, contact_sheet

    from generators.photo.texture import TEXTURE_STYLES

    framing = Framing.of(face.vertices, yaw=30.0)
    images, labels = [], []
    with Renderer(CELL * 2) as renderer:
        for style in TEXTURE_STYLES:
            styled = face.with_style(style)
            images.append(renderer.render(styled.vertices, styled.faces, framing=framing,
                                          vertex_colors=styled.colors))
            labels.append(style)
        images.append(renderer.render(face.vertices, face.faces, framing=framing,
                                      vertex_colors=face.natural_colors, cartoon=Cartoon.off()))
        labels.append("natural, no cartoonization")
        grey = np.repeat(face.observed[:, None], 3, axis=1)
        images.append(renderer.render(face.vertices, face.faces, framing=framing, vertex_colors=grey,
                                      cartoon=Cartoon.off()))
        labels.append("observed in the photo (white)")
    return contact_sheet(images, labels, columns=3, cell=CELL)


def caricature_figure(face):
    from generators import STUDY_METHODS, caricaturize
    from stimuli.render import Framing, Renderer, contact_sheet

    meshes, labels, missing = [face.vertices], ["fitted face (original)"], []
    for method in STUDY_METHODS:
        try:
            meshes.append(caricaturize(method, face.vertices))
            labels.append(method)
        except BadInput as exc:
            missing.append(f"{method} ({exc})")
    framing = Framing.of(*meshes, yaw=30.0)
    with Renderer(CELL * 2) as renderer:
        images = [renderer.render(v, face.faces, framing=framing, vertex_colors=face.colors)
                  for v in meshes]
    return contact_sheet(images, labels, columns=len(images), cell=CELL), missing


def pose_figure(face_set, seed: int = 777):
    from stimuli.cartoon import Cartoon
    from stimuli.render import Renderer, RenderSettings, contact_sheet

    from generators.faces import load_face_model
    from generators.faces.sampling import identity_vertices, sample_identities
    from generators.photo.correspondence import paint_holes
    from generators.photo.fit import fit_landmarks, landmark_model
    from generators.photo.landmarks import detect_landmarks
    from generators.photo.overlay import draw_mesh
    from stimuli.landmark_views import render_landmark_views

    model = load_face_model()
    truth = identity_vertices(sample_identities(model, 1, seed=seed), model)[0]
    settings = RenderSettings(size=CELL * 2, cartoon=Cartoon.off())
    lm_model = landmark_model(face_set, render_views=render_landmark_views)
    images, labels = [], []
    with Renderer(settings=settings) as renderer:
        for yaw in (-30.0, 0.0, 30.0):
            image = renderer.render(truth, face_set.faces, yaw=yaw, color=(0.8, 0.65, 0.55))
            paint_holes(image, settings.background)
            fit = fit_landmarks(detect_landmarks(image), lm_model, image=image)
            images.append(np.asarray(draw_mesh(image, fit.vertices, face_set.faces, fit.camera, alpha=0.45)))
            labels.append(f"render at yaw {yaw:+.0f}: fitted yaw {fit.camera.angles_deg['yaw']:+.1f}, "
                          f"{fit.reprojection_error_px:.1f} px")
    return contact_sheet(images, labels, columns=3, cell=CELL)


@click.command()
@click.option("--out", type=click.Path(file_okay=False), default="docs", show_default=True)
def main(out):
    """Write the photo pipeline's documentation pictures."""
    from skimage import data

    from generators.faces import default_face_set
    from generators.photo.photoface import face_from_photo
    from stimuli.landmark_views import render_landmark_views

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    photo = np.ascontiguousarray(data.astronaut())
    face_set = default_face_set()
    face = face_from_photo(photo, face_set=face_set, render_views=render_landmark_views)
    mirrored = face_from_photo(np.ascontiguousarray(photo[:, ::-1]), face_set=face_set,
                               render_views=render_landmark_views)
    overlay_figure(photo, face, mirrored).save(out / "photo_overlay.png")
    textured_figure(face).save(out / "photo_textured.png")
    sheet, missing = caricature_figure(face)
    sheet.save(out / "photo_caricatures.png")
    pose_figure(face_set).save(out / "photo_pose.png")
    click.echo(f"wrote {out}/photo_overlay.png, photo_textured.png, photo_caricatures.png, photo_pose.png")
    for m in missing:
        click.echo(f"left out of photo_caricatures.png: {m}")


if __name__ == "__main__":
    main()
