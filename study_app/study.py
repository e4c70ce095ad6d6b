"""A study definition, read from a TOML file (see examples/study.toml).

Every key is checked: an unknown key or a bad value raises ``BadInput``
naming the file and the key, so that a typo never silently changes the
protocol.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from caristudy_common.errors import BadInput
from caristudy_common.tomlfile import check_keys, read_toml, typed_value

from .constants import (COUNTERBALANCED, FLAGGED_CHOICES, FLAGGED_DROP_IDENTITY, FLAGGED_OMIT,
                        FLAGGED_SERVE, LIKERT_MAX, LIKERT_MIN, METHODS, MIN_RANKED,
                        ORDERINGS, REFERENCE, STATEMENTS)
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
DEFAULT_INSTRUCTED = ("To show that you are reading the statements, please choose "
                      "\u201cDisagree\u201d here.")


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
    #: identities that have every image and may be shown (Part 1 pool, practice spares)
    eligible: tuple = ()
    #: (identity, why) of identities left out because of flagged images
    left_out: tuple = ()
    #: image ids no participant is shown (flagged ones unless ``flagged = "serve"``,
    #: every image of a left-out identity); the image URL refuses them
    hidden: frozenset = frozenset()
    source: str = ""

    @property
    def statement_ids(self) -> list[str]:
        return [s for s, _ in self.statements]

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
             "exclusion", "flagged", "positions", "likert_order", "session_param",
             # owned by `caristudy stimuli build` (stimuli/config.py checks it)
             "build"}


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
    return study_from_dict(data, base=path.resolve().parent, stimuli=stimuli, source=str(path))


def study_from_dict(data: dict, *, base=".", stimuli=None, source="<dict>") -> Study:
    """Build a :class:`Study` from the parsed TOML (see :func:`load_study`)."""
    where = source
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

    methods = tuple(typed_value(data, "methods", list, where, list(METHODS)))
    bad = [m for m in methods if m not in METHODS]
    if bad or len(set(methods)) != len(methods) or len(methods) < 2:
        raise BadInput(f"{where}: 'methods' must be 2 or more distinct ids out of "
                       f"{', '.join(METHODS)}, got {list(methods)}")
    needed = (REFERENCE,) + methods
    complete = stimulus_set.complete_identities(needed)
    flagged = _choice(data, "flagged", FLAGGED_CHOICES, FLAGGED_OMIT, where)
    positions = _choice(data, "positions", ORDERINGS, COUNTERBALANCED, where)
    likert_order = _choice(data, "likert_order", ORDERINGS, COUNTERBALANCED, where)
    left_out = dict(_left_out(stimulus_set, complete, methods, flagged))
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

    consent = data.get("consent", {})
    if not isinstance(consent, dict):
        raise BadInput(f"{where}: [consent] must be a table")
    check_keys(consent, {"text"}, f"{where} [consent]")
    consent_text = typed_value(consent, "text", str, f"{where} [consent]", DEFAULT_CONSENT)

    statements = []
    for i, item in enumerate(typed_value(data, "statements", list, where, [])):
        w = f"{where} [[statements]] #{i + 1}"
        if not isinstance(item, dict):
            raise BadInput(f"{w}: must be a table with id and text")
        check_keys(item, {"id", "text"}, w)
        sid = typed_value(item, "id", str, w, None)
        if sid not in STATEMENTS:
            raise BadInput(f"{w}: statement id {sid!r} is not one of {', '.join(STATEMENTS)}")
        statements.append((sid, typed_value(item, "text", str, w, STATEMENTS[sid])))
    if not statements:
        statements = list(STATEMENTS.items())
    if len({s for s, _ in statements}) != len(statements):
        raise BadInput(f"{where}: statement ids repeat")

    att = data.get("attention", {})
    check_keys(att, {"instructed_item", "instructed_text", "instructed_answer",
                      "repeat_trial"}, f"{where} [attention]")
    w = f"{where} [attention]"
    attention = Attention(
        instructed_item=typed_value(att, "instructed_item", bool, w, False),
        instructed_text=typed_value(att, "instructed_text", str, w, DEFAULT_INSTRUCTED),
        instructed_answer=typed_value(att, "instructed_answer", int, w, 2),
        repeat_trial=typed_value(att, "repeat_trial", bool, w, False))
    if not LIKERT_MIN <= attention.instructed_answer <= LIKERT_MAX:
        raise BadInput(f"{w}: instructed_answer must be in {LIKERT_MIN}..{LIKERT_MAX}")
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
        consent=consent_text, debrief=typed_value(data, "debrief", str, where, DEFAULT_DEBRIEF),
        methods=methods, trials=trials, identities=tuple(pool),
        statements=tuple(statements),
        demographics=typed_value(data, "demographics", bool, where, True),
        practice=typed_value(data, "practice", bool, where, True),
        practice_identity=practice_identity, seed=seed, repeat_visits=repeat_visits,
        session_param=typed_value(data, "session_param", str, where, ""),
        completion_code=typed_value(data, "completion_code", str, where, ""),
        redirect_url=redirect, attention=attention, exclusion=exclusion,
        flagged=flagged, positions=positions, likert_order=likert_order,
        eligible=tuple(eligible), left_out=tuple(left_out.items()), hidden=hidden,
        source=source)


def _choice(data, key, choices, default, where) -> str:
    value = typed_value(data, key, str, where, default)
    if value not in choices:
        raise BadInput(f"{where}: {key} must be one of {', '.join(map(repr, choices))}, "
                       f"got {value!r}")
    return value


def _left_out(stimulus_set: StimulusSet, complete, methods, flagged: str):
    """(identity, why) of the complete identities that flagged images keep out of the study."""
    if flagged == FLAGGED_SERVE:
        return
    for ident in complete:
        bad = [m for m in (REFERENCE, *methods) if stimulus_set.image(ident, m).flagged]
        if not bad:
            continue
        if flagged == FLAGGED_DROP_IDENTITY:
            yield ident, f"flagged image(s) of {', '.join(bad)}"
        elif REFERENCE in bad:
            yield ident, "its original face is flagged"
        elif len(methods) - len(bad) < MIN_RANKED:
            yield ident, (f"only {len(methods) - len(bad)} unflagged caricature(s) "
                          f"(flagged: {', '.join(bad)}); a ranking needs {MIN_RANKED}")
