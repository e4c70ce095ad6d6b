"""`caristudy generate`: caricature one mesh and print its quality flags."""
from __future__ import annotations

import json
from pathlib import Path

import click

from caristudy_common.errors import BadInput


def _parse_sets(items) -> dict:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise BadInput(f"--set expects name=value, got {item!r}")
        out[name.strip()] = value.strip()
    return out


def _study_methods(study_path) -> tuple:
    """(generator rows, external sources) of a study file's [method.<id>] tables."""
    if study_path is None:
        return {}, {}
    from caristudy_common.tomlfile import read_toml
    from stimuli.config import method_tables

    path = Path(study_path).expanduser()
    return method_tables(read_toml(path, "study file").get("method"), base=path.resolve().parent,
                         where=str(path))


def _list_methods(rows: dict, externals: dict) -> None:
    """One line per method: id, source, label, summary (an unusable row says why)."""
    from generators.registry import available_methods

    for mid, row in available_methods(rows).items():
        try:
            info = row.describe()
            where = info.get("callable") or (f"base {info['base']}" if row.source == "variant" else "")
            click.echo("\t".join([mid, row.source, info["label"], row.summary] + ([where] if where else [])))
        except BadInput as exc:
            click.echo(f"{mid}\t{row.source}\tUNUSABLE\t{exc}")
    for mid, source in externals.items():
        click.echo(f"{mid}\t{source.kind}\t{source.label or mid}\t{source.kind} from {source.path} "
                   "(stimuli build only)")


@click.command("generate")
@click.option("--method", "method", default=None, metavar="M",
              help="edfm, sela, geo1, geo2, deep, geo (10 knobs, no preset), an installed method "
                   "(entry point group caristudy.methods) or, with --study, a [method.<id>] of the "
                   "study file; --list shows them.")
@click.option("--list", "list_methods", is_flag=True,
              help="Print every method (id, source, label, summary) and exit.")
@click.option("--study", "study_path", type=click.Path(dir_okay=False), default=None,
              help="Study file whose [method.<id>] tables (callable, base) are known to --method and --list.")
@click.option("--input", "input_path", type=click.Path(dir_okay=False),
              help="Input mesh (PLY or OBJ) in the face set's topology (any mesh for sela).")
@click.option("--output", "output_path", type=click.Path(dir_okay=False),
              help="Where to write the caricature (.ply or .obj).")
@click.option("--preset", default=None, help="A preset of the method (geo: geo1, geo2).")
@click.option("--set", "sets", multiple=True, metavar="NAME=VALUE",
              help="Set a parameter (repeatable); --list-params shows them.")
@click.option("--seed", type=int, default=None,
              help="Seed for methods that sample (deep); the rule-based methods are deterministic.")
@click.option("--list-params", is_flag=True, help="Print the method's parameters and exit.")
@click.option("--input-photo", "input_photo", type=click.Path(dir_okay=False), default=None,
              help="A face photograph instead of --input: fitted to the face set and textured "
                   "(needs the photo extra: MediaPipe).")
@click.option("--texture-style", default="natural", show_default=True,
              help="With --input-photo: natural, green, orange or black-and-white.")
@click.option("--expression", default=None,
              help="Apply a facial expression after the caricature (happy/smile, sad, fear, "
                   "surprise, anger, disgust).")
@click.option("--strength", type=float, default=1.0, show_default=True,
              help="Expression strength t: 0 neutral, 1 the expression, >1 exaggerated.")
def generate(method, list_methods, study_path, input_path, output_path, preset, sets, seed, list_params,
             input_photo, texture_style, expression, strength):
    """Caricature one mesh (or a face photo) with method M; prints the quality flags as JSON."""
    from generators.faces import default_face_set, read_mesh, write_mesh
    from generators.quality import quality_flags
    from generators.registry import (caricaturize, keeps_fixed_vertices, lookup, method_params,
                                     resolve_params)

    rows, externals = _study_methods(study_path)
    if list_methods:
        _list_methods(rows, externals)
        return
    if method is None:
        raise BadInput("generate needs --method M (or --list to see the methods)")
    if method in externals:
        raise BadInput(f"method {method!r} takes its {externals[method].kind} from {externals[method].path}; "
                       "it has nothing to generate (`caristudy stimuli build` uses it)")
    method_id = method
    method = lookup(method, rows)
    params = _parse_sets(sets)
    declared = method_params(method)
    if list_params:
        for p in declared:
            click.echo(f"{p.name}\tdefault={p.default}\trange=[{p.low}, {p.high}]\t{p.help}")
        return
    if bool(input_path) == bool(input_photo) or not output_path:
        raise BadInput("generate needs one of --input IN or --input-photo PHOTO, and --output OUT")
    if expression is not None:
        from generators.expressions.fdt import canonical_expression, check_strength

        expression, strength = canonical_expression(expression), check_strength(strength)
    if seed is not None and any(p.name == "seed" for p in declared):
        params.setdefault("seed", seed)
    resolved = resolve_params(method, params, preset)  # fail on bad parameters before loading
    out = Path(output_path)
    if out.suffix.lower() not in (".ply", ".obj"):
        raise BadInput(f"{out}: unsupported mesh format (use .ply or .obj)")
    face_set = default_face_set()
    colors = None
    if input_photo:
        from generators.photo import face_from_photo
        from stimuli.landmark_views import render_landmark_views

        photo_face = face_from_photo(input_photo, face_set=face_set, texture_style=texture_style,
                                     render_views=render_landmark_views)
        vertices, faces, colors = photo_face.vertices, photo_face.faces, photo_face.colors
    else:
        vertices, faces = read_mesh(input_path)
    result = caricaturize(method, vertices, face_set=face_set, faces=faces, **resolved)
    if expression is not None:
        # caricature first, then expression: the methods were built on neutral faces
        from generators.expressions import express

        result = express(result, expression, strength, face_set=face_set)
    write_mesh(out, result, faces, vertex_colors=colors)
    flags = quality_flags(vertices, result, face_set, faces=faces,
                          expect_fixed=keeps_fixed_vertices(method, resolved))
    click.echo(json.dumps({"method": method_id, "preset": preset, "params": resolved,
                           "expression": expression, "strength": strength if expression else None,
                           "output": str(out), "quality": flags}, indent=1))
