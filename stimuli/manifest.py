"""``manifest.csv`` of a stimulus set: writing, reading and checking it.

The first four columns are a contract with the study app
(``image_id, identity, method, file``; ``file`` relative to the set folder);
the others record how each image was made.  A cell the build could not
produce keeps its row with ``status = failed``, an empty ``image_id`` and
``file``, and the reason in ``error``, so that no failure goes unnoticed.
"""
from __future__ import annotations

import csv
import hashlib
import json
import os
import re
from pathlib import Path

from caristudy_common.contract import ID_RE, MANIFEST_COLUMNS
from caristudy_common.contract import MANIFEST_FILE as MANIFEST
from caristudy_common.errors import BadInput
from stimuli.methods import ALL_METHODS, METHODS_FILE, ORIGINAL, label_of

COLUMNS = (*MANIFEST_COLUMNS, "params", "seed", "status", "quality",
           "mesh_file", "mesh_sha256", "image_sha256", "code_version", "render_settings",
           "framing", "source", "error", "generation_key", "render_key")
CONTRACT_COLUMNS = MANIFEST_COLUMNS
STATUSES = ("ok", "flagged", "failed")
OK, FLAGGED, FAILED = STATUSES
BLINDED_ID = re.compile(r"^[0-9a-f]{12}$")
IMAGES_DIR, MESHES_DIR = "images", "meshes"


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def flag_summary(quality: dict) -> str:
    """The scalar figures of a quality dict, for messages (the nested
    distinctiveness figures stay in the manifest)."""
    parts = []
    for key, value in quality.items():
        if key == "ok" or isinstance(value, (dict, list)) or value is None:
            continue
        parts.append(f"{key} {value:.3g}" if isinstance(value, float) else f"{key} {value}")
    return ", ".join(parts) or "no details"


def write_manifest(folder, rows) -> Path:
    """Write rows (dicts with the ``COLUMNS`` keys) atomically."""
    path = Path(folder) / MANIFEST
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _cell(row.get(k)) for k in COLUMNS})
    os.replace(tmp, path)
    return path


def _cell(value):
    if value is None:
        return ""
    if isinstance(value, (dict, list, tuple)):
        return json.dumps(value, sort_keys=True, separators=(",", ":"))
    return value


def read_manifest(folder) -> list:
    """Rows of ``folder/manifest.csv`` as dicts of strings.

    Raises BadInput when the folder or manifest is missing or lacks the contract columns.
    """
    folder = Path(folder)
    path = folder / MANIFEST
    if not folder.is_dir():
        raise BadInput(f"stimulus folder {str(folder)!r} does not exist")
    if not path.is_file():
        raise BadInput(f"{folder}: no {MANIFEST} (build the set with `caristudy stimuli build`)")
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        header = tuple(reader.fieldnames or ())
        if header[:4] != CONTRACT_COLUMNS:
            raise BadInput(f"{path}: the columns must start with {','.join(CONTRACT_COLUMNS)}, "
                           f"got {','.join(header[:4]) or 'nothing'}")
        return list(reader)


def read_methods(folder) -> list:
    """The entries of ``folder/methods.json`` (id, label, source, ...), in the set's order.

    A set built before ``methods.json`` existed is read as the built-ins of its
    manifest with their paper labels (source ``builtin``).

    Raises BadInput when the file is there but unreadable or ill-formed.
    """
    folder = Path(folder)
    path = folder / METHODS_FILE
    if not path.is_file():
        seen = list(dict.fromkeys(r.get("method", "") for r in read_manifest(folder)))
        return [{"id": m, "label": label_of(m), "source": "builtin", "base": m, "params": {}}
                for m in ALL_METHODS if m in seen and m != ORIGINAL]
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise BadInput(f"{path}: not readable JSON ({exc})") from None
    entries = data.get("methods") if isinstance(data, dict) else None
    if not isinstance(entries, list) or not all(isinstance(e, dict) and isinstance(e.get("id"), str)
                                                and ID_RE.match(e["id"]) for e in entries):
        raise BadInput(f"{path}: 'methods' must be a list of entries with an id matching {ID_RE.pattern}")
    return entries


def _blinding_problems(row: dict, where: str, telling) -> list:
    """A row's names (image id, image and mesh file) that reveal a method or are not blinded."""
    image_id, problems = row.get("image_id", ""), []
    for name in (image_id, Path(row.get("file", "")).name, Path(row.get("mesh_file", "")).name):
        leaked = [m for m in telling if m in name.lower()]
        if leaked:
            problems.append(f"{where}: {name!r} reveals the method {leaked[0]!r}")
    if image_id and not BLINDED_ID.match(image_id):
        problems.append(f"{where}: image_id {image_id!r} is not a blinded id (12 hex digits)")
    return problems


def _file_problems(folder: Path, row: dict, where: str) -> list:
    """A row's image and mesh files: listed (the image), present, matching their SHA-256."""
    problems = []
    for key, sha_key in (("file", "image_sha256"), ("mesh_file", "mesh_sha256")):
        rel = row.get(key, "")
        if not rel:
            if key == "file":
                problems.append(f"{where}: no image file listed")
            continue
        path = folder / rel
        if not path.is_file():
            problems.append(f"{where}: {rel} does not exist")
        elif row.get(sha_key) and sha256_file(path) != row[sha_key]:
            problems.append(f"{where}: {rel} does not match its recorded {sha_key}")
    return problems


def check_set(folder, *, methods=None, strict: bool = False) -> dict:
    """Verify a stimulus set.

    Every identity must have an image for every method and an original, every
    listed file must exist and match its recorded SHA-256, ids must be unique
    and blinded (no method name in any file name or id).

    Parameters
    ----------
    folder : the set folder
    methods : methods every identity must have (default: every method in the manifest)
    strict : count images whose quality flags tripped as problems too

    Returns
    -------
    dict with ``ok`` (bool), ``problems`` (list of str), ``warnings``,
    ``identities``, ``methods`` and ``images`` (counts and ids).
    """
    folder = Path(folder)
    rows = read_manifest(folder)
    listed = [e["id"] for e in read_methods(folder)]
    known = (ORIGINAL, *listed) if (folder / METHODS_FILE).is_file() else ALL_METHODS
    # a method id made of hex digits only (e.g. "fab") may turn up in a blinded
    # hex name by chance, which reveals nothing: the blinded names are checked
    # to be hex instead
    telling = [m for m in dict.fromkeys((*ALL_METHODS, *listed)) if not re.fullmatch(r"[0-9a-f]+", m)]
    problems, warnings = [], []
    seen_ids, cells = set(), {}
    for line, row in enumerate(rows, start=2):
        where = f"{MANIFEST} line {line}"
        ident, method, status = row.get("identity", ""), row.get("method", ""), row.get("status", "")
        if method not in known:
            problems.append(f"{where}: unknown method {method!r}"
                            + (f" (not in {METHODS_FILE})" if (folder / METHODS_FILE).is_file() else ""))
            continue
        if (ident, method) in cells:
            problems.append(f"{where}: a second row for {ident} / {method}")
        cells[(ident, method)] = row
        if status == FAILED:
            problems.append(f"{ident} / {method} was not produced: {row.get('error') or 'no reason recorded'}")
            continue
        if status not in STATUSES:
            problems.append(f"{where}: status {status!r} is not one of {', '.join(STATUSES)}")
        if status == FLAGGED:
            try:
                detail = flag_summary(json.loads(row.get("quality") or "{}"))
            except (ValueError, AttributeError):
                detail = "unreadable quality column"
            (problems if strict else warnings).append(f"{ident} / {method}: quality flags tripped ({detail})")
        image_id = row.get("image_id", "")
        if image_id in seen_ids:
            problems.append(f"{where}: duplicate image_id {image_id!r}")
        seen_ids.add(image_id)
        problems += _blinding_problems(row, where, telling) + _file_problems(folder, row, where)
    identities = sorted({i for i, _ in cells})
    wanted = tuple(methods) if methods else tuple(m for m in known if any(k[1] == m for k in cells))
    wanted = (ORIGINAL,) + tuple(m for m in wanted if m != ORIGINAL)
    for ident in identities:
        for m in wanted:
            if (ident, m) not in cells:
                problems.append(f"{ident} has no {m} image")
    return {"ok": not problems, "folder": str(folder), "identities": len(identities),
            "methods": list(wanted), "images": len(seen_ids), "problems": problems,
            "warnings": warnings}
