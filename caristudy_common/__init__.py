"""The floor of caricature-study: plumbing every part shares.

It imports none of the four parts (generators, stimuli, study_app, analysis)
nor the command line above them; they all may import it.

Modules
-------
errors    -- ``BadInput`` (the command line turns it into exit code 2)
paths     -- the cache folder, writable output folders, the source checkout
tomlfile  -- reading TOML files and typed values from them, errors that name them
jsonable  -- plain JSON types for results holding numpy / pandas values
contract  -- method and statement ids, CSV files and columns of ../shared/DESIGN.md
"""
__version__ = "0.1.0"
