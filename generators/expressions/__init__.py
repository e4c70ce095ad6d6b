"""Expressive caricatures: Facial Deformation Tables (Obaid, Mukundan and
Billinghurst 2010) in 3D, on the face set's facial mask.

Public API
----------
EXPRESSIONS                      -- ('happy', 'sad', 'surprise', 'fear', 'anger', 'disgust')
express(vertices, expression, t, *, face_set=None) -> vertices
                                 -- t = 0 neutral (input returned unchanged), 1 the expression, > 1 exaggerated
expression_frames(vertices, expression, t_max=1.5, n_frames=16) -> (strengths, vertex arrays)
                                 -- the meshes of an animation (rendered by stimuli.animation)
load_tables()                    -- the stored tables (data/fdt.json)
DeformationTables, RegionModel   -- tables and the 16 muscle regions of a topology
REGION_NAMES                     -- the 16 regions
fit_tables(), fit_and_save()     -- refit the tables from anny's face-unit targets
ACTION_UNITS, EXPRESSION_RECIPES -- which FACS action units and blend targets make each expression
"""
from generators.expressions.fdt import (
    MAX_STRENGTH, DeformationTables, RegionModel, canonical_expression, check_strength, express,
    load_tables, regions_for)
from generators.expressions.sweep import expression_frames
from generators.expressions.fit import fit_and_save, fit_tables
from generators.expressions.recipes import ACTION_UNITS, EXPRESSION_RECIPES, EXPRESSIONS, NEUTRAL
from generators.expressions.regions import REGION_NAMES

__all__ = ["EXPRESSIONS", "NEUTRAL", "MAX_STRENGTH", "express", "load_tables", "DeformationTables",
           "RegionModel", "REGION_NAMES", "fit_tables", "fit_and_save", "ACTION_UNITS",
           "EXPRESSION_RECIPES", "canonical_expression", "check_strength", "regions_for",
           "expression_frames"]
