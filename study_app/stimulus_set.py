"""A stimulus set: a folder with ``manifest.csv`` and the images it names.

The manifest has at least the columns ``image_id, identity, method, file``
(``file`` relative to the folder).  Of the others, ``status`` (``ok``,
``flagged``, ``failed``; empty counts as ``ok``) and ``quality`` (the quality
figures, JSON) are read: a failed row is skipped, a flagged image is kept and
marked, and the study decides whether participants see it (``flagged`` key of
the study file).  Images are served by ``image_id``, which says nothing about
the method.
"""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

from caristudy_common.errors import BadInput

from .constants import (ALL_METHODS, IMAGE_TYPES, MANIFEST, MANIFEST_COLUMNS,
                        STATUS_FAILED, STATUS_FLAGGED, STATUS_OK)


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

    @property
    def identities(self) -> list[str]:
        return sorted({img.identity for img in self.images.values()})

    @property
    def flagged(self) -> list[Image]:
        """The images whose quality flags tripped, by identity then method."""
        order = {m: i for i, m in enumerate(ALL_METHODS)}
        return sorted((img for img in self.images.values() if img.flagged),
                      key=lambda img: (img.identity, order[img.method]))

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
        if method not in ALL_METHODS:
            raise BadInput(f"{where}: unknown method {method!r} (expected one of "
                           f"{', '.join(ALL_METHODS)})")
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
    return StimulusSet(root=root, images=images, by_cell=by_cell)
