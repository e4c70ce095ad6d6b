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
_PR_SET_PDEATHSIG = 1  # prctl option (linux/prctl.h)
PNG_COMPRESS_LEVEL = 3  # zlib level: level 6 (PIL's default) doubles the encoding time for ~5 % smaller files


def init(faces, settings, face_set_spec, salt: str, images_dir: str, method_rows=None):
    """Set what every task of a build shares (the worker pool's initializer).

    ``method_rows`` : {id: generators.Method} of the study file's own methods
    (plugins and variants); built-ins and entry points need none.
    """
    close()
    _end_with_parent()
    _STATE.update(faces=np.asarray(faces), settings=settings, face_set_spec=face_set_spec,
                  salt=salt, images_dir=Path(images_dir), method_rows=dict(method_rows or {}))


def _end_with_parent() -> None:
    """In a worker process on Linux: get SIGTERM when the build's process dies, even
    by SIGKILL (which runs no clean-up), so that no worker outlives its build."""
    import multiprocessing
    import sys

    parent = multiprocessing.parent_process()
    if parent is None or not sys.platform.startswith("linux"):
        return  # the build's own process (one worker), or no prctl
    import ctypes
    import signal

    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    if os.getppid() != parent.pid:  # the build died before prctl took effect
        os._exit(1)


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
        row = generators.lookup(method, _STATE.get("method_rows"))
        result = np.asarray(generators.caricaturize(row, np.asarray(vertices), face_set=face_set,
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
            extra["expect_fixed"] = bool(keeps(row, {k: v for k, v in params.items() if k != "preset"}))
        generated = _clock()
        quality = generators.quality_flags(np.asarray(vertices), result, face_set=face_set, **extra)
        seconds = _phases(("generate", start, generated), ("quality", generated, _clock()))
        return {"vertices": result, "quality": jsonable(quality), "error": None, "error_kind": None,
                "seconds": seconds}
    except Exception as exc:  # any generator failure is reported per cell, never fatal to the build
        return _cell_error(exc)


def external_mesh(method: str, original, vertices) -> dict:
    """The quality flags of an external mesh (``[method.<id>] meshes``) against
    its identity's original, in the shape :func:`generate` returns; never raises."""
    try:
        import generators

        start = _clock()
        quality = generators.quality_flags(np.asarray(original), np.asarray(vertices), face_set=_face_set())
        return {"vertices": np.asarray(vertices, np.float64), "quality": jsonable(quality), "error": None,
                "error_kind": None, "seconds": _phases(("quality", start, _clock()))}
    except Exception as exc:  # reported per cell like a generator's failure
        return _cell_error(exc)


def _cell_error(exc: Exception) -> dict:
    """The result of a cell whose task raised, in the shape :func:`generate` returns:
    a BadInput's message as is (``error_kind`` ``"bad_input"``), anything else with its
    type and the file and line it came from (``"error"``)."""
    if isinstance(exc, BadInput):
        return {"vertices": None, "quality": {}, "error": str(exc), "error_kind": "bad_input"}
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
    out = save_image(image, identity, method, _STATE["salt"], _STATE["images_dir"])
    out["seconds"] = _phases(("render", start, rendered), ("encode", rendered, _clock()))
    return out


def save_image(image, identity: str, method: str, salt: str, folder: Path) -> dict:
    """Write ``image`` (h, w, 3) uint8 as PNG under its blinded name in ``folder``.

    Returns ``{"image_id", "file", "image_sha256"}`` (``file`` relative to the set).
    """
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
    data = buf.getvalue()
    sha = hashlib.sha256(data).hexdigest()
    image_id = blinded_id(salt, identity, method, sha)
    folder = Path(folder)
    path = folder / f"{image_id}.png"
    tmp = folder / f".{image_id}.{os.getpid()}.tmp"
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return {"image_id": image_id, "file": f"{folder.name}/{path.name}", "image_sha256": sha}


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


