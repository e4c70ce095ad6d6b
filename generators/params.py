"""The methods' parameter declarations (kept here for plugins that import
``generators.params``; the class lives in the floor package)."""
from caristudy_common.params import Param, resolve

__all__ = ["Param", "resolve"]
