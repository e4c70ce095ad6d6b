"""A study definition, read from a TOML file (see examples/study.toml).

Every key is checked: an unknown key or a bad value raises ``BadInput``
naming the file and the key, so that a typo never silently changes the
protocol.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from caristudy_common.contract import (DEFAULT_SCALE_LABELS, ID_PATTERN, ID_RE, MAX_SCALE_POINTS,
                                       MAX_STATEMENTS, MAX_STUDY_METHODS, MIN_SCALE_POINTS,
                                       MIN_STUDY_METHODS)
from caristudy_common.errors import BadInput
from caristudy_common.tomlfile import check_keys, read_toml, typed_value

from .constants import (ATTENTION_STATEMENT, COUNTERBALANCED, FLAGGED_CHOICES,
                        FLAGGED_DROP_IDENTITY, FLAGGED_OMIT, FLAGGED_SERVE, METHODS, MIN_RANKED,
                        ORDERINGS, REFERENCE, STATEMENTS)
from .pairwise import check_study_keys, parse_part1
from .stimulus_set import StimulusSet, load_stimulus_set

SLUG_RE = re.compile(r"^[a-z0-9][a-z0-9-]{0,39}$")
REPEAT_VISITS = ("resume", "refuse")

DEFAULT_CONSENT = (
    "You are invited to take part in a study on 3D facial caricatures. You will "
    "rank computer-generated caricatures of faces and rate them. It takes about "
    "15 minutes. Your answers are stored anonymously and used for research only. "
    "Taking part is voluntary and you can stop at any time without giving a reason.")
DEFAULT_DEBRIEF = (
    "The caricatures you saw were made by computer programs from 3D face models: two "
    "published methods and three newer ones. Your rankings and ratings help us find out "
    "which automatic methods people prefer and why. Thank you for taking part.")
#: The same without the paper's methods and statements (a study of its own):
#: nothing in them may describe a design the study does not have.
DEFAULT_CONSENT_OWN = (
    "You are invited to take part in a study on 3D facial caricatures. You will "
    "rank computer-generated caricatures of faces{rate}. Your answers are stored "
    "anonymously and used for research only. Taking part is voluntary and you can "
    "stop at any time without giving a reason.")
DEFAULT_DEBRIEF_OWN = (
    "The caricatures you saw were made by {n} computer methods from 3D face models. Your "
    "rankings{rate} help us find out which automatic methods people prefer and why. "
    "Thank you for taking part.")
DEFAULT_INSTRUCTED_TEMPLATE = ("To show that you are reading the statements, please choose "
                               "\u201c{label}\u201d here.")
DEFAULT_INSTRUCTED = DEFAULT_INSTRUCTED_TEMPLATE.format(label=DEFAULT_SCALE_LABELS[1])
DEFAULT_SCALE_POINTS = len(DEFAULT_SCALE_LABELS)
#: Participant-facing texts a study file may set (``[texts]``); ``{n}`` in them
#: is replaced by the number of caricatures on the page.
TEXT_KEYS = ("instructions", "ranking_task", "likert_intro", "reference_caption",
             "pairwise_task")


@dataclass(frozen=True)
class Scale:
    """The Likert scale: ``points`` answers 1..points and their labels as the
    study file gives them (the two ends, or one per point)."""

    points: int = DEFAULT_SCALE_POINTS
    labels: tuple = DEFAULT_SCALE_LABELS

    @property
    def min(self) -> int:
        return 1

    @property
    def max(self) -> int:
        return self.points

    @property
    def point_labels(self) -> list[str]:
        """One label per point, as the radio buttons show them: the given
        label, or the point's number between two end labels."""
        if len(self.labels) == self.points:
            return list(self.labels)
        return [self.labels[0]] + [str(v) for v in range(2, self.points)] + [self.labels[-1]]

    def to_dict(self) -> dict:
        return {"points": self.points, "min": self.min, "max": self.max,
                "labels": list(self.labels)}


@dataclass(frozen=True)
class Attention:
    """Optional attention checks."""

    instructed_item: bool = False
    instructed_text: str = DEFAULT_INSTRUCTED
    instructed_answer: int = 2
    repeat_trial: bool = False


@dataclass(frozen=True)
class Exclusion:
    """Rules that turn a completed participant into an ``excluded`` one."""

    attention_failed: bool = True
    min_retest_tau: float | None = None
    speeder_median_rt_ms: int | None = None
    straightlining: bool = False


@dataclass(frozen=True)
class Study:
    """One study: protocol, texts and its stimulus set."""

    slug: str
    title: str
    stimuli: StimulusSet
    description: str = ""
    consent: str = DEFAULT_CONSENT
    debrief: str = DEFAULT_DEBRIEF
    methods: tuple = METHODS
    trials: int = 12
    identities: tuple = ()
    statements: tuple = tuple(STATEMENTS.items())
    demographics: bool = True
    practice: bool = True
    practice_identity: str | None = None
    seed: int = 0
    repeat_visits: str = "resume"
    #: the link parameter carrying the recruiter's per-session value ("" : SESSION_ID
    #: with PROLIFIC_PID, assignmentId with workerId); a resume must match it
    session_param: str = ""
    completion_code: str = ""
    redirect_url: str = ""
    attention: Attention = field(default_factory=Attention)
    exclusion: Exclusion = field(default_factory=Exclusion)
    flagged: str = FLAGGED_OMIT
    positions: str = COUNTERBALANCED
    likert_order: str = COUNTERBALANCED
    #: whether ranking pages show the original face beside the caricatures
    reference: bool = True
    scale: Scale = field(default_factory=Scale)
    #: participant-facing texts the study file sets ([texts]); the pages compute the others
    texts: tuple = ()
    #: sha256 of the study file's bytes ("sha256:<hex>"), for the export's data package
    digest: str = ""
    #: identities that have every image and may be shown (Part 1 pool, practice spares)
    eligible: tuple = ()
    #: (identity, why) of identities left out because of flagged images
    left_out: tuple = ()
    #: image ids no participant is shown (flagged ones unless ``flagged = "serve"``,
    #: every image of a left-out identity); the image URL refuses them
    hidden: frozenset = frozenset()
    source: str = ""
    #: Part 1 as pairwise comparisons ([part1] task = "pairwise"): a
    #: study_app.pairwise.PairwiseTask; None: ranking trials
    pairwise: object = None

    @property
    def statement_ids(self) -> list[str]:
        return [s for s, _ in self.statements]

    @property
    def has_likert(self) -> bool:
        """Whether the study has a Part 2 (``statements = []``: it has none)."""
        return bool(self.statements)

    def text(self, key: str, n: int | None = None) -> str | None:
        """The study file's ``[texts] key`` with ``{n}`` replaced, or None (the
        page then computes its default from the design)."""
        value = dict(self.texts).get(key)
        return None if value is None else value.replace("{n}", "" if n is None else str(n))

    @property
    def page_texts(self) -> dict:
        """The ``[texts]`` the participant's script fills in per page (raw, with ``{n}``)."""
        return dict(self.texts)

    def method_label(self, method: str) -> str:
        """Display name of a method (admin and export only, never shown to participants)."""
        return self.stimuli.method_label(method)

    def design(self) -> dict:
        """The study's design as the export's data package records it
        (docs/own_study_interfaces.md: ``design``)."""
        return {"format": 1, "study": self.slug, "title": self.title,
                "study_digest": self.digest,
                "methods": [self.stimuli.method_entry(m) for m in self.methods],
                "reference": self.reference, "trials": self.trials,
                "statements": [{"id": sid, "text": text} for sid, text in self.statements],
                "scale": self.scale.to_dict(),
                **({"part1": self.pairwise.to_dict()} if self.pairwise else {})}

    def shown(self, identity: str, method: str) -> bool:
        """Whether participants see the image of (identity, method)."""
        img = self.stimuli.by_cell.get((identity, method))
        return img is not None and img.image_id not in self.hidden

    def shown_methods(self, identity: str) -> list[str]:
        """The study's methods whose caricature of ``identity`` participants see."""
        return [m for m in self.methods if self.shown(identity, m)]

    @property
    def max_items(self) -> int:
        """Caricatures on a ranking page at most (fewer where images are left out)."""
        return len(self.methods)

    @property
    def fewer_items(self) -> bool:
        """Whether some ranking page shows fewer than :attr:`max_items` caricatures."""
        return any(len(self.shown_methods(i)) < self.max_items for i in self.eligible)


_TOP_KEYS = {"slug", "title", "description", "stimuli", "methods", "trials", "identities",
             "demographics", "practice", "practice_identity", "seed", "repeat_visits",
             "completion_code", "redirect_url", "consent", "debrief", "statements", "attention",
             "exclusion", "flagged", "positions", "likert_order", "reference", "scale",
             "texts", "session_param", "part1",
             # owned by `caristudy stimuli build` (stimuli/config.py checks them)
             "build", "method"}


def load_study(path, *, stimuli=None) -> Study:
    """Read a study TOML file.

    Parameters
    ----------
    path : path of the TOML file.
    stimuli : optional stimulus folder replacing the file's ``stimuli`` key.
        Relative paths in the file resolve against the file's folder.
    """
    path = Path(path).expanduser()
    data = read_toml(path, "study file")
    digest = "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()
    return study_from_dict(data, base=path.resolve().parent, stimuli=stimuli, source=str(path),
                           digest=digest)


def study_from_dict(data: dict, *, base=".", stimuli=None, source="<dict>",
                    digest: str | None = None) -> Study:
    """Build a :class:`Study` from the parsed TOML (see :func:`load_study`).

    ``digest``: the study file's (``sha256:<hex>`` of its bytes); default the
    sha256 of ``data`` as canonical JSON (a study made in code has no file).
    """
    where = source
    if digest is None:
        digest = "sha256:" + hashlib.sha256(json.dumps(
            data, sort_keys=True, default=str).encode()).hexdigest()
    check_keys(data, _TOP_KEYS, where)
    slug = typed_value(data, "slug", str, where, "study")
    if not SLUG_RE.match(slug):
        raise BadInput(f"{where}: slug {slug!r} must be 1-40 lowercase letters, digits or -")
    title = typed_value(data, "title", str, where, None)
    if not title:
        raise BadInput(f"{where}: 'title' is required")
    folder = stimuli if stimuli is not None else typed_value(data, "stimuli", str, where, None)
    if folder is None:
        raise BadInput(f"{where}: 'stimuli' (the stimulus folder) is required")
    folder = Path(folder).expanduser()
    if not folder.is_absolute():
        folder = Path(base) / folder if stimuli is None else Path.cwd() / folder
    stimulus_set = load_stimulus_set(folder)

    methods = _methods(data, stimulus_set, where)
    reference = typed_value(data, "reference", bool, where, True)
    needed = ((REFERENCE,) if reference else ()) + methods
    complete = stimulus_set.complete_identities(needed)
    flagged = _choice(data, "flagged", FLAGGED_CHOICES, FLAGGED_OMIT, where)
    positions = _choice(data, "positions", ORDERINGS, COUNTERBALANCED, where)
    likert_order = _choice(data, "likert_order", ORDERINGS, COUNTERBALANCED, where)
    left_out = dict(_left_out(stimulus_set, complete, methods, flagged, reference))
    eligible = [i for i in complete if i not in left_out]
    hidden = frozenset() if flagged == FLAGGED_SERVE else frozenset(
        img.image_id for img in stimulus_set.images.values()
        if img.flagged or img.identity in left_out)
    identities = tuple(typed_value(data, "identities", list, where, []))
    for ident in identities:
        if ident not in complete:
            raise BadInput(f"{where}: identity {ident!r} lacks images for some of "
                           f"{', '.join(needed)} in {stimulus_set.root}")
        if ident in left_out:
            raise BadInput(f"{where}: identity {ident!r} is left out with "
                           f"flagged = {flagged!r}: {left_out[ident]}")
    pool = list(identities) or eligible
    trials = typed_value(data, "trials", int, where, len(pool))
    if not 1 <= trials <= len(pool):
        dropped = (f" ({len(left_out)} more left out for flagged images, flagged = {flagged!r})"
                   if left_out else "")
        raise BadInput(f"{where}: 'trials' is {trials} but {len(pool)} identities have "
                       f"images for all of {', '.join(needed)} in {stimulus_set.root}"
                       f"{dropped}")

    pairwise = parse_part1(data, where, pool, methods)
    if pairwise is not None:
        check_study_keys(data, where)
    statements = _statements(data, where)
    scale = _scale(data, where)
    texts = _texts(data, where)
    consent = data.get("consent", {})
    if not isinstance(consent, dict):
        raise BadInput(f"{where}: [consent] must be a table")
    check_keys(consent, {"text"}, f"{where} [consent]")
    paper_texts = methods == METHODS and tuple(sid for sid, _ in statements) == tuple(STATEMENTS)
    rate = " and rate them" if statements else ""
    consent_text = typed_value(consent, "text", str, f"{where} [consent]",
                               DEFAULT_CONSENT if paper_texts
                               else DEFAULT_CONSENT_OWN.format(rate=rate))

    att = data.get("attention", {})
    check_keys(att, {"instructed_item", "instructed_text", "instructed_answer",
                      "repeat_trial"}, f"{where} [attention]")
    w = f"{where} [attention]"
    instructed_answer = typed_value(att, "instructed_answer", int, w, 2)
    if not scale.min <= instructed_answer <= scale.max:
        raise BadInput(f"{w}: instructed_answer must be in {scale.min}..{scale.max} "
                       f"(the [scale] has {scale.points} points), got {instructed_answer}")
    answer_label = scale.point_labels[instructed_answer - 1]
    attention = Attention(
        instructed_item=typed_value(att, "instructed_item", bool, w, False),
        instructed_text=typed_value(att, "instructed_text", str, w,
                                    DEFAULT_INSTRUCTED_TEMPLATE.format(label=answer_label)),
        instructed_answer=instructed_answer,
        repeat_trial=typed_value(att, "repeat_trial", bool, w, False))
    if attention.instructed_item and not statements:
        raise BadInput(f"{w}: instructed_item needs a Likert part, but 'statements' is empty")
    if attention.repeat_trial and trials < 2:
        raise BadInput(f"{w}: repeat_trial needs at least 2 trials")

    exc = data.get("exclusion", {})
    w = f"{where} [exclusion]"
    check_keys(exc, {"attention_failed", "min_retest_tau", "speeder_median_rt_ms",
                      "straightlining"}, w)
    exclusion = Exclusion(
        attention_failed=typed_value(exc, "attention_failed", bool, w, True),
        min_retest_tau=typed_value(exc, "min_retest_tau", float, w, None),
        speeder_median_rt_ms=typed_value(exc, "speeder_median_rt_ms", int, w, None),
        straightlining=typed_value(exc, "straightlining", bool, w, False))

    practice_identity = typed_value(data, "practice_identity", str, where, None) or None
    if practice_identity is not None and practice_identity not in complete:
        raise BadInput(f"{where}: practice_identity {practice_identity!r} lacks images "
                       f"for some of {', '.join(needed)}")
    if practice_identity in left_out:
        raise BadInput(f"{where}: practice_identity {practice_identity!r} is left out with "
                       f"flagged = {flagged!r}: {left_out[practice_identity]}")
    repeat_visits = typed_value(data, "repeat_visits", str, where, "resume")
    if repeat_visits not in REPEAT_VISITS:
        raise BadInput(f"{where}: repeat_visits must be one of {', '.join(REPEAT_VISITS)}")
    redirect = typed_value(data, "redirect_url", str, where, "")
    if redirect and not redirect.startswith(("https://", "http://")):
        raise BadInput(f"{where}: redirect_url {redirect!r} must start with https://")
    seed = typed_value(data, "seed", int, where, 0)
    if seed < 0:
        raise BadInput(f"{where}: seed must be >= 0")
    return Study(
        slug=slug, title=title, stimuli=stimulus_set,
        description=typed_value(data, "description", str, where, ""),
        consent=consent_text, debrief=typed_value(
            data, "debrief", str, where, DEFAULT_DEBRIEF if paper_texts else
            DEFAULT_DEBRIEF_OWN.format(n=len(methods), rate=" and ratings" if statements else "")),
        methods=methods, trials=trials, identities=tuple(pool),
        statements=tuple(statements),
        demographics=typed_value(data, "demographics", bool, where, True),
        practice=typed_value(data, "practice", bool, where, pairwise is None),
        practice_identity=practice_identity, seed=seed, repeat_visits=repeat_visits,
        session_param=typed_value(data, "session_param", str, where, ""),
        completion_code=typed_value(data, "completion_code", str, where, ""),
        redirect_url=redirect, attention=attention, exclusion=exclusion,
        flagged=flagged, positions=positions, likert_order=likert_order,
        reference=reference, scale=scale, texts=texts, digest=digest,
        eligible=tuple(eligible), left_out=tuple(left_out.items()), hidden=hidden,
        source=source, pairwise=pairwise)


def _methods(data, stimulus_set: StimulusSet, where) -> tuple:
    """The study's ``methods``: 2-8 distinct ids, each with images in the set."""
    methods = typed_value(data, "methods", list, where, list(METHODS))
    for m in methods:
        if not isinstance(m, str) or not ID_RE.match(m):
            raise BadInput(f"{where}: 'methods' entry {m!r} must match {ID_PATTERN} "
                           "(a lowercase letter, then up to 31 lowercase letters, digits or _)")
    if REFERENCE in methods:
        raise BadInput(f"{where}: 'methods' lists {REFERENCE!r}: the unmodified face is the "
                       "reference (key 'reference'), not a method")
    if len(set(methods)) != len(methods):
        twice = sorted({m for m in methods if methods.count(m) > 1})
        raise BadInput(f"{where}: 'methods' lists {', '.join(twice)} more than once "
                       "(a second parameter set is a variant: [method.<id>] base = ...)")
    if not MIN_STUDY_METHODS <= len(methods) <= MAX_STUDY_METHODS:
        raise BadInput(f"{where}: 'methods' must have {MIN_STUDY_METHODS} to "
                       f"{MAX_STUDY_METHODS} ids (a ranking page shows them all), "
                       f"got {len(methods)}: {methods}")
    have = set(stimulus_set.methods)
    missing = [m for m in methods if m not in have]
    if missing:
        raise BadInput(f"{where}: 'methods' {', '.join(map(repr, missing))} have no images in "
                       f"{stimulus_set.root} (its manifest has {', '.join(sorted(have))})")
    return tuple(methods)


def _statements(data, where) -> tuple:
    """``[[statements]]``: 0-10 (id, text); the key left out: the paper's three."""
    if "statements" not in data:
        return tuple(STATEMENTS.items())
    items = typed_value(data, "statements", list, where, None)
    if len(items) > MAX_STATEMENTS:
        raise BadInput(f"{where}: 'statements' has {len(items)} entries, at most "
                       f"{MAX_STATEMENTS} are allowed")
    statements = []
    for i, item in enumerate(items):
        w = f"{where} [[statements]] #{i + 1}"
        if not isinstance(item, dict):
            raise BadInput(f"{w}: must be a table with id and text")
        check_keys(item, {"id", "text"}, w)
        sid = typed_value(item, "id", str, w, None)
        if sid is None:
            raise BadInput(f"{w}: 'id' is required")
        if not ID_RE.match(sid):
            raise BadInput(f"{w}: statement id {sid!r} must match {ID_PATTERN} "
                           "(a lowercase letter, then up to 31 lowercase letters, digits or _)")
        if sid == ATTENTION_STATEMENT:
            raise BadInput(f"{w}: statement id {sid!r} is reserved for the instructed-response "
                           "item ([attention])")
        text = typed_value(item, "text", str, w, STATEMENTS.get(sid))
        if text is None or not text.strip():
            raise BadInput(f"{w}: 'text' of statement {sid!r} is required (only the paper's "
                           f"{', '.join(STATEMENTS)} have a default wording)")
        statements.append((sid, text))
    ids = [sid for sid, _ in statements]
    if len(set(ids)) != len(ids):
        twice = sorted({sid for sid in ids if ids.count(sid) > 1})
        raise BadInput(f"{where}: statement id(s) {', '.join(twice)} repeat")
    return tuple(statements)


def _scale(data, where) -> Scale:
    """``[scale] points = K, labels = [...]`` (the two ends, or one per point)."""
    table = data.get("scale", {})
    w = f"{where} [scale]"
    if not isinstance(table, dict):
        raise BadInput(f"{where}: 'scale' must be a table ([scale] points = ..., labels = [...])")
    check_keys(table, {"points", "labels"}, w)
    points = typed_value(table, "points", int, w, DEFAULT_SCALE_POINTS)
    if not MIN_SCALE_POINTS <= points <= MAX_SCALE_POINTS:
        raise BadInput(f"{w}: 'points' must be in {MIN_SCALE_POINTS}..{MAX_SCALE_POINTS}, "
                       f"got {points}")
    if "labels" not in table:
        if points != DEFAULT_SCALE_POINTS:
            raise BadInput(f"{w}: 'labels' is required with points = {points} (the two end "
                           "labels, or one per point): the default labels are for "
                           f"{DEFAULT_SCALE_POINTS} points")
        return Scale()
    labels = typed_value(table, "labels", list, w, None)
    if len(labels) not in (2, points):
        raise BadInput(f"{w}: 'labels' must have 2 (the ends) or {points} (one per point) "
                       f"entries, got {len(labels)}")
    for label in labels:
        if not isinstance(label, str) or not label.strip():
            raise BadInput(f"{w}: 'labels' entries must be non-empty strings, got {label!r}")
    return Scale(points=points, labels=tuple(labels))


def _texts(data, where) -> tuple:
    """``[texts]``: participant-facing texts that replace the computed ones."""
    table = data.get("texts", {})
    w = f"{where} [texts]"
    if not isinstance(table, dict):
        raise BadInput(f"{where}: 'texts' must be a table")
    check_keys(table, TEXT_KEYS, w)
    out = []
    for key in TEXT_KEYS:
        value = typed_value(table, key, str, w, None)
        if value is None:
            continue
        if not value.strip():
            raise BadInput(f"{w}: {key!r} is empty (leave the key out for the default text)")
        rest = value.replace("{n}", "")
        if "{" in rest or "}" in rest:
            raise BadInput(f"{w}: {key!r} may use only the placeholder {{n}} (the number of "
                           f"caricatures), got {value!r}")
        out.append((key, value))
    return tuple(out)


def _choice(data, key, choices, default, where) -> str:
    value = typed_value(data, key, str, where, default)
    if value not in choices:
        raise BadInput(f"{where}: {key} must be one of {', '.join(map(repr, choices))}, "
                       f"got {value!r}")
    return value


def _left_out(stimulus_set: StimulusSet, complete, methods, flagged: str, reference=True):
    """(identity, why) of the complete identities that flagged images keep out of the study."""
    if flagged == FLAGGED_SERVE:
        return
    shown = ((REFERENCE,) if reference else ()) + tuple(methods)
    for ident in complete:
        bad = [m for m in shown if stimulus_set.image(ident, m).flagged]
        if not bad:
            continue
        if flagged == FLAGGED_DROP_IDENTITY:
            yield ident, f"flagged image(s) of {', '.join(bad)}"
        elif REFERENCE in bad:
            yield ident, "its original face is flagged"
        elif len(methods) - len(bad) < MIN_RANKED:
            yield ident, (f"only {len(methods) - len(bad)} unflagged caricature(s) "
                          f"(flagged: {', '.join(bad)}); a ranking needs {MIN_RANKED}")
