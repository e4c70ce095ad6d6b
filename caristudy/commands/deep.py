"""``caristudy deep``: train the deep method, look at it, measure it."""
from __future__ import annotations

import json
import time
from pathlib import Path

import click

from caristudy_common.errors import BadInput

DEFAULT_THREADS = 2


def training_sets(faces_dir=None, caricatures_dir=None):
    """The two domains: the built-in face set and caricature set, or user folders.

    Returns the face FaceSet (its ``caricatures`` attribute set).
    """
    from generators.faces import FaceSet, builtin_caricatures, default_face_set

    if faces_dir is None and caricatures_dir is None:
        return default_face_set()
    if faces_dir is None:
        base = default_face_set()
        return base.with_caricatures(FaceSet.from_folder(caricatures_dir))
    faces = FaceSet.from_folder(faces_dir)
    if caricatures_dir is not None:
        return faces.with_caricatures(FaceSet.from_folder(caricatures_dir))
    builtin = builtin_caricatures()
    if builtin.n_vertices != faces.n_vertices or not (builtin.faces == faces.faces).all():
        raise BadInput(f"{faces_dir}: its topology is not the built-in one; give a caricature "
                       "folder in the same topology with --caricatures")
    return faces.with_caricatures(builtin)


def _check_pair(face_set, caricatures_dir):
    car = face_set.caricatures
    if car.n_vertices != face_set.n_vertices or not (car.faces == face_set.faces).all():
        raise BadInput(f"{caricatures_dir or 'caricature set'}: its meshes do not share the face "
                       f"set's topology ({car.n_vertices} vs {face_set.n_vertices} vertices)")


def parse_config(items) -> dict:
    """``NAME=VALUE`` strings -> TrainConfig overrides, typed like the defaults."""
    from dataclasses import fields

    from generators.deep.train import TrainConfig

    known = {f.name: f for f in fields(TrainConfig)}
    defaults = TrainConfig()
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in known:
            raise BadInput(f"--config {item!r}: expected NAME=VALUE with NAME one of {', '.join(known)}")
        kind = type(getattr(defaults, name))
        try:
            if kind is bool:
                if value.lower() not in ("1", "0", "true", "false", "yes", "no"):
                    raise ValueError(value)
                out[name] = value.lower() in ("1", "true", "yes")
            else:
                out[name] = kind(value)
        except ValueError:
            raise BadInput(f"--config {name}={value!r} is not a valid {kind.__name__}") from None
        if kind in (int, float) and out[name] < 0:
            raise BadInput(f"--config {name}={value} must not be negative")
    return out


@click.group()
def deep():
    """The deep method (StarGAN v2 on meshes with SpiralNet++ convolutions)."""


@deep.command()
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="model folder (checkpoint, model.pt, losses.csv/png, info.json)")
@click.option("--iterations", default=None, type=click.IntRange(1), help="total iterations (default 3000)")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--faces", "faces_dir", default=None, type=click.Path(),
              help="folder of face meshes (default: the built-in population)")
@click.option("--caricatures", "caricatures_dir", default=None, type=click.Path(),
              help="folder of caricature meshes in the same topology (default: built-in stand-in set)")
@click.option("--resume", is_flag=True, help="continue from the last checkpoint in --out")
@click.option("--batch-size", default=None, type=click.IntRange(2), help="meshes per batch (default 8)")
@click.option("--checkpoint-every", default=None, type=click.IntRange(1), help="iterations between checkpoints")
@click.option("--threads", default=DEFAULT_THREADS, show_default=True, type=click.IntRange(1),
              help="CPU threads for torch")
@click.option("--config", "config_sets", multiple=True, metavar="NAME=VALUE",
              help="any TrainConfig field, e.g. --config lambda_cyc=2 --config lr=5e-4 (new runs only)")
@click.option("--init-from", "init_from", default=None, type=click.Path(file_okay=False),
              help="new run only: start from the weights of the checkpoint in this model folder (fine-tuning)")
def train(out_dir, iterations, seed, faces_dir, caricatures_dir, resume, batch_size, checkpoint_every, threads,
          config_sets, init_from):
    """Train (or resume training of) a deep model; deterministic under --seed."""
    from dataclasses import replace

    import torch

    from generators.deep.train import CHECKPOINT_NAME, TrainConfig, Trainer

    torch.set_num_threads(threads)
    face_set = training_sets(faces_dir, caricatures_dir)
    _check_pair(face_set, caricatures_dir)
    out = Path(out_dir)
    args = (face_set.vertices, face_set.caricatures.vertices, face_set.faces, face_set.topology_key)
    overrides = parse_config(config_sets)
    if resume:
        trainer = Trainer.resume(out, *args, iterations=iterations)
        if batch_size or checkpoint_every or overrides or init_from:
            click.echo("note: --batch-size / --checkpoint-every / --config / --init-from are taken from "
                       "the checkpoint", err=True)
    else:
        if (out / CHECKPOINT_NAME).exists():
            raise BadInput(f"{out}: already holds a checkpoint; use --resume or another --out")
        config = replace(TrainConfig(), **overrides)
        if iterations:
            config = replace(config, iterations=iterations)
        if batch_size:
            config = replace(config, batch_size=batch_size)
        if checkpoint_every:
            config = replace(config, checkpoint_every=checkpoint_every)
        if init_from is None:
            trainer = Trainer(*args, seed=seed, config=config)
        elif Path(init_from).resolve() == out.resolve():
            raise BadInput(f"--init-from {init_from}: must be another folder than --out")
        else:
            trainer = Trainer.warm_started(init_from, *args, seed=seed, config=config)
    click.echo(f"training on {len(face_set)} faces and {len(face_set.caricatures)} caricatures, "
               f"work mesh {trainer.hierarchy.sizes[0]} vertices, hierarchy {trainer.hierarchy.sizes}, "
               f"from iteration {trainer.iteration} to {trainer.config.iterations}", err=True)
    trainer.train(out_dir=out)
    click.echo(json.dumps({"out": str(out), "iterations": trainer.iteration,
                           "training_seconds": round(trainer.elapsed, 1),
                           "final_losses": trainer.log[-1] if trainer.log else {}}))


@deep.command()
@click.option("--model", "model_dir", default=None, type=click.Path(), help="model folder (default: committed)")
@click.option("--n", "n_faces", default=40, show_default=True, type=click.IntRange(2))
@click.option("--seed", default=1234, show_default=True, type=int,
              help="seed of the held-out identities (the built-in population uses seed 1)")
@click.option("--smoothing", default=0.0, show_default=True, type=click.FloatRange(0, 20),
              help="displacement smoothing (the method's `smoothing` parameter)")
@click.option("--pairs", default=100, show_default=True, type=click.IntRange(1, 1000),
              help="caricature-source pairs of the built-in set to measure its displacement on")
def evaluate(model_dir, n_faces, seed, smoothing, pairs):
    """Domain, identity and displacement figures for held-out built-in identities (JSON)."""
    import numpy as np

    from generators.deep.evaluate import DomainClassifier, caricature_pairs, displacements_mm, roughness, summary
    from generators.deep.model import load_model
    from generators.faces import default_face_set, load_face_model
    from generators.faces.sampling import identity_vertices, sample_identities

    model = load_model(model_dir)
    fs = default_face_set()
    if model.topology_key != fs.topology_key:
        raise BadInput("deep evaluate works on the built-in topology only")
    inputs = identity_vertices(sample_identities(load_face_model(), n_faces, seed), load_face_model())
    clf = DomainClassifier.fit(fs.vertices, fs.caricatures.vertices)
    out = {}
    for source in ("dataset", "latent"):
        start = time.perf_counter()
        outputs = np.stack([model.translate(v, model.sample_style(seed + i, source=source), smoothing=smoothing)
                            for i, v in enumerate(inputs)])
        ms = 1000 * (time.perf_counter() - start) / n_faces
        out[source] = summary(clf, inputs, outputs)
        out[source]["median_roughness"] = float(np.median(roughness(outputs - inputs, model.transfer,
                                                                    model.transfer.work_faces)))
        out[source]["ms_per_face"] = ms
    sources, cars = caricature_pairs(pairs)
    out["caricature_set"] = {"pairs": pairs,
                             "median_displacement_mm": float(np.median(displacements_mm(sources, cars))),
                             "median_roughness": float(np.median(roughness(cars - sources, model.transfer,
                                                                           model.transfer.work_faces)))}
    click.echo(json.dumps(out, indent=2))


@deep.command()
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False), help="PNG to write")
@click.option("--model", "model_dir", default=None, type=click.Path(), help="model folder (default: committed)")
@click.option("--identities", default=6, show_default=True, type=click.IntRange(1, 12))
@click.option("--styles", default="0,1", show_default=True,
              help="indices of two (or more) built-in caricatures used as style references")
@click.option("--size", default=256, show_default=True, type=click.IntRange(64))
@click.option("--smoothing", default=0.0, show_default=True, type=click.FloatRange(0, 20),
              help="displacement smoothing (the method's `smoothing` parameter)")
def sheet(out_path, model_dir, identities, styles, size, smoothing):
    """Contact sheet: study identities (rows) x reference styles, with the references on top."""
    import numpy as np

    from generators.deep.model import load_model
    from generators.faces import default_face_set, study_faces
    from stimuli.render import Framing, Renderer, contact_sheet

    try:
        style_ids = [int(s) for s in styles.split(",") if s.strip()]
    except ValueError:
        raise BadInput(f"--styles must be comma-separated integers, got {styles!r}") from None
    model = load_model(model_dir)
    fs = default_face_set()
    refs = [fs.caricatures.vertices[i] for i in style_ids]
    names, verts, _ = study_faces()
    rows = []
    for name, v in zip(names[:identities], verts[:identities]):
        rows.append([v] + [model.translate(v, model.style_of(r), smoothing=smoothing) for r in refs])
    images, labels = [], []
    with Renderer(size) as renderer:
        framing = Framing.of(*[m for row in rows for m in row], *refs)
        images.append(np.full((size, size, 3), 255, np.uint8))
        labels.append("style reference ->")
        for i, r in zip(style_ids, refs):
            images.append(renderer.render(r, fs.faces, framing=framing))
            labels.append(f"caricature{i:04d}")
        for name, row in zip(names, rows):
            for j, m in enumerate(row):
                images.append(renderer.render(m, fs.faces, framing=framing))
                labels.append(name if j == 0 else f"{name} deep, style {style_ids[j - 1]}"
                              + (f", smoothing {smoothing:g}" if smoothing else ""))
    contact_sheet(images, labels, columns=1 + len(refs), cell=size).save(out_path)
    click.echo(out_path)
