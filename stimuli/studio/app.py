"""The studio's application factory.

``create_app(config)`` builds a small Flask app around one :class:`Studio`
(the face source and caches) and the studio blueprint.  Config keys:

``FACES``, ``POPULATION``, ``CARICATURES``
    folders, as the build's ``[build]`` keys of the same names
``SEED``, ``IDENTITIES``
    the built-in identity sample (default 0 and 12)
``CONFIG``
    a study TOML: its ``[build]`` table gives the defaults above, the
    starting parameters and the render keys a saved preset keeps
``PRESETS_DIR``
    where "Save as preset" writes (default ``./studio_presets``)
``WARM_UP``
    build every method's model in a background thread at start (default False)
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

from flask import Flask

from caristudy_common.errors import BadInput
from stimuli.studio.identities import DEFAULT_COUNT
from stimuli.studio.state import Studio

DEFAULT_PRESETS_DIR = "studio_presets"
MAX_UPLOAD_BYTES = 64 * 1024 * 1024


@dataclass
class StudioState:
    """What the blueprint needs, kept in ``app.extensions["caristudy_studio"]``."""

    studio: Studio
    presets_dir: Path
    config_path: Path | None = None
    base_build: dict = field(default_factory=dict)
    initial_params: dict = field(default_factory=dict)
    study_yaw: float = 30.0
    field_of_view: float = 25.0
    frame_margin: float = 1.08
    warm_up: dict | None = None


def create_app(config: dict | None = None) -> Flask:
    """The studio app; see the module docstring for the config keys.

    Raises
    ------
    BadInput for a missing folder or a study file the build would refuse.
    """
    config = dict(config or {})
    app = Flask(__name__)
    app.config.update(MAX_CONTENT_LENGTH=MAX_UPLOAD_BYTES, JSON_SORT_KEYS=False)
    app.config.update(config)

    base, initial, path = {}, {}, None
    faces, population, caricatures = (config.get("FACES"), config.get("POPULATION"),
                                      config.get("CARICATURES"))
    seed, count = config.get("SEED"), config.get("IDENTITIES")
    if config.get("CONFIG"):
        from stimuli.config import load_config
        from stimuli.studio.presets import read_build_table

        path = Path(config["CONFIG"]).expanduser().resolve()
        base = read_build_table(path)
        built = load_config(path)
        faces = faces if faces is not None else built.faces
        population = population if population is not None else built.population
        caricatures = caricatures if caricatures is not None else built.caricatures
        seed = seed if seed is not None else built.seed
        count = count if count is not None else built.identities
        initial = {m: dict(v) for m, v in built.params.items()}
    studio = Studio(faces=faces, population=population, caricatures=caricatures,
                    seed=0 if seed is None else seed, count=DEFAULT_COUNT if count is None else count)

    from stimuli.render import FIELD_OF_VIEW_DEG, FRAME_MARGIN, STUDY_YAW_DEG

    yaw = float(base.get("yaw", STUDY_YAW_DEG)) if isinstance(base.get("yaw", 0), (int, float)) else STUDY_YAW_DEG
    state = StudioState(studio=studio, presets_dir=Path(config.get("PRESETS_DIR") or DEFAULT_PRESETS_DIR),
                        config_path=path, base_build=base, initial_params=initial, study_yaw=yaw,
                        field_of_view=FIELD_OF_VIEW_DEG, frame_margin=FRAME_MARGIN)
    app.extensions["caristudy_studio"] = state

    from stimuli.studio.views import bp
    app.register_blueprint(bp)

    if config.get("WARM_UP"):
        def warm():
            try:
                state.warm_up = studio.warm_up()
            except BadInput as exc:
                state.warm_up = {"error": str(exc)}
        threading.Thread(target=warm, name="studio-warm-up", daemon=True).start()
    return app
