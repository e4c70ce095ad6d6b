"""Small real stimulus sets for the tests: cartoon faces drawn with Pillow."""
from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

from PIL import Image, ImageDraw

METHODS = ("original", "edfm", "sela", "geo1", "geo2", "deep")
# per method: (nose scale, eye scale, mouth scale, face width scale)
EXAGGERATION = {"original": (1, 1, 1, 1), "edfm": (1.3, 1.2, 1.2, 1.05),
                "sela": (1.8, 1, 1.4, 1), "geo1": (1.2, 1.6, 1.3, 0.95),
                "geo2": (1.1, 1, 1.9, 1.1), "deep": (1.5, 1.3, 1.1, 0.9)}


def exaggeration(method: str) -> tuple:
    """The paper methods' look, or one drawn from the id for any other method."""
    if method in EXAGGERATION:
        return EXAGGERATION[method]
    h = hashlib.sha1(method.encode()).digest()
    return (1 + h[0] / 255, 1 + h[1] / 400, 1 + h[2] / 300, 0.9 + h[3] / 1275)


#: paper labels of the built-ins (what methods.json says for them)
PAPER_LABELS = {"edfm": "EDFM", "sela": "Sela", "geo1": "Geo.1", "geo2": "Geo.2", "deep": "Deep"}


def face(identity: int, method: str, size: int = 160) -> Image.Image:
    nose, eye, mouth, width = exaggeration(method)
    img = Image.new("RGB", (size, size), (236, 238, 242))
    d = ImageDraw.Draw(img)
    skin = (200 + identity * 4 % 50, 160 + identity * 7 % 60, 130 + identity * 11 % 70)
    cx, cy = size / 2, size / 2
    w, h = size * (0.28 + 0.01 * (identity % 4)) * width, size * 0.38
    d.ellipse([cx - w, cy - h, cx + w, cy + h], fill=skin, outline=(90, 70, 60), width=2)
    er = size * 0.04 * eye
    for sx in (-1, 1):
        ex = cx + sx * w * 0.42
        d.ellipse([ex - er, cy - h * 0.25 - er, ex + er, cy - h * 0.25 + er], fill=(40, 40, 50))
    nl = size * 0.09 * nose
    d.polygon([(cx, cy - nl), (cx - nl * 0.4, cy + nl * 0.5), (cx + nl * 0.4, cy + nl * 0.5)],
              fill=(170, 110, 95))
    mw = w * 0.45 * mouth
    d.arc([cx - mw, cy + h * 0.3, cx + mw, cy + h * 0.6], 10, 170, fill=(150, 40, 50), width=3)
    return img


#: the quality cell of a flagged row (figures as the build writes them)
FLAGGED_QUALITY = ('{"flipped_area_fraction":0.034,"flipped_triangles":812,"ok":false,'
                   '"scale_drift":0.02,"self_intersections":95}')


def build_set(folder, n_identities: int = 12, methods=METHODS, size: int = 160,
              flagged=(), labels=None) -> Path:
    """Write ``n_identities`` x ``methods`` PNGs and a manifest.csv with blinded names.

    ``flagged``: (identity, method) cells whose row gets ``status = flagged``
    (the others ``ok``), as `caristudy stimuli build` marks a caricature that
    tripped the quality flags.  ``methods`` may hold any ids (issue #29);
    with ids other than the paper's, or with ``labels`` (id -> label), a
    methods.json is written as the build writes it: the built-ins as
    ``builtin``, the others as ``plugin`` methods."""
    flagged = set(flagged)
    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(1, n_identities + 1):
        ident = f"id{i:02d}"
        for m in methods:
            image_id = hashlib.sha1(f"{ident}/{m}".encode()).hexdigest()[:8]
            rel = f"images/{image_id}.png"
            face(i, m, size).save(folder / rel)
            bad = (ident, m) in flagged
            rows.append({"image_id": image_id, "identity": ident, "method": m, "file": rel,
                         "seed": i, "status": "flagged" if bad else "ok",
                         "quality": FLAGGED_QUALITY if bad else '{"ok":true}'})
    with (folder / "manifest.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    if labels is not None or any(m not in EXAGGERATION for m in methods):
        write_methods_json(folder, [m for m in methods if m != "original"], labels or {})
    return folder


def write_methods_json(folder, methods, labels) -> Path:
    """methods.json (docs/own_study_interfaces.md) for ``methods``."""
    entries = []
    for m in methods:
        if m in PAPER_LABELS:
            entries.append({"id": m, "label": labels.get(m, PAPER_LABELS[m]), "source": "builtin",
                            "base": m, "params": {"factor": 1.5} if m == "edfm" else {}})
        else:
            entries.append({"id": m, "label": labels.get(m, m), "source": "plugin",
                            "callable": f"lab_methods.{m}:caricaturize",
                            "params": {"strength": 2.0}})
    path = Path(folder) / "methods.json"
    path.write_text(json.dumps({"format": 1, "methods": entries}, indent=1))
    return path


def manifest_methods(folder) -> dict:
    """image_id -> (identity, method), read back from the manifest."""
    with (Path(folder) / "manifest.csv").open(newline="") as fh:
        return {r["image_id"]: (r["identity"], r["method"]) for r in csv.DictReader(fh)}
