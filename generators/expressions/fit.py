"""Fit the Facial Deformation Tables from anny's expression targets.

Training pairs are neutral -> expression meshes of the built-in mask: the
template and ``TRAIN_IDENTITIES`` sampled identities, each with the
expression's blend targets added (MakeHuman adds the same offsets to any
identity) and rigidly aligned the way the face set aligns its members.  The
residual is reported on the training faces and on held-out identities, as
the relative RMS error ``|fit - target| / |target - neutral|`` over all mask
vertices, and in millimetres.
"""
from __future__ import annotations

import numpy as np

from generators.expressions import recipes, targets
from generators.expressions.fdt import (
    HELDOUT_IDENTITIES, HELDOUT_SEED, MONOMIALS, N_MONOMIALS, RIDGE, TABLES_VERSION, TRAIN_IDENTITIES,
    TRAIN_SEED, DeformationTables, RegionModel, builtin_reference, displacement_field)
from generators.expressions.frame import face_frame
from generators.expressions.regions import BLEND_SIGMA, REGION_NAMES

M_TO_MM = 1000.0


def _kabsch(points: np.ndarray, reference: np.ndarray):
    """Rotation and translation that rigidly align points onto reference."""
    from generators.alignment import fit_rigid

    tr = fit_rigid(points, reference)
    return tr.rotation, tr.target_centre - tr.source_centre @ tr.rotation.T


def training_pairs(expression: str, n_identities: int, seed: int, include_template: bool = True):
    """Neutral and expressive fine meshes (metres), stacked (m, n, 3) each."""
    from generators.faces import load_face_model
    from generators.faces.sampling import coarse_vertices, sample_identities

    model = load_face_model()
    offsets = targets.expression_offsets(expression)
    coarse = [model.template] if include_template else []
    if n_identities:
        coarse += [coarse_vertices(i, model) for i in sample_identities(model, n_identities, seed)]
    neutral, expressive = [], []
    for c in coarse:
        rot, shift = _kabsch(c, model.template)
        neutral.append(c @ rot.T + shift)
        expressive.append((c + offsets) @ rot.T + shift)
    return model.fine(np.stack(neutral)), model.fine(np.stack(expressive))


def fit_expression(neutral: np.ndarray, expressive: np.ndarray, regions: RegionModel,
                   ridge: float = RIDGE) -> np.ndarray:
    """Least-squares displacement tables (16, 3, 10) from (m, n, 3) mesh pairs."""
    p = len(REGION_NAMES) * N_MONOMIALS
    ata = np.zeros((p, p))
    aty = np.zeros((p, 3))
    for x0, x1 in zip(neutral, expressive):
        frame = face_frame(x0, regions.openings)
        u0 = frame.to_frame(x0)
        du = frame.to_frame(x1) - u0
        a = regions.design(u0)
        ata += a.T @ a
        aty += a.T @ du
    lam = ridge * np.trace(ata) / p
    coef = np.linalg.solve(ata + lam * np.eye(p), aty)                    # (R * 10, 3)
    return coef.reshape(len(REGION_NAMES), N_MONOMIALS, 3).transpose(0, 2, 1)


def residuals(tables: DeformationTables, expression: str, neutral: np.ndarray,
              expressive: np.ndarray, regions: RegionModel) -> dict:
    """How closely the table reproduces the target meshes."""
    err2 = disp2 = 0.0
    max_err = max_disp = 0.0
    per_region_err = np.zeros(len(REGION_NAMES))
    per_region_disp = np.zeros(len(REGION_NAMES))
    for x0, x1 in zip(neutral, expressive):
        fit = x0 + displacement_field(x0, expression, regions, tables)
        e = np.sum((fit - x1) ** 2, axis=1)
        d = np.sum((x1 - x0) ** 2, axis=1)
        err2 += e.sum()
        disp2 += d.sum()
        max_err = max(max_err, float(np.sqrt(e.max())))
        max_disp = max(max_disp, float(np.sqrt(d.max())))
        per_region_err += np.bincount(regions.labels, e, minlength=len(REGION_NAMES))
        per_region_disp += np.bincount(regions.labels, d, minlength=len(REGION_NAMES))
    n = len(neutral) * neutral.shape[1]
    rel = np.sqrt(per_region_err / np.maximum(per_region_disp, 1e-300))
    return {
        "relative_rms": float(np.sqrt(err2 / disp2)),
        "rms_error_mm": float(M_TO_MM * np.sqrt(err2 / n)),
        "max_error_mm": float(M_TO_MM * max_err),
        "rms_displacement_mm": float(M_TO_MM * np.sqrt(disp2 / n)),
        "max_displacement_mm": float(M_TO_MM * max_disp),
        "relative_rms_by_region": {r: round(float(v), 4) for r, v in zip(REGION_NAMES, rel)},
    }


def fit_tables(n_identities: int = TRAIN_IDENTITIES, seed: int = TRAIN_SEED,
               heldout: int = HELDOUT_IDENTITIES, heldout_seed: int = HELDOUT_SEED,
               ridge: float = RIDGE, progress: bool = True):
    """Fit every expression's tables; returns (DeformationTables, RegionModel)."""
    from tqdm import tqdm

    from generators.faces.anny_data import ANNY_VERSION

    reference, faces = builtin_reference()
    regions = RegionModel.build(reference, faces)
    displacement, entries = {}, {}
    for expression in tqdm(recipes.EXPRESSIONS, desc="fitting FDTs", unit="expression",
                           disable=not progress):
        neutral, expressive = training_pairs(expression, n_identities, seed)
        displacement[expression] = fit_expression(neutral, expressive, regions, ridge)
        entries[expression] = {
            "action_units": {au: {"name": recipes.ACTION_UNITS[au][0], "intensity": i}
                             for au, i in recipes.EXPRESSION_RECIPES[expression].items()},
            "targets": recipes.target_weights(expression),
        }
    meta = {
        "version": TABLES_VERSION,
        "source": f"anny {ANNY_VERSION} faceunits01/targets/faceunits (ARKit-style blend shapes, CC0)",
        "monomials": list(MONOMIALS),
        "regions": list(REGION_NAMES),
        "region_centres": {r: [round(float(c), 8) for c in regions.centres[i]]
                           for i, r in enumerate(REGION_NAMES)},
        "frame": "origin = centroid of the eye and mouth opening centres; x right eye -> left eye, "
                 "y mouth -> eyes, z out of the face; unit = RMS landmark distance from the origin",
        "mapping": "u' = sum_r w_r(u) (c_r + A_r m(u - c_r)), A_r(t) = (1 - t) I + t A_r(E)",
        "blend_sigma": BLEND_SIGMA,
        "ridge": ridge,
        "training": {"template": True, "identities": n_identities, "seed": seed},
        "expressions": entries,
    }
    tables = DeformationTables(displacement, meta)
    for expression in recipes.EXPRESSIONS:
        train = training_pairs(expression, n_identities, seed)
        test = training_pairs(expression, heldout, heldout_seed, include_template=False)
        entries[expression]["residual"] = {
            "template": residuals(tables, expression, train[0][:1], train[1][:1], regions),
            "training": residuals(tables, expression, *train, regions),
            "heldout": residuals(tables, expression, *test, regions),
        }
    meta["heldout"] = {"identities": heldout, "seed": heldout_seed}
    return DeformationTables(displacement, meta), regions


def fit_and_save(**kwargs) -> DeformationTables:
    """Refit the tables and overwrite ``data/fdt.json`` and ``data/regions.npz``."""
    from generators.expressions import fdt
    from generators.faces.faceset import topology_key

    tables, regions = fit_tables(**kwargs)
    reference, faces = builtin_reference()
    fdt.save(tables, regions, topology_key(faces, len(reference)))
    fdt.load_tables.cache_clear()
    fdt.builtin_regions.cache_clear()
    return tables
