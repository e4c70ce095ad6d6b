"""The studio's pages and JSON / binary API (one blueprint).

Every API error is JSON ``{"error": message}``: 400 for bad input (a value
out of range names the range), 500 for a generator failure; the page shows
the message and keeps its viewer.
"""
from __future__ import annotations

import traceback
from pathlib import Path

import numpy as np
from flask import Blueprint, Response, current_app, jsonify, render_template, request

from caristudy_common.errors import BadInput
from stimuli.studio import presets, wire
from stimuli.studio.limits import quality_limits
from stimuli.studio.state import ORIGINAL, digest

bp = Blueprint("studio", __name__, template_folder="templates", static_folder="static",
               static_url_path="/static/studio")


def _state():
    return current_app.extensions["caristudy_studio"]


def _json_body() -> dict:
    data = request.get_json(silent=True)
    if not isinstance(data, dict):
        raise BadInput("the request body must be a JSON object")
    return data


@bp.errorhandler(BadInput)
def _bad_input(exc):
    return jsonify({"error": str(exc)}), 400


@bp.errorhandler(Exception)
def _failure(exc):
    from werkzeug.exceptions import HTTPException

    if isinstance(exc, HTTPException):
        return jsonify({"error": exc.description}), exc.code
    last = traceback.extract_tb(exc.__traceback__)[-1]
    current_app.logger.exception("studio request failed")
    return jsonify({"error": f"{type(exc).__name__}: {exc} (at {Path(last.filename).name}:{last.lineno})"}), 500


@bp.get("/")
def index():
    return render_template("studio.html")


@bp.get("/api/state")
def state():
    """Where the studio starts: face source, seed, identities, tuned parameters, presets."""
    st = _state()
    studio = st.studio
    return jsonify({"source": studio.source, "faces": str(studio.faces_dir) if studio.faces_dir else None,
                    "seed": studio.seed, "count": studio.count, "params": st.initial_params,
                    "config": str(st.config_path) if st.config_path else None,
                    "presets_dir": str(st.presets_dir), "presets": presets.list_presets(st.presets_dir),
                    "study_yaw": st.study_yaw, "field_of_view": st.field_of_view,
                    "frame_margin": st.frame_margin, "warm_up": st.warm_up,
                    "quality_limits": quality_limits()})


@bp.get("/api/methods")
def methods():
    return jsonify(_state().studio.methods())


@bp.get("/api/identities")
def identities():
    studio = _state().studio
    seed = request.args.get("seed")
    count = request.args.get("count")
    ref = studio.parse_identity({"kind": "builtin", "seed": seed if seed is not None else studio.seed,
                                 "count": count if count is not None else studio.count}) \
        if studio.source == "builtin" else None
    return jsonify(studio.identities(ref.seed if ref else None, ref.count if ref else None))


@bp.get("/api/topology/<key>")
def topology(key):
    topo = _state().studio.topology(key)
    arrays = {"faces": (topo["faces"].ravel(), "uint32"), "border": (topo["border"], "uint32")}
    if topo["regions"] is not None:
        arrays["regions"] = (topo["regions"].ravel(), "float32")
    return Response(wire.encode({"topology": key, "n_faces": int(len(topo["faces"]))}, arrays),
                    mimetype=wire.MEDIA_TYPE, headers={"Cache-Control": "max-age=3600"})


@bp.post("/api/mesh")
def mesh():
    """One mesh as typed arrays: ``positions`` (Float32, n x 3), the fast flags'
    ``flipped`` triangles and ``moved_fixed`` vertices (Uint32)."""
    studio = _state().studio
    data = _json_body()
    ref = studio.parse_identity(data.get("identity"))
    method = data.get("method", ORIGINAL)
    expression = studio.parse_expression(data.get("expression")) if method != ORIGINAL else None
    result = studio.caricature(ref, method, data.get("params"), expression)
    _, faces = studio.original(ref)
    header = {"identity": ref.as_dict(), "method": method, "given": result.given,
              "expression": list(expression) if expression else None,
              "values": _plain(result.values), "auto_seed": result.auto_seed,
              "seconds": result.seconds, "digest": digest(result.vertices),
              "topology": studio.topology_key(faces), "n_vertices": int(len(result.vertices))}
    arrays = {"positions": (result.vertices.ravel(), "float32")}
    colors = studio.colors(ref)
    if colors is not None:   # a face fitted to a photo: its texture follows the vertices
        header["textured"] = True
        arrays["colors"] = (colors.ravel(), "float32")
    if method != ORIGINAL:
        fast = studio.fast_flags(ref, method, result)
        header["fast_flags"] = {"flipped_triangles": int(len(fast["flipped"])),
                                "flipped_area_fraction": fast["flipped_area_fraction"],
                                "fixed_vertex_movement": fast["fixed_vertex_movement"],
                                "moved_fixed_vertices": int(len(fast["moved_fixed"])),
                                "expect_fixed": fast["expect_fixed"], "n_triangles": fast["n_triangles"]}
        arrays["flipped"] = (fast["flipped"], "uint32")
        arrays["moved_fixed"] = (fast["moved_fixed"], "uint32")
    return Response(wire.encode(header, arrays), mimetype=wire.MEDIA_TYPE,
                    headers={"Cache-Control": "no-store"})


@bp.post("/api/flags")
def flags():
    """The full quality flags of one result, with the offending triangles."""
    studio = _state().studio
    data = _json_body()
    ref = studio.parse_identity(data.get("identity"))
    method = data.get("method")
    if method in (None, ORIGINAL):
        raise BadInput("flags need a method (the original has none)")
    return jsonify(studio.flags(ref, method, data.get("params"), studio.parse_expression(data.get("expression"))))


@bp.get("/api/expressions")
def expressions():
    """The expressions the preview offers (empty with the reason when the module is missing)."""
    try:
        from generators.expressions import EXPRESSIONS, MAX_STRENGTH, NEUTRAL
    except ImportError as exc:
        return jsonify({"expressions": [], "max_strength": 0, "error": str(exc)})
    return jsonify({"expressions": [NEUTRAL, *EXPRESSIONS], "max_strength": MAX_STRENGTH, "error": None})


@bp.post("/api/upload")
def upload():
    studio = _state().studio
    file = request.files.get("mesh")
    if file is None:
        raise BadInput("send the mesh as the form field 'mesh' (a .ply or .obj file)")
    ref = studio.add_upload(file.filename, file.read())
    return jsonify({"identity": ref.as_dict(), "identities": studio.identities()})


@bp.post("/api/upload-photo")
def upload_photo():
    """A portrait -> a textured face of the built-in face set (``generators.photo``).

    Form field ``photo`` (any image PIL reads); optional ``texture_style``.
    400 with the cause for no face, several faces, a face too small, an unreadable file.
    """
    studio = _state().studio
    file = request.files.get("photo")
    if file is None:
        raise BadInput("send the portrait as the form field 'photo' (an image file)")
    style = request.form.get("texture_style", "natural")
    ref, summary = studio.add_photo(file.filename, file.read(), texture_style=style)
    return jsonify({"identity": ref.as_dict(), "identities": studio.identities(), "fit": summary})


@bp.get("/api/presets")
def preset_list():
    st = _state()
    return jsonify({"dir": str(st.presets_dir), "presets": presets.list_presets(st.presets_dir)})


@bp.get("/api/presets/<name>")
def preset_read(name):
    return jsonify(presets.read_preset(_state().presets_dir, name))


@bp.post("/api/presets")
def preset_save():
    """Write ``<presets>/<name>.toml`` from the page's tuned parameters.

    Body: ``{"name", "methods": [...], "params": {method: {...}}, "seed",
    "identities", "overwrite"}``; the automatic seed of stochastic methods is
    not written (the build gives each identity its own, as the studio does).
    """
    st = _state()
    studio = st.studio
    data = _json_body()
    name = presets.check_name(data.get("name"))
    methods = data.get("methods")
    if not isinstance(methods, list) or not all(isinstance(m, str) for m in methods):
        raise BadInput("methods must be a list of method ids")
    raw = data.get("params") or {}
    if not isinstance(raw, dict):
        raise BadInput("params must be an object {method: {name: value}}")
    ref = studio.parse_identity({"kind": studio.source, "seed": data.get("seed", studio.seed),
                                 "count": data.get("identities", studio.count)})
    params = {}
    for m in methods:
        if m == ORIGINAL:
            continue
        given, _, auto = studio.given_params(ref, m, raw.get(m) or {})
        if auto:
            given.pop("seed")
        params[m] = _plain(given)
    table = presets.build_table(
        methods=methods, params=params, seed=ref.seed,
        identities=ref.count if studio.source == "builtin" else None,
        faces=studio.faces_dir, population=studio.population_dir, caricatures=studio.caricatures_dir,
        base=st.base_build)
    path = presets.write_preset(st.presets_dir, name, table, overwrite=bool(data.get("overwrite")))
    return jsonify({"path": str(path), "name": name, "toml": path.read_text(encoding="utf-8"),
                    "presets": presets.list_presets(st.presets_dir),
                    "command": f"caristudy stimuli build --config {path} --out DIR"})


def _plain(values: dict) -> dict:
    out = {}
    for k, v in values.items():
        if isinstance(v, (np.integer,)):
            v = int(v)
        elif isinstance(v, (np.floating,)):
            v = float(v)
        elif v is not None and not isinstance(v, (bool, int, float, str)):
            v = str(v)
        out[k] = v
    return out
