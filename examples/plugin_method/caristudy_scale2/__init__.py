"""Example caricature method ``scale2`` for caricature-study (see method.py)."""
