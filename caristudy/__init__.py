"""caricature-study: the product's front door.

Public API
----------
BadInput   -- exception for invalid user input (the CLI turns it into exit code 2)
cache_dir  -- where derived data is cached (``CARISTUDY_CACHE`` overrides)
writable_folder -- create an output folder or raise BadInput naming it
"""
from caristudy.errors import BadInput
from caristudy.paths import cache_dir, repo_root, writable_folder

__version__ = "0.1.0"
__all__ = ["BadInput", "cache_dir", "repo_root", "writable_folder", "__version__"]
