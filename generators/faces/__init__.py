"""Face data: the ``FaceSet`` type, the built-in face set from anny's CC0
MakeHuman data, seeded identity sampling and the stand-in caricature set.

Public API
----------
FaceSet, PopulationStats        -- meshes of one topology and their statistics
REGION_NAMES                    -- ("eyes", "nose", "mouth", "rest")
default_face_set()              -- built-in population (1,000) with caricature set (1,000)
builtin_population, builtin_caricatures
study_faces(n=12, seed=0)       -- the study's identities: names, vertices, parameters
load_face_model()               -- the linear anny mask model behind them
read_mesh, write_mesh           -- PLY/OBJ without vertex reordering
albedo.identity_texture, albedo.mask_uv -- per-identity albedo textures of the built-in mask
eyes.eyeballs                   -- eyeballs placed behind a mask's eye openings
"""
from generators.faces.face_model import REGION_NAMES, load_face_model
from generators.faces.builtin_sets import builtin_caricatures, builtin_population, default_face_set, study_faces
from generators.faces.faceset import FaceSet, PopulationStats
from generators.faces.meshio import read_mesh, write_mesh

__all__ = ["FaceSet", "PopulationStats", "REGION_NAMES", "default_face_set", "builtin_population",
           "builtin_caricatures", "study_faces", "load_face_model", "read_mesh", "write_mesh"]
