"""A stimulus set: a folder with ``manifest.csv`` and the images it names.

The manifest has at least the columns ``image_id, identity, method, file``
(``file`` relative to the folder).  Of the others, ``status`` (``ok``,
``flagged``, ``failed``; empty counts as ``ok``) and ``quality`` (the quality
figures, JSON) are read: a failed row is skipped, a flagged image is kept and
marked, and the study decides whether participants see it (``flagged`` key of
the study file).  Images are served by ``image_id``, which says nothing about
the method.

A method is any id matching :data:`~caristudy_common.contract.ID_PATTERN`
(``original`` is the unmodified face).  ``methods.json`` beside the manifest
(written by ``caristudy stimuli build``, see docs/own_study_interfaces.md)
says where each method comes from (its ``source``, ``label`` and
``params``); a set without it is read as built-in methods with the paper's
labels (and any other id labelled by itself, source unknown).
"""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

from caristudy_common.contract import ID_RE, ID_PATTERN, METHOD_LABELS
from caristudy_common.errors import BadInput

from .constants import (ALL_METHODS, IMAGE_TYPES, MANIFEST, MANIFEST_COLUMNS, METHODS,
                        STATUS_FAILED, STATUS_FLAGGED, STATUS_OK)

#: The file beside the manifest that describes the set's methods.
METHODS_FILE = "methods.json"
METHODS_FORMAT = 1
#: Where a method's images come from (``source`` in methods.json).
METHOD_SOURCES = ("builtin", "plugin", "entry_point", "variant", "meshes", "images")


@dataclass(frozen=True)
class Image:
    """One stimulus image."""

    image_id: str
    identity: str
    method: str
    path: Path
    status: str = STATUS_OK
    quality: str = ""  # the manifest's quality cell (JSON), as written

    @property
    def mimetype(self) -> str:
        return IMAGE_TYPES[self.path.suffix.lower()]

    @property
    def flagged(self) -> bool:
        return self.status == STATUS_FLAGGED

    def flag_reason(self) -> str:
        """What tripped, for the admin: the ``tripped`` list of the quality
        figures when the build records one, else their scalar figures (the
        thresholds live with the generators, which the study app does not import)."""
        try:
            q = json.loads(self.quality) if self.quality else {}
        except ValueError:
            return f"unreadable quality cell {self.quality[:60]!r}"
        if not isinstance(q, dict):
            return f"unreadable quality cell {self.quality[:60]!r}"
        tripped = q.get("tripped")
        if isinstance(tripped, list) and tripped:
            return ", ".join(map(str, tripped))
        parts = [f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                 for k, v in q.items()
                 if k != "ok" and isinstance(v, (int, float)) and not isinstance(v, bool)]
        return ", ".join(parts) or "no quality figures recorded"


@dataclass(frozen=True)
class StimulusSet:
    """Images indexed by id and by (identity, method)."""

    root: Path
    images: Mapping[str, Image]
    by_cell: Mapping[tuple, Image]
    #: method id -> its methods.json entry (id, label, source, params, ...)
    method_info: Mapping[str, dict] = None

    @property
    def methods(self) -> list[str]:
        """The methods with at least one image (``original`` included)."""
        return sorted({img.method for img in self.images.values()})

    def method_entry(self, method: str) -> dict:
        """The methods.json entry of ``method``; for a set without one (or a
        method it does not list) the built-in entry with the paper's label, or
        ``{"id", "label": id, "source": None, "params": {}}`` for other ids."""
        info = (self.method_info or {}).get(method)
        if info is not None:
            return dict(info)
        if method in METHODS:
            return {"id": method, "label": METHOD_LABELS[method], "source": "builtin",
                    "base": method, "params": {}}
        return {"id": method, "label": method, "source": None, "params": {}}

    def method_label(self, method: str) -> str:
        """The display name of ``method`` (admin and export only: never shown
        to participants)."""
        return self.method_entry(method)["label"]

    @property
    def identities(self) -> list[str]:
        return sorted({img.identity for img in self.images.values()})

    @property
    def flagged(self) -> list[Image]:
        """The images whose quality flags tripped, by identity then method."""
        order = {m: i for i, m in enumerate(ALL_METHODS)}
        return sorted((img for img in self.images.values() if img.flagged),
                      key=lambda img: (img.identity, order.get(img.method, len(order)),
                                       img.method))

    def image(self, identity: str, method: str) -> Image:
        return self.by_cell[(identity, method)]

    def complete_identities(self, methods: Sequence[str]) -> list[str]:
        """Identities that have an image for every one of ``methods``."""
        return [i for i in self.identities if all((i, m) in self.by_cell for m in methods)]


def load_stimulus_set(folder) -> StimulusSet:
    """Read and validate a stimulus set folder.

    Raises
    ------
    BadInput
        naming the missing folder, manifest, column, file, duplicate id or
        unknown method.
    """
    root = Path(folder).expanduser().resolve()
    if not root.is_dir():
        raise BadInput(f"stimulus folder {str(root)!r} does not exist")
    manifest = root / MANIFEST
    if not manifest.is_file():
        raise BadInput(f"stimulus folder {str(root)!r} has no {MANIFEST}")
    with manifest.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        columns = reader.fieldnames or []
        missing = [c for c in MANIFEST_COLUMNS if c not in columns]
        if missing:
            raise BadInput(f"{manifest} lacks the column(s) {', '.join(missing)} "
                           f"(needs {', '.join(MANIFEST_COLUMNS)})")
        rows = list(reader)
    if not rows:
        raise BadInput(f"{manifest} lists no images")
    images: dict[str, Image] = {}
    by_cell: dict[tuple, Image] = {}
    for line, row in enumerate(rows, start=2):
        where = f"{manifest} line {line}"
        status = (row.get("status") or "").strip() or STATUS_OK
        if status == STATUS_FAILED:
            continue  # the build could not produce this image; it names it in its report
        if status not in (STATUS_OK, STATUS_FLAGGED):
            raise BadInput(f"{where}: status {status!r} is not one of "
                           f"{STATUS_OK}, {STATUS_FLAGGED}, {STATUS_FAILED}")
        image_id, identity, method, file = (
            (row.get(c) or "").strip() for c in MANIFEST_COLUMNS)
        if not image_id or not identity or not method or not file:
            raise BadInput(f"{where}: empty image_id, identity, method or file")
        if not image_id.replace("-", "").replace("_", "").isalnum():
            raise BadInput(f"{where}: image_id {image_id!r} must be letters, digits, - or _")
        if not ID_RE.match(method):
            raise BadInput(f"{where}: method {method!r} must match {ID_PATTERN} "
                           "(a lowercase letter, then up to 31 lowercase letters, digits or _)")
        path = (root / file).resolve()
        if root not in path.parents:
            raise BadInput(f"{where}: file {file!r} lies outside the stimulus folder")
        if path.suffix.lower() not in IMAGE_TYPES:
            raise BadInput(f"{where}: file {file!r} is not one of {', '.join(IMAGE_TYPES)}")
        if not path.is_file():
            raise BadInput(f"{where}: image file {file!r} does not exist")
        if image_id in images:
            raise BadInput(f"{where}: duplicate image_id {image_id!r}")
        if (identity, method) in by_cell:
            raise BadInput(f"{where}: second image for identity {identity!r}, method {method!r}")
        img = Image(image_id, identity, method, path, status,
                    (row.get("quality") or "").strip())
        images[image_id] = img
        by_cell[(identity, method)] = img
    return StimulusSet(root=root, images=images, by_cell=by_cell,
                       method_info=read_methods_file(root))


def read_methods_file(root) -> dict | None:
    """``methods.json`` of a stimulus folder as {method id: entry}, or None
    when the folder has none.

    Raises
    ------
    BadInput
        naming the file and the key when it is not the format of
        docs/own_study_interfaces.md.
    """
    path = Path(root) / METHODS_FILE
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise BadInput(f"{path} is not valid JSON: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != METHODS_FORMAT:
        raise BadInput(f"{path}: 'format' must be {METHODS_FORMAT}")
    entries = data.get("methods")
    if not isinstance(entries, list):
        raise BadInput(f"{path}: 'methods' must be a list of method entries")
    out: dict = {}
    for n, entry in enumerate(entries, start=1):
        where = f"{path} methods #{n}"
        if not isinstance(entry, dict):
            raise BadInput(f"{where}: must be an object with id, label, source, params")
        mid = entry.get("id")
        if not isinstance(mid, str) or not ID_RE.match(mid):
            raise BadInput(f"{where}: 'id' {mid!r} must match {ID_PATTERN}")
        if mid in out:
            raise BadInput(f"{where}: method {mid!r} is listed twice")
        label = entry.get("label", METHOD_LABELS.get(mid, mid))
        if not isinstance(label, str) or not label.strip():
            raise BadInput(f"{where}: 'label' of {mid!r} must be a non-empty string")
        source = entry.get("source")
        if source not in METHOD_SOURCES:
            raise BadInput(f"{where}: 'source' of {mid!r} must be one of "
                           f"{', '.join(METHOD_SOURCES)}, got {source!r}")
        params = entry.get("params", {})
        if not isinstance(params, dict):
            raise BadInput(f"{where}: 'params' of {mid!r} must be an object")
        out[mid] = dict(entry, label=label, params=params)
    return out
