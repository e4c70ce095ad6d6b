"""The caricature studio: tune every method on any identity in the browser,
then save the parameters as a preset that ``caristudy stimuli build`` builds.

Public API
----------
create_app(config=None)   Flask application factory (``caristudy studio`` serves it)
Studio, IdentityRef       face source, caricatures, quality flags with offending triangles
build_table, write_preset, read_preset, list_presets   presets as study TOML ``[build]`` tables
encode, decode            the binary mesh message (JSON header + typed arrays)
"""
from stimuli.studio.app import create_app
from stimuli.studio.presets import build_table, list_presets, read_preset, write_preset
from stimuli.studio.identities import IdentityRef
from stimuli.studio.state import Studio
from stimuli.studio.wire import decode, encode

__all__ = ["create_app", "Studio", "IdentityRef", "build_table", "write_preset", "read_preset",
           "list_presets", "encode", "decode"]
