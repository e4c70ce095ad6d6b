"""Design versions of a study (``study_versions``).

The first start of a study on a database records its design: the digest of
:meth:`~study_app.study.Study.design_parts` (methods and their parameters,
the stimulus manifest's hash, trials, statements, scale, orders, conditions)
with the design itself and the texts.  A later start with the same digest
serves that version; with another digest it is refused, naming the parts that
changed, unless a new version is asked for (``caristudy serve
--new-version``, or ``version = N`` in the study file): participants then get
the new version, and every export row says which version its participant
took (``study_version``).  A change of the texts only (title, consent,
instructions, debrief) stays within the version, with a logged note.
"""
from __future__ import annotations

import hashlib
import json
import logging
from datetime import datetime, timezone

from sqlalchemy import insert, select, update
from sqlalchemy.exc import IntegrityError

from caristudy_common.errors import BadInput

from .db import read_transaction, write_transaction
from .models import study_versions

log = logging.getLogger("study_app.versions")


def design_digest(parts: dict) -> str:
    """sha256 hex of the design parts as canonical JSON."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def changed_parts(old: dict, new: dict) -> list[str]:
    """The names of the parts that differ between two :meth:`design_parts`."""
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))


def recorded_versions(db, slug: str | None = None) -> list[dict]:
    """Every recorded version (of ``slug``, else of every study), oldest first:
    ``{"study", "version", "digest", "design", "created_at"}``."""
    v = study_versions.c
    query = select(v.study, v.version, v.digest, v.design, v.created_at)
    if slug is not None:
        query = query.where(v.study == slug)
    with read_transaction(db) as conn:
        rows = conn.execute(query.order_by(v.study, v.version)).all()
    out = []
    for study, version, digest, design, created in rows:
        created = created if isinstance(created, datetime) else datetime.fromisoformat(created)
        out.append({"study": study, "version": version, "digest": digest,
                    "design": json.loads(design),
                    "created_at": created.strftime("%Y-%m-%dT%H:%M:%SZ")})
    return out


def record_version(db, study, *, new_version: bool = False, now=None) -> tuple[int, str | None]:
    """The version ``study`` is served as, recorded if new; (version, note).

    ``note`` says what was recorded or changed (None: nothing).  Raises
    BadInput (one line, naming what changed) for a changed design without
    ``new_version`` or ``study.version``, and for a ``study.version`` that is
    recorded with another design or is older than the latest.
    """
    parts = study.design_parts()
    digest = design_digest(parts)
    texts = study.text_parts()
    now = now or datetime.now(timezone.utc).replace(tzinfo=None)
    v = study_versions.c
    try:
        with write_transaction(db) as conn:
            rows = conn.execute(select(v.version, v.digest, v.parts, v.texts)
                                .where(v.study == study.slug).order_by(v.version)).all()
            by_version = {r[0]: r for r in rows}
            latest = rows[-1] if rows else None
            row = dict(study=study.slug, digest=digest, design=json.dumps(study.design(),
                                                                          sort_keys=True),
                       parts=json.dumps(parts, sort_keys=True), texts=json.dumps(texts,
                                                                                 sort_keys=True),
                       created_at=now)
            wanted = study.version
            if latest is None:
                conn.execute(insert(study_versions).values(version=wanted or 1, **row))
                return wanted or 1, f"study {study.slug!r}: design version {wanted or 1} recorded"
            if wanted is not None and wanted in by_version:
                target = by_version[wanted]
            elif wanted is not None:
                if wanted < latest[0]:
                    raise BadInput(f"{study.source or study.slug}: version = {wanted}, but the "
                                   f"database's latest version of {study.slug!r} is "
                                   f"{latest[0]}: give version = {latest[0] + 1} or more")
                conn.execute(insert(study_versions).values(version=wanted, **row))
                return wanted, (f"study {study.slug!r}: new design version {wanted} recorded "
                                f"(changed: {', '.join(changed_parts(json.loads(latest[2]), parts)) or 'nothing'})")
            else:
                target = latest
            number, old_digest, old_parts, old_texts = target
            if old_digest == digest:
                if json.loads(old_texts) == texts:
                    return number, None
                conn.execute(update(study_versions)
                             .where(v.study == study.slug, v.version == number)
                             .values(texts=row["texts"], design=row["design"]))
                changed = changed_parts(json.loads(old_texts), texts)
                return number, (f"study {study.slug!r}: texts changed within version {number} "
                                f"({', '.join(changed)}); the design is the same")
            changed = ", ".join(changed_parts(json.loads(old_parts), parts))
            if wanted is not None:
                raise BadInput(f"{study.source or study.slug}: version = {wanted} is recorded "
                               f"with another design (changed: {changed}); give version = "
                               f"{latest[0] + 1} for a new one")
            if not new_version:
                raise BadInput(
                    f"study {study.slug!r}: the design differs from version {number} recorded "
                    f"in the database (changed: {changed}); restart with --new-version (or "
                    f"version = {latest[0] + 1} in the study file) to start version "
                    f"{latest[0] + 1}, or serve the recorded design")
            conn.execute(insert(study_versions).values(version=latest[0] + 1, **row))
            return latest[0] + 1, (f"study {study.slug!r}: new design version {latest[0] + 1} "
                                   f"recorded (changed: {changed})")
    except IntegrityError:
        # another server process recorded the same version at the same moment
        return record_version(db, study, new_version=False, now=now)
