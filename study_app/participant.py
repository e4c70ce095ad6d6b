"""Participant pages and the JSON API they (and the simulator) use.

Pages: ``/s/<slug>/`` (description and consent), ``/run`` (the study itself,
driven by static/study.js over the API), ``/done`` (debrief).  API under
``/s/<slug>/api/``: ``participants`` (consent), ``state``, ``demographics``,
``answers``, ``withdraw``, ``completion``.  The participant's token travels in
a cookie (browsers) or the ``X-Participant-Token`` header (scripts).
"""
from __future__ import annotations

import os

from flask import (Blueprint, abort, current_app, g, jsonify, make_response, redirect,
                   render_template, request, send_file, url_for)

from . import protocol
from .blinding import image_etag, padded_file, padding
from .constants import GENDERS, LIKERT_LABELS
from .protocol import ProtocolError
from .settings import is_admin_session

bp = Blueprint("participant", __name__, url_prefix="/s/<slug>")
api = Blueprint("api", __name__, url_prefix="/s/<slug>/api")
TOKEN_HEADER = "X-Participant-Token"
COOKIE_MAX_AGE = 60 * 24 * 3600


def _state():
    return current_app.extensions["caristudy"]


@bp.url_value_preprocessor
@api.url_value_preprocessor
def _pull_study(endpoint, values):
    slug = values.pop("slug", None)
    study = _state().study(slug)
    if study is None:
        if request.path.startswith(f"/s/{slug}/api/"):
            raise ProtocolError(404, f"no study with slug {slug!r}")
        abort(404, f"There is no study called {slug!r} here.")
    g.study = study


@bp.url_defaults
@api.url_defaults
def _add_slug(endpoint, values):
    if "slug" not in values and "study" in g:
        values["slug"] = g.study.slug


def _cookie_name():
    return f"caristudy_{g.study.slug}"


def _token():
    return request.headers.get(TOKEN_HEADER) or request.cookies.get(_cookie_name())


def _set_token(response, token):
    response.set_cookie(_cookie_name(), token, max_age=COOKIE_MAX_AGE, path=f"/s/{g.study.slug}",
                        httponly=True, samesite="Lax",
                        secure=current_app.config["SESSION_COOKIE_SECURE"])
    return response


def _image_url():
    """participant public id -> (image id -> URL) for this request's study:
    ``/s/<slug>/img/<participant>/<tag>``, the tag an HMAC of the participant
    and the image (:mod:`study_app.blinding`), so that no two participants
    see the same URL for an image.  (``g`` is read once: it is a context-local
    proxy, slow to read for each of a reply's images.)"""
    study, names = g.study, _state().image_names

    def for_participant(public_id, view=None):
        # view: the participant's condition's view of the study (None: the study)
        tags = names.url_names(view or study, public_id)
        prefix = f"/s/{study.slug}/img/{public_id}/"
        return lambda image_id: prefix + tags[image_id]
    return for_participant


def _body():
    try:
        data = request.get_json(silent=True, cache=False)
    except RecursionError:  # nesting deeper than the parser's stack (16 KiB of "[")
        raise ProtocolError(400, "the body is nested too deeply") from None
    if data is None:
        raise ProtocolError(400, "the body is not valid JSON (Content-Type: application/json)")
    return data


# -------------------------------------------------------------------- pages
def _pilot() -> bool:
    """``pilot=1`` from a logged-in admin: a walk through the study that is
    stored as a pilot (left out of exports and analyses, outside the cap).
    From anybody else the parameter is ignored."""
    if (request.args.get("pilot") or request.form.get("pilot")) != "1":
        return False
    return is_admin_session()


def _pilot_condition() -> str | None:
    """A pilot's chosen condition (``condition=<name>``); 404 for an unknown one."""
    name = request.args.get("condition") or request.form.get("condition")
    if not name or not _pilot():
        return None
    if name not in g.study.condition_names:
        abort(404, f"study {g.study.slug!r} has no condition {name!r}")
    return name


def _full_page():
    return render_template("full.html", study=g.study,
                           redirect_url=g.study.full_redirect_url or None), 409


@bp.get("/")
def landing():
    token = request.cookies.get(_cookie_name())
    pilot = _pilot()
    if token and not pilot:
        try:
            protocol.state(_state(), g.study, token)
            return redirect(url_for(".run"))
        except ProtocolError:
            pass  # stale cookie: start afresh
    params = {k: request.args[k] for k in protocol.link_params(g.study) if request.args.get(k)}
    if pilot:
        params["pilot"] = "1"
        if _pilot_condition():
            params["condition"] = _pilot_condition()
    elif protocol.is_full(_state(), g.study):
        return _full_page()
    return render_template("consent.html", study=g.study, params=params, pilot=pilot)


@bp.post("/consent")
def consent():
    params = {k: request.form[k] for k in protocol.link_params(g.study) if request.form.get(k)}
    if request.form.get("choice") != "agree":
        # nothing is stored for a participant who declines
        return render_template("declined.html", study=g.study)
    try:
        result = protocol.enrol(_state(), g.study, params,
                                request.headers.get("User-Agent", ""),
                                address=request.remote_addr, pilot=_pilot(),
                                condition=_pilot_condition())
    except ProtocolError as exc:
        if exc.extra.get("full"):
            return _full_page()
        return render_template("error.html", code=exc.status, message=exc.message), exc.status
    return _set_token(redirect(url_for(".run")), result["token"])


@bp.get("/run")
def run():
    if not request.cookies.get(_cookie_name()):
        return redirect(url_for(".landing"))
    return render_template("run.html", study=g.study, genders=GENDERS,
                           likert_labels=LIKERT_LABELS)


@bp.get("/done")
def done():
    token = request.cookies.get(_cookie_name())
    try:
        st = protocol.state(_state(), g.study, token)
    except ProtocolError:
        return redirect(url_for(".landing"))
    if st["phase"] == "withdrawn":
        return render_template("withdrawn.html", study=g.study)
    if st["phase"] == "timed_out":
        return render_template("timed_out.html", study=g.study,
                               redirect_url=g.study.full_redirect_url or None)
    if st["phase"] != "done":
        return redirect(url_for(".run"))
    info = protocol.completion(_state(), g.study, token)
    return render_template("debrief.html", study=g.study, info=info)


@bp.get("/img/<participant>/<tag>")
def image(participant, tag):
    # the names of this participant's images (hidden, flagged ones have none);
    # a made-up participant id has names too, but nobody can compute them
    state = _state()
    image_id = view = None
    if participant.startswith(g.study.slug + "-") and len(participant) <= 64:
        for view in g.study.views:  # with conditions, the participant's condition's names
            image_id = state.image_names.lookup(view, participant).get(tag)
            if image_id is not None:
                break
    if image_id is None:
        abort(404, "no such image")
    img = view.stimuli.images[image_id]
    digest = state.image_digest(image_id, img.path)
    etag = image_etag(state.blinding_key, tag, digest)
    length = state.pad_lengths[g.study.slug].get(img.mimetype)
    if length is None:  # a type that cannot be padded (WebP): as it is
        return send_image(img, etag, private=True)
    # every image of the study at one length: its size says nothing of its
    # method; streamed from the file like send_file does
    offset, chunk = padding(img.mimetype, os.path.getsize(img.path), length)
    response = current_app.response_class(padded_file(img.path, offset, chunk),
                                          mimetype=img.mimetype, direct_passthrough=True)
    response.content_length = length
    response.cache_control.max_age = 3600
    response.cache_control.private = True
    response.set_etag(etag)
    return response.make_conditional(request, accept_ranges=True, complete_length=length)


def send_image(img, etag=None, private=False):
    """The image's bytes under a blinded name (also the admin's preview)."""
    # only the blinded name and the bytes are visible: no file name, and no
    # Last-Modified or mtime-based ETag, which could differ by method (the
    # methods' images are written at different times)
    if etag is None:
        etag = _state().image_digest(img.image_id, img.path)
    response = send_file(img.path, mimetype=img.mimetype, max_age=3600, conditional=False,
                         etag=False)
    if private:  # one participant's URL: no shared cache keeps it
        response.cache_control.private = True
        response.cache_control.public = False
    response.headers.pop("Last-Modified", None)
    response.headers.pop("Content-Disposition", None)
    response.set_etag(etag)
    return response.make_conditional(request, accept_ranges=True,
                                     complete_length=response.content_length)


# ---------------------------------------------------------------------- API
@api.post("/participants")
def api_enrol():
    data = _body()
    if not isinstance(data, dict) or data.get("consent") is not True:
        raise ProtocolError(400, "send {\"consent\": true} once the participant has agreed; "
                                 "nothing is stored otherwise")
    params = data.get("params") or {}
    if not isinstance(params, dict):
        raise ProtocolError(400, "'params' must be an object of recruiter query parameters")
    result = protocol.enrol(_state(), g.study, params, request.headers.get("User-Agent", ""),
                            _image_url(), address=request.remote_addr, pilot=_pilot(),
                            condition=_pilot_condition())
    return _set_token(make_response(jsonify(result), 201), result["token"])


@api.get("/state")
def api_state():
    return jsonify(protocol.state(_state(), g.study, _token(), _image_url()))


@api.post("/demographics")
def api_demographics():
    result = protocol.demographics(_state(), g.study, _token(), _body())
    result["next"] = protocol.state(_state(), g.study, _token(), _image_url())
    return jsonify(result), 201 if result["status"] == "stored" else 200


@api.post("/answers")
def api_answer():
    token = _token()
    result = protocol.submit(_state(), g.study, token, _body(), _image_url())
    return jsonify(result), 201 if result["status"] == "stored" else 200


@api.post("/withdraw")
def api_withdraw():
    return jsonify(protocol.withdraw(_state(), g.study, _token()))


@api.get("/completion")
def api_completion():
    return jsonify(protocol.completion(_state(), g.study, _token()))
