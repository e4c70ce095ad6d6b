"""Caricature generators: EDFM, Sela et al. 2015, the paper's rule-based
method (geo, presets geo1 / geo2) and the deep method, behind one registry.

Public API
----------
caricaturize(method, vertices, *, face_set=None, **params) -> vertices
METHODS                 -- built-in ids: edfm, sela, geo1, geo2, deep, and geo (10 knobs, no preset)
STUDY_METHODS           -- the five methods of the paper's study
Method, lookup(method), available_methods(table), study_methods(specs)
                        -- the method table: built-ins, entry points (group caristudy.methods),
                           a study file's [method.<id>] rows (callable or base)
method_params(method)   -- tuple of Param (name, default, range, help)
method_presets(method), preset_values(method, preset), resolve_params(method, params, preset)
quality_flags(original, result, face_set=None) -> dict (JSON-serialisable)
operators               -- gradient, divergence, cotangent Laplacian, constrained solves
"""
from generators.quality import quality_flags
from generators.registry import (METHODS, STUDY_METHODS, Method, available_methods, caricaturize,
                                 describe, keeps_fixed_vertices, lookup, method_params, method_presets,
                                 preset_values, resolve_params, study_methods)

__all__ = ["caricaturize", "METHODS", "STUDY_METHODS", "method_params", "method_presets",
           "preset_values", "resolve_params", "keeps_fixed_vertices", "quality_flags", "Method",
           "lookup", "available_methods", "study_methods", "describe"]
