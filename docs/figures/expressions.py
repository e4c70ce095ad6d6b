"""The figures of docs/expressions.md: ``python docs/figures/expressions.py docs``.

- expressions_regions.png   the 16 muscle regions (paper Fig. 4), hard cells and blend weights
- expressions_fit.png       anny's target blend vs the fitted FDT at t = 1, and the error
- expressions_sheet.png     six expressions of a study identity at t = 0.5, 1, 1.5 (shaded)
- expressions_strip.png     frames of the smile animation, t = 0 .. 1.5 (paper Fig. 11)
- sketch_pipeline.png       render, rendering path, large strokes, final sketch
- sketch_expressions.png    sketches of the six expressions (paper Fig. 10)
- sketch_sheet.png          the expression sheet in the sketch style
- expressions_caricature.png  expressions applied to a (stand-in) caricature, shaded and sketched
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

SIZE = 384


def _identity(index: int = 0):
    from generators.faces import load_face_model, study_faces

    names, vertices, _ = study_faces()
    return names[index], vertices[index], load_face_model().faces


def _label(img: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    ImageDraw.Draw(im).text((6, 4), text, fill=(0, 0, 0))
    return np.asarray(im)


def regions_figure(path: Path) -> None:
    import colorsys

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from generators.expressions import REGION_NAMES
    from generators.expressions.fdt import builtin_reference, builtin_regions
    from stimuli.render import Renderer

    reference, faces = builtin_reference()
    regions = builtin_regions()
    # neighbouring regions get far-apart hues
    order = [0, 8, 4, 12, 2, 10, 6, 14, 1, 9, 5, 13, 3, 11, 7, 15]
    colours = np.array([colorsys.hsv_to_rgb(order[i] / 16.0, 0.55 + 0.3 * (i % 2), 0.95) for i in range(16)])
    with Renderer(size=SIZE) as r:
        hard = r.render(reference, faces, yaw=0.0, vertex_colors=colours[regions.labels])
        soft = r.render(reference, faces, yaw=0.0, vertex_colors=regions.weights @ colours)
        side = r.render(reference, faces, yaw=30.0, vertex_colors=regions.weights @ colours)
    fig, axes = plt.subplots(1, 4, figsize=(15, 4.4), gridspec_kw={"width_ratios": [1, 1, 1, 0.55]})
    for ax, img, title in zip(axes, (hard, soft, side), ("hard cells", "blend weights", "blend weights, 30°")):
        ax.imshow(img)
        ax.set_title(title)
        ax.axis("off")
    axes[3].axis("off")
    for i, name in enumerate(REGION_NAMES):
        axes[3].add_patch(plt.Rectangle((0.0, 1 - (i + 1) / 16.5), 0.12, 0.8 / 16.5, color=colours[i]))
        axes[3].text(0.16, 1 - (i + 0.6) / 16.5, name.replace("_", " "), va="center", fontsize=9)
    fig.suptitle("16 muscle-based regions of the facial mask (geodesic cells of seeds, Gaussian-blended)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def fit_figure(path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")

    from generators.expressions import EXPRESSIONS, express
    from generators.expressions import targets
    from stimuli.render import Framing, Renderer, contact_sheet

    name, v, faces = _identity(1)
    images, labels = [], []
    cmap = matplotlib.colormaps["magma_r"]
    with Renderer(size=256) as r:
        for expression in EXPRESSIONS:
            # the identity with the blend targets added as MakeHuman does (in metres)
            truth = v + targets.expression_offsets_fine(expression)
            fitted = express(v, expression, 1.0)
            framing = Framing.of(v, truth, fitted, yaw=30.0)
            err_mm = 1000 * np.linalg.norm(fitted - truth, axis=1)
            colours = cmap(np.clip(err_mm / 4.0, 0, 1))[:, :3]
            images += [r.render(truth, faces, framing=framing), r.render(fitted, faces, framing=framing),
                       r.render(fitted, faces, framing=framing, vertex_colors=colours)]
            labels += [f"{expression}: targets", f"{expression}: FDT t=1",
                       f"error (0-4 mm), max {err_mm.max():.1f}"]
    contact_sheet(images, labels, columns=6, cell=256).save(path)


def sheet_figures(shaded_path: Path, sketch_path: Path) -> None:
    from stimuli.animation import expression_sheet

    _, v, faces = _identity(0)
    expression_sheet(v, faces, size=256).save(shaded_path)
    expression_sheet(v, faces, size=256, style="sketch", seed=3).save(sketch_path)


def strip_figure(path: Path) -> None:
    from generators.expressions.sweep import expression_frames
    from stimuli.animation import render_frames
    from stimuli.render import contact_sheet

    _, v, faces = _identity(0)
    ts, frames = expression_frames(v, "smile", t_max=1.5, n_frames=7)
    images = render_frames(frames, faces, size=256)
    contact_sheet(images, [f"t = {t:.2f}" for t in ts], columns=7, cell=256).save(path)


def sketch_figures(pipeline_path: Path, expressions_path: Path) -> None:
    from generators.expressions import EXPRESSIONS, express
    from stimuli import feature_lines, strokes
    from stimuli.render import Framing, Renderer, contact_sheet

    _, v, faces = _identity(0)
    size = 640
    framing = Framing.of(v, yaw=30.0)
    style = strokes.SketchStyle()
    with Renderer(size=size) as r:
        shaded = r.render(v, faces, framing=framing)
        lines = feature_lines.mesh_feature_lines(v, faces, framing=framing, size=size)
        _, edges = strokes.image_feature_lines(shaded)
        path_img = np.full((size, size, 3), 255.0)
        path_img[edges > 0.2] = (150, 150, 150)
        path_img = path_img * (1 - lines.main[..., None])
        scaled = style.scaled(size)
        large = np.ones((size, size))
        large_shapes = strokes.large_strokes(lines.main, int(round(scaled.window)))
        rows = np.array([[s.xc, s.yc, s.theta, max(s.height, scaled.stroke_width), max(s.width, scaled.stroke_width),
                          0.06, 0.85] for s in large_shapes])
        strokes.paint_strokes(large, rows)
        large_rgb = np.repeat(np.clip(np.rint(large * 255), 0, 255).astype(np.uint8)[..., None], 3, axis=2)
        final = feature_lines.render_sketch(r, v, faces, seed=0, framing=framing)
        image_only = strokes.sketch_image(shaded, seed=0)
        tiles = [shaded, path_img.astype(np.uint8), large_rgb, final, image_only]
        titles = ["render (study view)", "rendering path: mesh lines (black), image edges (grey)",
                  f"large strokes only ({len(large_shapes)}, s = {scaled.window:.1f} px)",
                  "sketch_mesh: + small strokes, pupils", "sketch_image: edges of the render only"]
        contact_sheet(tiles, titles, columns=5, cell=size // 2 + 64).save(pipeline_path)

        meshes = [v] + [express(v, e, 1.0) for e in EXPRESSIONS]
        framing = Framing.of(*meshes, yaw=30.0)
        images = [feature_lines.render_sketch(r, m, faces, seed=1, framing=framing) for m in meshes]
    contact_sheet(images, ["neutral"] + list(EXPRESSIONS), columns=4, cell=320).save(expressions_path)


def caricature_figure(path: Path) -> None:
    """Expressions on a caricature (the stand-in caricature set): caricature first, then expression."""
    from generators.expressions import express
    from generators.faces import builtin_caricatures
    from stimuli.feature_lines import render_sketch
    from stimuli.render import Framing, Renderer, contact_sheet

    car = builtin_caricatures()
    v, faces = car.vertices[3], car.faces
    steps = [("caricature", "neutral", 0.0), ("+ happy", "happy", 1.0), ("+ surprise", "surprise", 1.0),
             ("+ anger", "anger", 1.5)]
    meshes = [express(v, e, t) for _, e, t in steps]
    framing = Framing.of(*meshes, yaw=30.0)
    with Renderer(size=320) as r:
        shaded = [r.render(m, faces, framing=framing) for m in meshes]
        drawn = [render_sketch(r, m, faces, seed=2, framing=framing) for m in meshes]
    labels = [f"{name} (t = {t:g})" if t else name for name, _, t in steps]
    contact_sheet(shaded + drawn, labels + labels, columns=4, cell=320).save(path)


def main(out: str = "docs") -> None:
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    regions_figure(folder / "expressions_regions.png")
    fit_figure(folder / "expressions_fit.png")
    sheet_figures(folder / "expressions_sheet.png", folder / "sketch_sheet.png")
    strip_figure(folder / "expressions_strip.png")
    sketch_figures(folder / "sketch_pipeline.png", folder / "sketch_expressions.png")
    caricature_figure(folder / "expressions_caricature.png")


if __name__ == "__main__":
    main(*sys.argv[1:])
