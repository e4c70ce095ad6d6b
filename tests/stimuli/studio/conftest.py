"""Shared fixtures: one warm studio server on a free port, and Debian's chromium.

The server runs the real app (``create_app``) in a thread; its rule-based
methods are built once (``Studio.warm_up``) so that the tests measure what a
user sees after start-up, not the first-call model building.
"""
from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np
import pytest

WARM_METHODS = ("edfm", "sela", "geo1", "geo2")
SHOTS = os.environ.get("CARISTUDY_SCREENSHOTS")


class LiveStudio:
    def __init__(self, app, url, presets_dir):
        self.app, self.url, self.presets_dir = app, url, presets_dir

    @property
    def studio(self):
        return self.app.extensions["caristudy_studio"].studio


def serve(app):
    from werkzeug.serving import WSGIRequestHandler, make_server

    class Quiet(WSGIRequestHandler):
        def log_request(self, *args, **kwargs):
            pass

    httpd = make_server("127.0.0.1", 0, app, threaded=True, request_handler=Quiet)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    return httpd, thread, f"http://127.0.0.1:{httpd.server_port}"


@pytest.fixture(scope="session")
def live(tmp_path_factory):
    from stimuli.studio import create_app

    presets_dir = tmp_path_factory.mktemp("presets")
    app = create_app({"PRESETS_DIR": str(presets_dir)})
    app.extensions["caristudy_studio"].studio.warm_up(WARM_METHODS)
    httpd, thread, url = serve(app)
    yield LiveStudio(app, url, presets_dir)
    httpd.shutdown()
    thread.join(5)


@pytest.fixture(scope="session")
def study_faces():
    """(names, vertices) of the studio's default identities (seed 0, 12 identities)."""
    from generators.faces import study_faces

    names, vertices, _ = study_faces(n=12, seed=0)
    return names, np.asarray(vertices)


@pytest.fixture
def page(chromium, live):
    context = chromium.new_context(viewport={"width": 1400, "height": 860})
    pg = context.new_page()
    pg.set_default_timeout(30000)
    problems = []
    pg.on("pageerror", lambda exc: problems.append(str(exc)))
    pg.goto(live.url + "/")
    pg.wait_for_function("document.querySelector('#status').textContent === 'ready'")
    pg.problems = problems
    yield pg
    context.close()
    assert not problems, f"uncaught errors in the page: {problems}"


def shot(page, name):
    """Screenshot to $CARISTUDY_SCREENSHOTS/studio_<name>.png when set (docs/ uses them)."""
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(SHOTS) / f"studio_{name}.png"))
