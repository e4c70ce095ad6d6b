"""caricature-study: the command line and the wiring between the parts.

This package sits above generators, stimuli, study_app and analysis: it may
import all of them, and none of them imports it.  Shared plumbing lives below
them in ``caristudy_common``.
"""
from caristudy_common import __version__

__all__ = ["__version__"]
