"""Previews for the experimenter: study and frontal views, turntables (GIF or MP4),
and contact sheets of the methods' caricatures.

Inputs are mesh files (OBJ/PLY) or ids of the built-in study identities
(``id01`` ... ``id12``), optionally caricatured first with one method.
:func:`method_sheet` renders the study's view of some study identities under
each method, one row per identity, all images of a row framed alike so that
sizes compare (``docs/figures/generators_contact_sheet.py`` writes the
documentation's sheet with it).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from caristudy_common.errors import BadInput
from stimuli.config import MAX_IDENTITIES
from stimuli.render import FRONTAL_YAW_DEG, Framing, Renderer, RenderSettings, contact_sheet

IDENTITY_ID = re.compile(r"^id(\d{2,})$")
SHEET_METHODS = ("edfm", "sela", "geo1", "geo2")
SHEET_IDENTITIES = (0, 3, 1, 5)   # id01, id04, id02, id06: two men and two women
VIEWS = {"study": None, "frontal": FRONTAL_YAW_DEG}
TURNTABLE_FRAMES = 36
TURNTABLE_SWEEP_DEG = 60.0
TURNTABLE_FPS = 12


class PreviewMesh(tuple):
    """``(label, vertices)`` with the identity's ``look`` (albedo and iris, or None) attached."""

    def __new__(cls, label, vertices, look=None):
        obj = super().__new__(cls, (label, vertices))
        obj.look = look
        return obj


def load_inputs(inputs, *, method=None, params=None, seed: int = 0, textured: bool = True):
    """Meshes for previews: ``[(label, vertices)]`` (:class:`PreviewMesh`) and the shared triangles.

    ``inputs`` are mesh paths or built-in identity ids; with ``method`` each is
    caricatured first (``generators.caricaturize``).  Built-in identities carry
    the look their stimuli have (texture unless ``textured`` is false, iris); a
    mesh file carries its vertex colours or texture, if any.
    """
    if not inputs:
        raise BadInput("give at least one mesh file or identity id (id01 ...)")
    meshes, triangles = [], None
    builtin = None
    for item in inputs:
        match = IDENTITY_ID.match(str(item))
        if match and not Path(item).exists():
            if builtin is None:
                from generators.faces import load_face_model, study_faces

                index = max(int(IDENTITY_ID.match(str(i)).group(1)) for i in inputs if IDENTITY_ID.match(str(i)))
                if not 1 <= index <= MAX_IDENTITIES:
                    raise BadInput(f"{item}: built-in identities are id01 ... id{MAX_IDENTITIES}")
                names, vertices, identities = study_faces(n=index, seed=seed)
                builtin = ({n: (v, ident, i) for i, (n, v, ident) in enumerate(zip(names, vertices, identities))},
                           load_face_model().faces)
            if item not in builtin[0]:
                raise BadInput(f"{item}: not a built-in identity (id01 ... id{len(builtin[0]):02d})")
            (v, ident, i), f = builtin[0][item], builtin[1]
            from stimuli.build import _look_seed, builtin_look

            look = builtin_look(v, f, ident, _look_seed(seed, i), textured=textured)
        else:
            from generators.faces import read_mesh
            from stimuli.build import _mesh_look

            v, f = read_mesh(item)
            look = _mesh_look(Path(item), len(v))
        if triangles is not None and not np.array_equal(f, triangles):
            raise BadInput(f"{item}: its triangles differ from the first input's (previews share one topology)")
        triangles = np.asarray(f)
        meshes.append(PreviewMesh(Path(str(item)).stem, np.asarray(v, float), look))
    if method:
        from generators import caricaturize
        from stimuli.methods import resolve_params

        p = resolve_params(method, dict(params or {}))
        meshes = [PreviewMesh(f"{m[0]} {method}", np.asarray(caricaturize(method, m[1], **p), float),
                              m.look) for m in meshes]
    return meshes, triangles


def render_views(meshes, triangles, *, views=("study",), settings: RenderSettings | None = None):
    """One image per mesh and view, all meshes framed together per view.

    Returns ``[(label, image)]``.
    """
    settings = settings or RenderSettings()
    unknown = [v for v in views if v not in VIEWS]
    if unknown:
        raise BadInput(f"unknown view {unknown[0]!r} (views: {', '.join(VIEWS)})")
    out = []
    with Renderer(settings=settings) as renderer:
        for view in views:
            yaw = settings.yaw if VIEWS[view] is None else VIEWS[view]
            framing = Framing.of(*(m[1] for m in meshes), yaw=yaw)
            for m in meshes:
                out.append((f"{m[0]} {view}", renderer.render(m[1], triangles, yaw=yaw, framing=framing,
                                                              **_look_args(getattr(m, "look", None)))))
    return out


def _look_args(look) -> dict:
    """Renderer.render keywords of a look (see ``stimuli.build.builtin_look``)."""
    look = look or {}
    return {k: look.get(k) for k in ("vertex_colors", "texture", "uv", "iris")}


def save_views(images, path) -> Path:
    """One image as is, several as a contact sheet."""
    from PIL import Image

    path = Path(path)
    if path.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise BadInput(f"{path}: the preview is an image, use .png or .jpg")
    path.parent.mkdir(parents=True, exist_ok=True)
    if len(images) == 1:
        Image.fromarray(images[0][1]).save(path)
    else:
        size = images[0][1].shape[0]
        contact_sheet([im for _, im in images], [lb for lb, _ in images],
                      columns=min(len(images), 6), cell=min(size, 384)).save(path)
    return path


def turntable_frames(vertices, triangles, *, frames: int = TURNTABLE_FRAMES,
                     sweep: float = TURNTABLE_SWEEP_DEG, settings: RenderSettings | None = None,
                     look: dict | None = None):
    """Images of a yaw sweep from -sweep to +sweep and back (a seamless loop).

    ``look`` is the mesh's albedo and iris (``PreviewMesh.look``); without it the mesh is flat.

    The framing is fitted over every yaw of the sweep, so the face keeps its
    size and never leaves the frame.
    """
    if frames < 2:
        raise BadInput(f"a turntable needs at least 2 frames, got {frames}")
    if not 0 < sweep <= 180:
        raise BadInput(f"the sweep must be in (0, 180] degrees, got {sweep}")
    half = frames // 2
    forward = np.linspace(-sweep, sweep, half + 1)
    yaws = np.concatenate([forward, forward[-2:0:-1]])[:frames]
    framing = Framing.of(vertices, yaws=yaws)
    with Renderer(settings=settings or RenderSettings()) as renderer:
        return [renderer.render(vertices, triangles, yaw=float(a), framing=framing, **_look_args(look))
                for a in yaws]


def save_turntable(frames, path, fps: int = TURNTABLE_FPS) -> Path:
    """GIF (Pillow) or MP4 (imageio with its ffmpeg plugin, if installed)."""
    path = Path(path)
    suffix = path.suffix.lower()
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps),
                       loop=0, optimize=False)
    elif suffix == ".mp4":
        try:
            import imageio.v2 as imageio
            import imageio_ffmpeg  # noqa: F401  (the plugin imageio needs for MP4)
        except ImportError:
            raise BadInput(f"{path}: MP4 needs the imageio-ffmpeg package "
                           "(pip install imageio-ffmpeg); use .gif instead") from None
        imageio.mimwrite(path, list(frames), fps=fps, macro_block_size=1)
    else:
        raise BadInput(f"{path}: a turntable is a .gif or an .mp4")
    return path


def render_rows(rows, faces, labels, *, size: int = 512, cell: int = 300):
    """A contact sheet (PIL image) of ``rows`` (lists of (n, 3) vertex arrays), each row framed alike."""
    from tqdm import tqdm

    images = []
    with Renderer(size) as renderer:
        for row in tqdm(rows, desc="rendering", unit="row", leave=False):
            framing = Framing.of(*row)
            images += [renderer.render(v, faces, framing=framing) for v in row]
    return contact_sheet(images, labels, columns=len(rows[0]), cell=cell)


def method_sheet(identities=SHEET_IDENTITIES, methods=SHEET_METHODS, *, face_set=None,
                 params: dict | None = None, size: int = 512, cell: int = 300):
    """Contact sheet of the study identities ``identities`` (indices) under ``methods``,
    each labelled with its flipped triangles (and "not ok" when the quality flags trip)."""
    from generators import caricaturize, keeps_fixed_vertices, quality_flags, resolve_params
    from generators.faces import default_face_set, study_faces

    face_set = face_set or default_face_set()
    names, vertices, _ = study_faces()          # the study's 12 (the sample depends on n)
    params = params or {}
    rows, labels = [], []
    for i in identities:
        x = vertices[i]
        row, lab = [x], [f"{names[i]} original"]
        for m in methods:
            y = caricaturize(m, x, face_set=face_set, **params.get(m, {}))
            flags = quality_flags(x, y, face_set,
                                  expect_fixed=keeps_fixed_vertices(m, resolve_params(m, params.get(m))))
            row.append(y)
            lab.append(f"{names[i]} {m}  flipped {flags['flipped_triangles']}"
                       f"{'' if flags['ok'] else '  (not ok)'}")
        rows.append(row)
        labels += lab
    return render_rows(rows, face_set.faces, labels, size=size, cell=cell)
