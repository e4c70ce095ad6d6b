"""`caristudy faces from-photo PHOTO --out face.ply`: a textured face of the face set from a photo."""
from __future__ import annotations

import json
from pathlib import Path

import click

from caristudy_common.errors import BadInput
from generators.photo.texture import TEXTURE_STYLES


@click.command("from-photo")
@click.argument("photo", type=click.Path(dir_okay=False))
@click.option("--out", "out", type=click.Path(dir_okay=False), required=True,
              help="Output mesh (.ply or .obj) with per-vertex colours, in the face set's topology.")
@click.option("--texture-style", type=click.Choice(TEXTURE_STYLES), default="natural", show_default=True,
              help="3D-CariNet's texture styles: colours as photographed, or a green, orange or "
                   "black-and-white restyling.")
@click.option("--faces", "faces_dir", type=click.Path(file_okay=False), default=None,
              help="Fit in a user face set (a folder of meshes of one topology) instead of the built-in one.")
@click.option("--focal-px", type=float, default=None,
              help="The photo's focal length in pixels, if known (default: a normal lens).")
@click.option("--overlay", type=click.Path(dir_okay=False), default=None,
              help="Also write a PNG of the fitted mesh drawn over the photo.")
@click.option("--preview", type=click.Path(dir_okay=False), default=None,
              help="Also write a PNG of the textured face at the study's 30 degree view.")
def from_photo(photo, out, texture_style, faces_dir, focal_px, overlay, preview):
    """Fit a face of the face set to the one face in PHOTO and texture it from the photo.

    Prints the fit's summary (landmark reprojection error in pixels, head
    angles) as JSON.  A photo without a face, with several faces or with a
    face under 40 px wide is refused (exit 2).
    """
    from generators.photo.photoface import face_from_photo
    from stimuli.landmark_views import render_landmark_views

    out = Path(out)
    if out.suffix.lower() not in (".ply", ".obj"):
        raise BadInput(f"{out}: unsupported mesh format (use .ply or .obj)")
    face_set = None
    if faces_dir is not None:
        from generators.faces import FaceSet

        face_set = FaceSet.from_folder(faces_dir)
    # a face set of a new topology gets its landmark correspondence from renders of its mean face
    face = face_from_photo(Path(photo), texture_style=texture_style, face_set=face_set, focal_px=focal_px,
                           render_views=render_landmark_views)
    try:
        face.write(out)
    except OSError as exc:
        raise BadInput(f"{out}: cannot write there ({exc.strerror})") from None
    summary = {"photo": str(photo), "out": str(out), **face.summary()}
    summary.pop("coefficients")
    if overlay:
        from generators.photo.landmarks import load_photo
        from generators.photo.overlay import draw_mesh

        image = load_photo(photo)
        scale = max(1, int(round(400 / max(face.landmarks.face_width_px, 1.0))))
        _save(draw_mesh(image, face.vertices, face.faces, face.camera, scale=min(scale, 4)), overlay)
        summary["overlay"] = str(overlay)
    if preview:
        from PIL import Image

        from stimuli.render import Renderer

        with Renderer(512) as renderer:
            _save(Image.fromarray(renderer.render(face.vertices, face.faces, vertex_colors=face.colors)),
                  preview)
        summary["preview"] = str(preview)
    click.echo(json.dumps(summary))


def _save(image, path) -> None:
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        image.save(path)
    except (OSError, ValueError) as exc:
        raise BadInput(f"{path}: cannot write the picture ({exc})") from None
