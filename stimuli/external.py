"""Methods whose shapes or images come from a folder (``[method.<id>] meshes`` / ``images``).

``meshes = "DIR"``: one mesh (OBJ or PLY) per identity, named by identity
(``id01.obj``; for a build from a ``faces`` folder, the face file's stem
works too).  Each is rendered by the build exactly like a generated
caricature of that identity: same texture, framing, camera, lighting and
cartoonization, so that only the shape tells the methods apart.  It must
share the face set's topology, or be registered to it first
(``register = true``, the registration of ``caristudy faces register``).

``images = "DIR"``: one pre-rendered image per identity (PNG, JPEG, ...),
named the same way.  Each is checked (readable), made square by padding with
the set's background (never stretched), scaled to the set's size and stored
as PNG like the rendered images; a warning names every file that cannot
match the others (not square, another size, another background, a lossy
format), and one says that the build did not render them.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from caristudy_common.errors import BadInput

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff")
BACKGROUND_TOLERANCE = 8   # sRGB levels (0-255): a border median further than this from the set's is "another background"
CODE_VERSION = "1"         # bump when the conversion of images changes (with this file's digest, in the render key)


def code_digest() -> str:
    """Digest of this module: part of a converted image's cache key."""
    return hashlib.sha256(Path(__file__).read_bytes()).hexdigest()[:16] + "." + CODE_VERSION


def identity_files(method: str, kind: str, folder: Path, names, stems=None) -> dict:
    """``{identity: file}`` in ``folder`` for every identity.

    Parameters
    ----------
    method : the method id (for messages); kind : ``meshes`` or ``images``
    names : the build's identity names (``id01`` ...)
    stems : per identity, another accepted file stem (the face file's), or None

    Raises
    ------
    BadInput naming the file expected for an identity that has none, or the
    two files that could both be an identity's.
    """
    from generators.faces.meshio import MESH_SUFFIXES

    suffixes = MESH_SUFFIXES if kind == "meshes" else IMAGE_SUFFIXES
    by_stem: dict = {}
    for p in sorted(Path(folder).iterdir()):
        if p.is_file() and p.suffix.lower() in suffixes:
            by_stem.setdefault(p.stem, []).append(p)
    out = {}
    for i, name in enumerate(names):
        wanted = [name] + ([stems[i]] if stems and stems[i] and stems[i] != name else [])
        found = [p for s in wanted for p in by_stem.get(s, [])]
        where = f"[method.{method}] {kind} = {str(folder)!r}"
        if not found:
            shown = " or ".join(f"{folder / s}{suffixes[0]}" for s in wanted)
            raise BadInput(f"{where}: no {kind[:-1]} for identity {name}: expected {shown} "
                           f"(or another of {', '.join(suffixes)})")
        if len(found) > 1:
            raise BadInput(f"{where}: identity {name} has two files, {found[0].name} and {found[1].name}; "
                           "keep one")
        out[name] = found[0]
    return out


def read_mesh_in_topology(path: Path, triangles, method: str) -> np.ndarray:
    """Vertices of ``path`` when it has the build's triangles; BadInput naming the file otherwise."""
    from generators.faces import read_mesh

    vertices, faces = read_mesh(path)
    triangles = np.asarray(triangles)
    if len(vertices) < int(triangles.max()) + 1 or faces.shape != triangles.shape \
            or not np.array_equal(faces, triangles):
        raise BadInput(f"{path}: {len(vertices)} vertices and {len(faces)} triangles, not the face set's "
                       f"topology ({int(triangles.max()) + 1} vertices, {len(triangles)} triangles in its "
                       f"order); set register = true in [method.{method}] to register it first")
    return vertices


def convert_image(path: Path, size: int, background) -> tuple:
    """A pre-rendered image as the set's: square, ``size`` px, RGB, over ``background``.

    Parameters
    ----------
    path : image file; size : the set's width = height in px
    background : the set's background, sRGB floats in [0, 1]

    Returns
    -------
    (image (size, size, 3) uint8, list of str: why it cannot match the others)

    Raises
    ------
    BadInput naming the file when it cannot be read as an image.
    """
    from PIL import Image, UnidentifiedImageError

    bg = tuple(int(round(c * 255.0)) for c in background)
    try:
        with Image.open(path) as im:
            im.load()
            fmt, mode, (w, h) = im.format, im.mode, im.size
            if mode in ("RGBA", "LA", "PA") or (mode == "P" and "transparency" in im.info):
                rgba = im.convert("RGBA")
                flat = Image.new("RGBA", rgba.size, bg + (255,))
                flat.alpha_composite(rgba)
                rgb = flat.convert("RGB")
            else:
                rgb = im.convert("RGB")
    except (OSError, UnidentifiedImageError, ValueError) as exc:
        raise BadInput(f"{path}: not a readable image ({exc})") from None
    if w < 1 or h < 1:
        raise BadInput(f"{path}: empty image ({w}x{h})")
    notes = []
    pixels = np.asarray(rgb)
    border = np.concatenate([pixels[0], pixels[-1], pixels[:, 0], pixels[:, -1]])
    seen = tuple(int(c) for c in np.median(border, axis=0))
    if max(abs(a - b) for a, b in zip(seen, bg)) > BACKGROUND_TOLERANCE:
        notes.append(f"its background (border median RGB {seen}) is not the set's {bg}")
    side = max(w, h)
    if w != h:
        square = Image.new("RGB", (side, side), bg)
        square.paste(rgb, ((side - w) // 2, (side - h) // 2))
        rgb = square
        notes.append(f"{w}x{h} is not square: padded with the set's background to {side}x{side} "
                     "(not stretched)")
    if side != size:
        rgb = rgb.resize((size, size), Image.LANCZOS)
        notes.append(f"{'up' if side < size else 'down'}scaled from {side}x{side} to the set's {size}x{size}")
    if fmt not in ("PNG", "BMP", "TIFF"):
        notes.append(f"{fmt or 'unknown'} format: converted to PNG (its compression is not the others')")
    return np.asarray(rgb, dtype=np.uint8), notes
