"""A study definition, read from a TOML file (see examples/study.toml).

Every key is checked: an unknown key or a bad value raises ``BadInput``
naming the file and the key, so that a typo never silently changes the
protocol.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

from caristudy_common.contract import (DEFAULT_SCALE_LABELS, ID_PATTERN, ID_RE, MAX_SCALE_POINTS,
                                       MAX_STATEMENTS, MAX_STUDY_METHODS, MIN_SCALE_POINTS,
                                       MIN_STUDY_METHODS)
from caristudy_common.errors import BadInput
from caristudy_common.params import Param, read_table, read_value
from caristudy_common.tomlfile import read_toml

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
    "{task} computer-generated caricatures of faces{rate}. Your answers are stored "
    "anonymously and used for research only. Taking part is voluntary and you can "
    "stop at any time without giving a reason.")
DEFAULT_DEBRIEF_OWN = (
    "The caricatures you saw were made by {n} computer methods from 3D face models. Your "
    "{answers}{rate} help us find out which automatic methods people prefer and why. "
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
class Condition:
    """One between-subject condition: its name, what it overrides (as the
    study file gives it) and the study as its participants take it."""

    name: str
    study: "Study"
    overrides: tuple = ()
    description: str = ""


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
    #: places (completed plus in progress within the time-out); None: no cap
    max_participants: int | None = None
    #: minutes without an answer after which a session times out; None: never
    session_timeout_min: float | None = None
    #: where the "this study is full" page sends a recruited participant back
    full_redirect_url: str = ""
    #: the design version the study file asks for (None: the recorded one)
    version: int | None = None
    #: the between-subject conditions (``[[conditions]]``), each a view of the study
    conditions: tuple = ()
    #: the condition's name when this Study is one condition's view
    condition: str | None = None
    #: the scope of the images' URL names ("": the slug); a condition with a
    #: stimulus folder of its own has its own
    image_scope: str = ""
    #: Part 1 as pairwise comparisons ([part1] task = "pairwise"): a
    #: study_app.pairwise.PairwiseTask; None: ranking trials
    pairwise: object = None

    @property
    def views(self) -> tuple:
        """The study and each condition's view of it."""
        return (self,) + tuple(c.study for c in self.conditions)

    def for_condition(self, name: str | None) -> "Study":
        """The study as a participant of condition ``name`` takes it (None: the study)."""
        if name is None or not self.conditions:
            return self
        for cond in self.conditions:
            if cond.name == name:
                return cond.study
        raise KeyError(f"study {self.slug!r} has no condition {name!r}")

    @property
    def condition_names(self) -> list[str]:
        return [c.name for c in self.conditions]

    def design_parts(self) -> dict:
        """What makes the design (a changed one needs a new version), by part;
        :meth:`text_parts` are the texts, which may change within a version."""
        def manifest(study):
            path = study.stimuli.root / "manifest.csv"
            data = path.read_bytes() if path.is_file() else b""
            return "sha256:" + hashlib.sha256(data).hexdigest()

        return {
            "methods": [self.stimuli.method_entry(m) for m in self.methods],
            "stimuli": manifest(self),
            "trials": self.trials, "identities": list(self.identities),
            "reference": self.reference, "practice": self.practice,
            "practice_identity": self.practice_identity, "demographics": self.demographics,
            "statements": [list(s) for s in self.statements], "scale": self.scale.to_dict(),
            "positions": self.positions, "likert_order": self.likert_order,
            "flagged": self.flagged, "seed": self.seed,
            "attention": [self.attention.instructed_item, self.attention.instructed_answer,
                          self.attention.repeat_trial],
            "conditions": [{"name": c.name, "methods": list(c.study.methods),
                            "stimuli": manifest(c.study)} for c in self.conditions],
            # only where there is one, so that a ranking study's digest stays what it was
            **({"part1": self.pairwise.to_dict()} if self.pairwise else {}),
        }

    def text_parts(self) -> dict:
        return {"title": self.title, "description": self.description,
                "consent": self.consent, "debrief": self.debrief, "texts": dict(self.texts),
                "instructed_text": self.attention.instructed_text}

    def conditions_entry(self) -> list[dict]:
        """The data package's ``conditions``: name, description, methods (ids;
        ``method_entries`` their methods.json entries), the stimulus folder
        and the overrides as the study file gives them."""
        return [{"name": c.name, "description": c.description,
                 "methods": list(c.study.methods),
                 "method_entries": [c.study.stimuli.method_entry(m) for m in c.study.methods],
                 "stimuli": str(c.study.stimuli.root),
                 "overrides": {k: v for k, v in c.overrides}} for c in self.conditions]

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
                **({"conditions": self.conditions_entry()} if self.conditions else {}),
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


#: The study file's top-level keys with a value of their own, one row each
#: (type, default, range or choices, help); a default of None is "not set"
#: (the key is required, or its default depends on other keys: see
#: :func:`study_from_dict`).  Tables ([consent], [attention], ...) have rows
#: of their own below; ``[[statements]]`` and ``[[conditions]]`` are lists of tables.
STUDY_KEYS = (
    Param("slug", "study", kind=str,
          help="the study's name in its URL /s/<slug>/: 1-40 lowercase letters, digits or -"),
    Param("title", None, kind=str, help="the study's title on every page (required)"),
    Param("description", "", kind=str, help="a line under the title on the first page"),
    Param("stimuli", None, kind=str,
          help="the stimulus folder (required; a relative path is read from the study file's "
               "folder)"),
    Param("methods", None, kind=list,
          help="the method ids a ranking page shows (2-8; default the paper's five)"),
    Param("trials", None, kind=int,
          help="ranking trials per participant (default: every identity with all images)"),
    Param("identities", (), kind=list,
          help="the identities Part 1 draws from (default: every one with all images)"),
    Param("demographics", True, kind=bool, help="ask age and gender (both optional) first"),
    Param("practice", True, kind=bool, help="a practice ranking before Part 1"),
    Param("practice_identity", None, kind=str,
          help="the identity of the practice page (default: a spare one)"),
    Param("seed", 0, kind=int, low=0, help="seed of every participant's randomization"),
    Param("repeat_visits", "resume", kind=str, choices=REPEAT_VISITS,
          help="a recruiter id seen before: resume its session, or refuse a second one"),
    Param("session_param", "", kind=str,
          help="link parameter carrying the recruiter's per-session value (default: "
               "SESSION_ID with PROLIFIC_PID, assignmentId with workerId)"),
    Param("completion_code", "", kind=str,
          help="one completion code for everyone (default: a random one each)"),
    Param("redirect_url", "", kind=str,
          help="where the debrief page sends participants ({code}: their completion code)"),
    Param("debrief", None, kind=str, help="the debrief page's text (default: computed)"),
    Param("flagged", FLAGGED_OMIT, kind=str, choices=FLAGGED_CHOICES,
          help="what to do with images the build flagged"),
    Param("positions", COUNTERBALANCED, kind=str, choices=ORDERINGS,
          help="positions of the caricatures on a ranking page"),
    Param("likert_order", COUNTERBALANCED, kind=str, choices=ORDERINGS,
          help="order of the methods in Part 2"),
    Param("reference", True, kind=bool, help="ranking pages show the original face"),
    Param("max_participants", None, kind=int, low=1,
          help="places: completed participants plus those in progress (within "
               "session_timeout_min); later arrivals see the 'this study is full' page "
               "(default: no cap)"),
    Param("session_timeout_min", None, kind=float, low=1,
          help="minutes without an answer after which a session times out (status "
               "timed_out) and frees its place (default: sessions never time out)"),
    Param("full_redirect_url", "", kind=str,
          help="where the 'this study is full' page sends recruited participants back "
               "(e.g. Prolific's return link; {code} is not filled in)"),
    Param("version", None, kind=int, low=1,
          help="the design version participants get (default: the recorded one; a "
               "changed design needs a new version, or `caristudy serve --new-version`)"),
)
STUDY_ROW = {p.name: p for p in STUDY_KEYS}
STATEMENT_KEYS = (Param("id", None, kind=str, help="the statement's id (required)"),
                  Param("text", None, kind=str,
                        help="its wording (default: the paper's, for its three ids)"))
#: tables and lists of tables that code below reads; ``build`` and ``method``
#: belong to `caristudy stimuli build` (stimuli/config.py checks them)
_TABLE_KEYS = ("consent", "statements", "attention", "exclusion", "scale", "texts",
               "conditions", "part1", "build", "method")
CONSENT_KEYS = (Param("text", None, kind=str, help="the consent text (default: computed)"),)
ATTENTION_KEYS = (
    Param("instructed_item", False, kind=bool,
          help="an instructed-response item on one Likert page"),
    Param("instructed_text", None, kind=str,
          help="its wording (default: asks for the instructed_answer's label)"),
    Param("instructed_answer", 2, kind=int, help="the point it asks for (on the [scale])"),
    Param("repeat_trial", False, kind=bool, help="one ranking trial repeated later (test-retest)"),
)
EXCLUSION_KEYS = (
    Param("attention_failed", True, kind=bool, help="exclude who fails the instructed item"),
    Param("min_retest_tau", None, kind=float, low=-1, high=1,
          help="exclude below this Kendall tau of the repeated trial"),
    Param("speeder_median_rt_ms", None, kind=int, low=0,
          help="exclude below this median ranking time"),
    Param("straightlining", False, kind=bool, help="exclude one answer on every Likert page"),
)
SCALE_KEYS = (
    Param("points", DEFAULT_SCALE_POINTS, kind=int, low=MIN_SCALE_POINTS, high=MAX_SCALE_POINTS,
          help="answers 1..points"),
    Param("labels", None, kind=list, help="the two end labels, or one per point"),
)
TEXT_ROWS = tuple(Param(key, None, kind=str, help="replaces the page's computed text ({n}: "
                        "the number of caricatures)") for key in TEXT_KEYS)
#: ``[[conditions]]``: what one between-subject condition overrides.  Render
#: style and method parameters come with a stimulus folder built for the condition.
CONDITION_KEYS = (
    Param("name", None, kind=str, help="the condition's name (an id; required)"),
    Param("methods", None, kind=list, help="the condition's methods (default: the study's)"),
    Param("stimuli", None, kind=str,
          help="the condition's stimulus folder, e.g. built with another render style or "
               "other method parameters (default: the study's)"),
    Param("description", "", kind=str, help="what the condition is (admin, data package)"),
)
#: condition keys that change what participants see (the rest describe it)
CONDITION_OVERRIDES = ("methods", "stimuli")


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


def _stimulus_folder(folder, base, stimuli):
    """The stimulus set of ``folder`` (the file's key) or ``stimuli`` (the
    command line's, which wins; relative to the working folder)."""
    folder = Path(stimuli if stimuli is not None else folder).expanduser()
    if not folder.is_absolute():
        folder = Path(base) / folder if stimuli is None else Path.cwd() / folder
    return load_stimulus_set(folder)


def study_from_dict(data: dict, *, base=".", stimuli=None, source="<dict>",
                    digest: str | None = None) -> Study:
    """Build a :class:`Study` from the parsed TOML (see :func:`load_study`).

    The keys are the rows of :data:`STUDY_KEYS` (and of the tables' rows);
    what is written here are the checks across keys.  ``digest``: the study
    file's (``sha256:<hex>`` of its bytes); default the sha256 of ``data``
    as canonical JSON (a study made in code has no file).
    """
    where = source
    if digest is None:
        digest = "sha256:" + hashlib.sha256(json.dumps(
            data, sort_keys=True, default=str).encode()).hexdigest()
    if not isinstance(data, dict):
        raise BadInput(f"{where}: must be a table")
    top = read_table(STUDY_KEYS, data, where, also=_TABLE_KEYS)
    slug, title = top["slug"], top["title"]
    _check_top_keys(top, where, stimuli)
    stimulus_set = _stimulus_folder(top["stimuli"], base, stimuli)

    methods = _methods(data, stimulus_set, where)
    reference, flagged = top["reference"], top["flagged"]
    needed, complete, left_out, eligible, hidden, pool, trials = _identities(
        top, stimulus_set, methods, where)

    pairwise = parse_part1(data, where, pool, methods)
    if pairwise is not None:
        check_study_keys(data, where)
    statements = _statements(data, where)
    scale = _scale(data, where)
    texts = _texts(data, where)
    consent = read_table(CONSENT_KEYS, data.get("consent", {}), f"{where} [consent]")
    consent_text, debrief = _consent_and_debrief(consent["text"], top["debrief"], methods,
                                                 statements, pairwise)
    attention = _attention(data, where, scale, statements, trials)
    exclusion = Exclusion(**read_table(EXCLUSION_KEYS, data.get("exclusion", {}),
                                       f"{where} [exclusion]"))

    practice_identity = _practice_identity(top, needed, complete, left_out, where)
    _check_redirects(top, where)
    study = Study(
        slug=slug, title=title, stimuli=stimulus_set, description=top["description"],
        consent=consent_text, debrief=debrief,
        methods=methods, trials=trials, identities=tuple(pool),
        statements=tuple(statements), demographics=top["demographics"],
        practice=top["practice"] and pairwise is None,  # a pairwise Part 1 has no practice
        practice_identity=practice_identity, seed=top["seed"],
        repeat_visits=top["repeat_visits"], session_param=top["session_param"],
        completion_code=top["completion_code"], redirect_url=top["redirect_url"],
        attention=attention, exclusion=exclusion,
        flagged=flagged, positions=top["positions"], likert_order=top["likert_order"],
        reference=reference, scale=scale, texts=texts, digest=digest,
        eligible=tuple(eligible), left_out=tuple(left_out.items()), hidden=hidden,
        source=source, max_participants=top["max_participants"],
        session_timeout_min=top["session_timeout_min"],
        full_redirect_url=top["full_redirect_url"], version=top["version"], pairwise=pairwise)
    if "conditions" in data:
        study = replace(study, conditions=_conditions(data, study, base=base, stimuli=stimuli,
                                                      where=where, digest=digest))
    return study


def _check_top_keys(top: dict, where: str, stimuli) -> None:
    """Check the top-level ``slug``, ``title`` and ``stimuli`` (the latter
    only when the command line gives no ``stimuli`` folder)."""
    slug = top["slug"]
    if not SLUG_RE.match(slug):
        raise BadInput(f"{where}: slug {slug!r} must be 1-40 lowercase letters, digits or -")
    if not top["title"]:
        raise BadInput(f"{where}: 'title' is required")
    if stimuli is None and top["stimuli"] is None:
        raise BadInput(f"{where}: 'stimuli' (the stimulus folder) is required")


def _consent_and_debrief(consent_text, debrief, methods: tuple, statements, pairwise):
    """The consent and debrief texts: the file's, else the defaults (the
    paper's wording for the paper's design, else one naming what this study asks)."""
    paper_texts = (methods == METHODS and pairwise is None
                   and tuple(sid for sid, _ in statements) == tuple(STATEMENTS))
    if consent_text is None:
        consent_text = DEFAULT_CONSENT if paper_texts else DEFAULT_CONSENT_OWN.format(
            rate=" and rate them" if statements else "",
            task="rank" if pairwise is None else "compare pairs of")
    if debrief is None:
        debrief = DEFAULT_DEBRIEF if paper_texts else DEFAULT_DEBRIEF_OWN.format(
            n=len(methods), rate=" and ratings" if statements else "",
            answers="rankings" if pairwise is None else "choices")
    return consent_text, debrief


def _practice_identity(top: dict, needed: tuple, complete, left_out: dict, where: str):
    """The study's ``practice_identity`` (None: the default), checked to have
    every ``needed`` image and not to be left out by ``flagged``."""
    practice_identity = top["practice_identity"] or None
    if practice_identity is not None and practice_identity not in complete:
        raise BadInput(f"{where}: practice_identity {practice_identity!r} lacks images "
                       f"for some of {', '.join(needed)}")
    if practice_identity in left_out:
        raise BadInput(f"{where}: practice_identity {practice_identity!r} is left out with "
                       f"flagged = {top['flagged']!r}: {left_out[practice_identity]}")
    return practice_identity


def _check_redirects(top: dict, where: str) -> None:
    """Check that the redirect addresses, when given, are web addresses."""
    for key in ("redirect_url", "full_redirect_url"):
        if top[key] and not top[key].startswith(("https://", "http://")):
            raise BadInput(f"{where}: {key} {top[key]!r} must start with https://")


def _identities(top: dict, stimulus_set: StimulusSet, methods: tuple, where: str):
    """The identities a study may show and how many trials it has: (needed
    methods, complete identities, left-out {identity: why}, eligible ones,
    hidden image ids, the Part 1 pool, trials), checked against
    ``identities``, ``trials`` and ``flagged``."""
    reference, flagged = top["reference"], top["flagged"]
    needed = ((REFERENCE,) if reference else ()) + methods
    complete = stimulus_set.complete_identities(needed)
    left_out = dict(_left_out(stimulus_set, complete, methods, flagged, reference))
    eligible = [i for i in complete if i not in left_out]
    hidden = frozenset() if flagged == FLAGGED_SERVE else frozenset(
        img.image_id for img in stimulus_set.images.values()
        if img.flagged or img.identity in left_out)
    identities = tuple(top["identities"])
    for ident in identities:
        if ident not in complete:
            raise BadInput(f"{where}: identity {ident!r} lacks images for some of "
                           f"{', '.join(needed)} in {stimulus_set.root}")
        if ident in left_out:
            raise BadInput(f"{where}: identity {ident!r} is left out with "
                           f"flagged = {flagged!r}: {left_out[ident]}")
    pool = list(identities) or eligible
    trials = len(pool) if top["trials"] is None else top["trials"]
    if not 1 <= trials <= len(pool):
        dropped = (f" ({len(left_out)} more left out for flagged images, flagged = {flagged!r})"
                   if left_out else "")
        raise BadInput(f"{where}: 'trials' is {trials} but {len(pool)} identities have "
                       f"images for all of {', '.join(needed)} in {stimulus_set.root}"
                       f"{dropped}")
    return needed, complete, left_out, eligible, hidden, pool, trials


def _attention(data, where, scale, statements, trials) -> Attention:
    """``[attention]``, checked against the scale, the statements and the trials."""
    w = f"{where} [attention]"
    att = read_table(ATTENTION_KEYS, data.get("attention", {}), w)
    answer = att["instructed_answer"]
    if not scale.min <= answer <= scale.max:
        raise BadInput(f"{w}: instructed_answer must be in {scale.min}..{scale.max} "
                       f"(the [scale] has {scale.points} points), got {answer}")
    if att["instructed_text"] is None:
        att["instructed_text"] = DEFAULT_INSTRUCTED_TEMPLATE.format(
            label=scale.point_labels[answer - 1])
    attention = Attention(**att)
    if attention.instructed_item and not statements:
        raise BadInput(f"{w}: instructed_item needs a Likert part, but 'statements' is empty")
    if attention.repeat_trial and trials < 2:
        raise BadInput(f"{w}: repeat_trial needs at least 2 trials")
    return attention


def _conditions(data, study: Study, *, base, stimuli, where, digest) -> tuple:
    """``[[conditions]]``: two or more, each the study with its overrides
    (built and checked as a study of its own, its errors naming the condition)."""
    items = data["conditions"]
    if not isinstance(items, list) or not all(isinstance(i, dict) for i in items):
        raise BadInput(f"{where}: 'conditions' must be a list of tables ([[conditions]] "
                       "name = ...)")
    if len(items) < 2:
        raise BadInput(f"{where}: [[conditions]] needs at least 2 conditions, got {len(items)} "
                       "(leave the key out for a study without conditions)")
    out, names = [], []
    for i, item in enumerate(items):
        w = f"{where} [[conditions]] #{i + 1}"
        cond = read_table(CONDITION_KEYS, item, w)
        name = _entry_id(cond, "name", "condition name", w, taken=names)
        names.append(name)
        overrides = {k: cond[k] for k in CONDITION_OVERRIDES if cond[k] is not None}
        sub = {k: v for k, v in data.items() if k != "conditions"} | overrides
        view = study_from_dict(sub, base=base, source=f"{where} [[conditions]] {name!r}",
                               stimuli=None if "stimuli" in overrides else stimuli,
                               digest=digest)
        out.append(Condition(name=name, description=cond["description"],
                             overrides=tuple(sorted(overrides.items())),
                             study=replace(view, condition=name, source=study.source,
                                           image_scope=(f"{study.slug}/{name}"
                                                        if "stimuli" in overrides else ""))))
    return tuple(out)


def _entry_id(row: dict, key: str, what: str, w: str, *, taken=()) -> str:
    """The id under ``key`` of one ``[[conditions]]`` or ``[[statements]]``
    entry ``row`` (read at ``w``), checked: given, an id, not one of ``taken``.

    ``what`` names the value in the messages ("condition name", "statement id").
    """
    value = row[key]
    if value is None:
        raise BadInput(f"{w}: {key!r} is required")
    if not ID_RE.match(value):
        raise BadInput(f"{w}: {what} {value!r} must match {ID_PATTERN} "
                       "(a lowercase letter, then up to 31 lowercase letters, digits or _)")
    if value in taken:
        raise BadInput(f"{w}: {what} {value!r} repeats")
    return value


def _methods(data, stimulus_set: StimulusSet, where) -> tuple:
    """The study's ``methods``: 2-8 distinct ids, each with images in the set."""
    methods = read_value(STUDY_ROW["methods"], data, where)
    if methods is None:
        methods = list(METHODS)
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
    items = read_value(Param("statements", None, kind=list), data, where)
    if len(items) > MAX_STATEMENTS:
        raise BadInput(f"{where}: 'statements' has {len(items)} entries, at most "
                       f"{MAX_STATEMENTS} are allowed")
    statements = []
    for i, item in enumerate(items):
        w = f"{where} [[statements]] #{i + 1}"
        if not isinstance(item, dict):
            raise BadInput(f"{w}: must be a table with id and text")
        row = read_table(STATEMENT_KEYS, item, w)
        sid = _entry_id(row, "id", "statement id", w)
        if sid == ATTENTION_STATEMENT:
            raise BadInput(f"{w}: statement id {sid!r} is reserved for the instructed-response "
                           "item ([attention])")
        text = STATEMENTS.get(sid) if row["text"] is None else row["text"]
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
    row = read_table(SCALE_KEYS, table, w)
    points = row["points"]
    if "labels" not in table:
        if points != DEFAULT_SCALE_POINTS:
            raise BadInput(f"{w}: 'labels' is required with points = {points} (the two end "
                           "labels, or one per point): the default labels are for "
                           f"{DEFAULT_SCALE_POINTS} points")
        return Scale()
    labels = row["labels"]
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
    values = read_table(TEXT_ROWS, table, w)
    out = []
    for key in TEXT_KEYS:
        value = values[key]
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
