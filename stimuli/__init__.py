"""Stimuli: offscreen rendering (pyrender + Mesa EGL) and blinded stimulus sets.

Public API
----------
Renderer, RenderSettings, Framing   -- render a mesh in the study's view (stimuli.render)
Cartoon                             -- cartoonization strengths (stimuli.cartoon)
contact_sheet                       -- tile images into one labelled PIL image
BuildConfig, load_config            -- the [build] table of a study TOML (stimuli.config)
build_set, BuildReport              -- build / update a set: images, meshes, manifest.csv
check_set, read_manifest            -- verify a set folder (stimuli.manifest)
turntable_frames, save_turntable    -- yaw-sweep previews (stimuli.preview)

Modules not re-exported here: stimuli.strokes (2D moment-based strokes),
stimuli.feature_lines (3D feature lines and mesh sketches), stimuli.animation
(expression animations and sheets), stimuli.landmark_views (renders for the
photo pipeline's landmark correspondence), stimuli.studio (the tuning studio).

Importing this package does not start OpenGL; a ``Renderer`` does.
"""
from stimuli.build import BuildReport, build_set
from stimuli.cartoon import Cartoon
from stimuli.config import BuildConfig, load_config
from stimuli.manifest import check_set, read_manifest
from stimuli.preview import save_turntable, turntable_frames
from stimuli.render import Framing, Renderer, RenderSettings, contact_sheet

__all__ = ["Renderer", "RenderSettings", "Framing", "Cartoon", "contact_sheet", "BuildConfig",
           "load_config", "build_set", "BuildReport", "check_set", "read_manifest",
           "turntable_frames", "save_turntable"]
