"""What a build worker process does: generate one caricature, render one image.

Each worker (``multiprocessing`` with spawn) keeps one EGL renderer and the
face set the generators use for its whole life; :func:`init` receives what
every task shares.  The same functions run in the main process when a build
uses a single worker.
"""
from __future__ import annotations

import hashlib
import io
import os
import time
import traceback
from pathlib import Path

import numpy as np

from caristudy_common.errors import BadInput
from caristudy_common.jsonable import jsonable

_STATE: dict = {}
PNG_COMPRESS_LEVEL = 3  # zlib level: level 6 (PIL's default) doubles the encoding time for ~5 % smaller files


def init(faces, settings, face_set_spec, salt: str, images_dir: str):
    """Set what every task of a build shares (the worker pool's initializer)."""
    close()
    _STATE.update(faces=np.asarray(faces), settings=settings, face_set_spec=face_set_spec,
                  salt=salt, images_dir=Path(images_dir))


def close():
    renderer = _STATE.pop("renderer", None)
    if renderer is not None:
        renderer.close()
    _STATE.clear()


def _face_set():
    """The face set the generators get: None = their built-in default."""
    spec = _STATE["face_set_spec"]
    if spec is None:
        return None
    if "face_set" not in _STATE:
        from generators.faces import FaceSet

        _STATE["face_set"] = FaceSet.from_folder(spec["population"], caricatures=spec.get("caricatures"))
    return _STATE["face_set"]


def generate(method: str, vertices, params: dict) -> dict:
    """Caricature ``vertices`` with ``method``; never raises.

    Returns
    -------
    dict with ``vertices`` (or None), ``quality`` (dict), ``error`` (str or
    None) and ``error_kind`` (``"bad_input"`` for BadInput, else ``"error"``).
    """
    try:
        import generators

        start = _clock()
        face_set = _face_set()
        result = np.asarray(generators.caricaturize(method, np.asarray(vertices), face_set=face_set,
                                                    **params), dtype=np.float64)
        if result.shape != np.shape(vertices) or not np.isfinite(result).all():
            return {"vertices": None, "quality": {}, "error_kind": "error",
                    "error": f"{method} returned an array of shape {result.shape} "
                             f"{'with non-finite values' if result.shape == np.shape(vertices) else ''}".strip()}
        # methods that promise to keep the fixed vertices (Sela, geo without
        # proportions) are held to it by the flags
        keeps = getattr(generators, "keeps_fixed_vertices", None)
        extra = {}
        if keeps is not None:  # params are resolved already (stimuli.methods.resolve_params)
            extra["expect_fixed"] = bool(keeps(method, {k: v for k, v in params.items() if k != "preset"}))
        generated = _clock()
        quality = generators.quality_flags(np.asarray(vertices), result, face_set=face_set, **extra)
        seconds = _phases(("generate", start, generated), ("quality", generated, _clock()))
        return {"vertices": result, "quality": jsonable(quality), "error": None, "error_kind": None,
                "seconds": seconds}
    except BadInput as exc:
        return {"vertices": None, "quality": {}, "error": str(exc), "error_kind": "bad_input"}
    except Exception as exc:  # any generator failure is reported per cell, never fatal to the build
        last = traceback.extract_tb(exc.__traceback__)[-1]
        return {"vertices": None, "quality": {}, "error_kind": "error",
                "error": f"{type(exc).__name__}: {exc} (at {Path(last.filename).name}:{last.lineno})"}


def render(identity: str, method: str, vertices, framing, look=None) -> dict:
    """Render one stimulus and write it under its blinded name.

    ``look`` is the identity's albedo and iris (``vertex_colors``, or ``texture``
    with ``uv``, and ``iris``; see ``stimuli.build._look_key``): every image of an
    identity shares it, since caricatures keep the topology.

    Returns ``{"image_id", "file", "image_sha256"}``; the id is a keyed hash
    of the image, its identity and method, so that it reveals nothing without
    the set's secret salt and changes whenever the picture does.
    """
    from PIL import Image

    from stimuli.render import Renderer

    if "renderer" not in _STATE:
        _STATE["renderer"] = Renderer(settings=_STATE["settings"])
    start = _clock()
    if _STATE["settings"].style == "sketch":
        from stimuli.feature_lines import render_sketch

        # strokes are random: seed them by the cell so a rebuild draws the same picture
        seed = int.from_bytes(hashlib.sha256(f"{identity}/{method}".encode()).digest()[:4], "little")
        image = render_sketch(_STATE["renderer"], vertices, _STATE["faces"], seed=seed, framing=framing)
    else:
        look = look or {}
        image = _STATE["renderer"].render(vertices, _STATE["faces"], framing=framing,
                                          vertex_colors=look.get("vertex_colors"),
                                          texture=look.get("texture"), uv=look.get("uv"),
                                          iris=look.get("iris"))
    rendered = _clock()
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
    data = buf.getvalue()
    sha = hashlib.sha256(data).hexdigest()
    image_id = blinded_id(_STATE["salt"], identity, method, sha)
    folder = _STATE["images_dir"]
    path = folder / f"{image_id}.png"
    tmp = folder / f".{image_id}.{os.getpid()}.tmp"
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return {"image_id": image_id, "file": f"{folder.name}/{path.name}", "image_sha256": sha,
            "seconds": _phases(("render", start, rendered), ("encode", rendered, _clock()))}


def _clock():
    """(wall, CPU) seconds: the CPU time tells the cost apart from waiting on a busy machine."""
    return time.perf_counter(), time.process_time()


def _phases(*spans) -> dict:
    out = {}
    for name, (w0, c0), (w1, c1) in spans:
        out[name] = w1 - w0
        out[f"{name}_cpu"] = c1 - c0
    return out


def blinded_id(salt: str, identity: str, method: str, content_sha: str) -> str:
    """12 hex digits: lowercase hex can never spell a method name."""
    return hashlib.sha256(f"{salt}/{identity}/{method}/{content_sha}".encode()).hexdigest()[:12]


