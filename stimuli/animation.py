"""Expression animations and sheets (paper Figs. 5 and 11).

A continuous sweep of the strength t animates an expression: t from 0
(neutral) through 1 (the expression) to ``t_max`` (its exaggeration); the
meshes come from :mod:`generators.expressions.sweep`.  Frames share one
framing so the face does not jump, and can be shaded renders or sketches
(:mod:`stimuli.feature_lines`).  GIFs are written with Pillow; MP4 needs the
optional ``imageio-ffmpeg`` package.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from caristudy_common.errors import BadInput
from generators.expressions.fdt import canonical_expression, check_strength, express
from generators.expressions.recipes import EXPRESSIONS
from generators.expressions.sweep import DEFAULT_FRAMES, DEFAULT_T_MAX, expression_frames
from stimuli.feature_lines import default_reference, render_sketch
from stimuli.render import STUDY_YAW_DEG, Framing, Renderer, contact_sheet

STYLES = ("shaded", "sketch")
DEFAULT_FPS = 10
HOLD_FRAMES = 3          # repeats of the first and last frame, so the ends read
SHEET_STRENGTHS = (0.5, 1.0, 1.5)


def render_frames(frames, faces, *, style: str = "shaded", size: int = 384, yaw: float | None = None,
                  seed: int = 0, reference=None, renderer=None, sketch_style=None) -> list:
    """Render meshes with one shared framing; returns (size, size, 3) uint8 images.

    style : 'shaded' (the study's render) or 'sketch' (moment-based strokes)
    reference : neutral shape that places the sketch's brows (default: the built-in
        template for the built-in topology, else the first frame)
    """
    if style not in STYLES:
        raise BadInput(f"animation style must be one of {', '.join(STYLES)}, got {style!r}")
    frames = [np.asarray(f, dtype=float) for f in frames]
    yaw = STUDY_YAW_DEG if yaw is None else float(yaw)
    framing = Framing.of(*frames, yaw=yaw)
    if style == "sketch" and reference is None:
        # the brows are placed once, on the neutral (or built-in) shape, so they ride the expression
        reference = default_reference(frames[0], np.asarray(faces))
    own = renderer is None
    renderer = renderer or Renderer(size=size)
    try:
        images = []
        for f in frames:
            if style == "sketch":
                images.append(render_sketch(renderer, f, faces, seed=seed, yaw=yaw, framing=framing,
                                            style=sketch_style, reference=reference))
            else:
                images.append(renderer.render(f, faces, yaw=yaw, framing=framing))
        return images
    finally:
        if own:
            renderer.close()


def write_animation(path, images, *, fps: float = DEFAULT_FPS, hold: int = HOLD_FRAMES,
                    bounce: bool = True) -> Path:
    """Write frames as a looping GIF (Pillow) or an MP4 (imageio-ffmpeg).

    hold : extra copies of the first and last frame; bounce : play back down to t = 0
    """
    from PIL import Image

    path = Path(path)
    if not images:
        raise BadInput("an animation needs at least one frame")
    if not 0 < fps <= 60:
        raise BadInput(f"frames per second must be in (0, 60], got {fps!r}")
    seq = [images[0]] * hold + list(images) + [images[-1]] * hold
    if bounce:
        seq += list(images[-2:0:-1])
    suffix = path.suffix.lower()
    if not path.parent.exists():
        raise BadInput(f"{path.parent}: no such folder")
    if suffix == ".gif":
        pil = [Image.fromarray(np.asarray(im)) for im in seq]
        # one adaptive palette shared by all frames (built from a few of them side
        # by side) keeps the colours from flickering
        picks = sorted({0, len(images) // 4, len(images) // 2, 3 * len(images) // 4, len(images) - 1})
        swatch = Image.fromarray(np.concatenate([np.asarray(images[i]) for i in picks], axis=1))
        palette = swatch.convert("P", palette=Image.ADAPTIVE, colors=255)
        quant = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in pil]
        quant[0].save(path, save_all=True, append_images=quant[1:], duration=int(round(1000 / fps)),
                      loop=0, optimize=False, disposal=1)
    elif suffix == ".mp4":
        try:
            import imageio.v3 as iio
            import imageio_ffmpeg  # noqa: F401  (the plugin imageio needs for MP4)
        except ImportError:
            raise BadInput("MP4 export needs the imageio-ffmpeg package "
                           "(pip install imageio-ffmpeg); write a .gif instead") from None
        iio.imwrite(path, np.stack([np.asarray(im) for im in seq]), fps=fps, codec="libx264")
    else:
        raise BadInput(f"{path}: animations are written as .gif or .mp4, not {suffix or 'no suffix'!r}")
    return path


def animate(vertices, faces, expression: str, path, *, t_max: float = DEFAULT_T_MAX,
            n_frames: int = DEFAULT_FRAMES, style: str = "shaded", size: int = 384,
            yaw: float | None = None, fps: float = DEFAULT_FPS, seed: int = 0, face_set=None) -> Path:
    """Animation of an expression sweeping t from 0 to ``t_max`` (paper Fig. 11); returns the path."""
    _, frames = expression_frames(vertices, expression, t_max=t_max, n_frames=n_frames, face_set=face_set)
    images = render_frames(frames, faces, style=style, size=size, yaw=yaw, seed=seed)
    return write_animation(path, images, fps=fps)


def expression_sheet(vertices, faces, *, strengths=SHEET_STRENGTHS, expressions=EXPRESSIONS,
                     style: str = "shaded", size: int = 256, yaw: float | None = None, seed: int = 0,
                     face_set=None, renderer=None):
    """Contact sheet: one row per expression, one column per strength (PIL image).

    The neutral face heads every row, and every tile shares one framing.
    """
    ts = [check_strength(t) for t in strengths]
    names = [canonical_expression(e) for e in expressions]
    v = np.asarray(vertices, dtype=float)
    meshes = []
    for name in names:
        meshes.append(v)
        meshes += [express(v, name, t, face_set=face_set) for t in ts]
    images = render_frames(meshes, faces, style=style, size=size, yaw=yaw, seed=seed, renderer=renderer)
    return contact_sheet(images, columns=len(ts) + 1, cell=size, row_labels=names,
                         column_labels=["neutral"] + [f"t = {t:g}" for t in ts])
