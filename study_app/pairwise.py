"""The ``pairwise`` trial type (issue #34): two caricatures of one identity side by
side, the participant picks the better one (2AFC; optionally "no difference").

A study file chooses it for Part 1::

    [part1]
    task = "pairwise"      # "ranking" (the default) or "pairwise"
    design = "random"      # "full", "random" or "asap" (study_app/pairs.py)
    pairs = 40             # answers per participant ("full": every pair, the default)
    no_difference = false  # offer a third answer, "no difference" (off: 2AFC)

The top-level ``reference`` key shows the original face above the pair, as on
a ranking page.  A pairwise Part 1 has no practice trial nor repeated trial.

Storage: a pairwise trial is a row of ``trials`` (kind ``pairwise``) with its
images in ``trial_items`` (position 0 the original face, 1 the left
caricature, 2 the right one), its answer a row of ``answers`` (submission id,
rt) like any other, and the choice a row of ``pairwise_values`` (migration
0005): ``chosen_position`` 1 (left), 2 (right) or 0 (no difference).  Resume,
idempotency, offline submit and blinding are therefore those of ranking
trials.

``full`` and ``random`` designs are planned at enrolment.  ``asap`` trials are
planned empty; a trial's pair is assigned in the write transaction that makes
it the current one (the enrolment, or the answer before it) from the study's
:class:`AsapScheduler`: a batch of pairs (:func:`study_app.pairs.asap_batch`)
recomputed in a background thread from the answers stored in the database
(every server process holds one and rebuilds it from the database on start),
indexed by a per-study counter in the database (``pairwise_slots``), so that
participants served at once, by one server or several, take successive pairs
of the batch.

Left/right: each participant's pairs are oriented so that every method is shown
on the left as often as on the right as far as the pairs allow (a greedy rule:
the method shown on the left less often so far goes left; a tie goes by the
pair's own seeded orientation).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd
from sqlalchemy import text
from threadpoolctl import ThreadpoolController

from caristudy_common.errors import BadInput
from caristudy_common.params import Param
from caristudy_common.tomlfile import check_keys

from . import pairs as pairdesign
from . import raw_sql as sql
from .constants import PAIRWISE
from .db import read_transaction

TASKS = ("ranking", PAIRWISE)
#: ``[part1]`` keys, each declared once.
PART1_PARAMS = (
    Param("task", "ranking", kind=str, choices=TASKS,
          help="Part 1's task: rank all caricatures of a face, or choose the better of two"),
    Param("design", "full", kind=str, choices=tuple(pairdesign.DESIGNS),
          help="how pairs are chosen: " + "; ".join(f"{k}: {v}" for k, v in pairdesign.DESIGNS.items())),
    Param("pairs", None, low=1, high=10000, kind=int,
          help="pairwise answers per participant (full: every pair, the default)"),
    Param("no_difference", False, kind=bool,
          help="offer a third answer, 'no difference' (off: two-alternative forced choice)"),
)
#: chosen_position values
LEFT, RIGHT, NO_DIFFERENCE = 1, 2, 0
#: seconds between two checks for new answers (of other server processes too)
ASAP_POLL_S = 2.0
#: seconds at least between two rebuilds (0.5 s: answer p50 30 ms against 16 ms at
#: 2 s under 200 participants on the 2-core machine; an answer stored here wakes the thread
#: sooner than the poll, never sooner than this)
ASAP_MIN_INTERVAL_S = 2.0
#: pairs of a batch at least (a batch is as long as every pair of every identity)
MIN_BATCH = 64


@dataclass(frozen=True)
class PairwiseTask:
    """``[part1]`` of a pairwise study."""
    design: str
    pairs: int
    no_difference: bool = False

    def to_dict(self) -> dict:
        return {"task": PAIRWISE, "design": self.design, "pairs": self.pairs,
                "no_difference": self.no_difference}


def parse_part1(data: dict, where: str, identities, methods) -> PairwiseTask | None:
    """The study file's ``[part1]`` table: None for a ranking Part 1 (the default)."""
    table = data.get("part1", {})
    w = f"{where} [part1]"
    if not isinstance(table, dict):
        raise BadInput(f"{where}: 'part1' must be a table ([part1] task = \"pairwise\", ...)")
    check_keys(table, {p.name for p in PART1_PARAMS}, w)
    for p in PART1_PARAMS:  # a TOML type error is named before the coercion
        v = table.get(p.name)
        if v is not None and p.kind is not float and not (
                isinstance(v, p.kind) and not (p.kind is int and isinstance(v, bool))):
            raise BadInput(f"{w}: {p.name!r} must be a {p.kind.__name__}, got {v!r}")
    values = {p.name: p.coerce(table.get(p.name, p.default), w) for p in PART1_PARAMS}
    if values["task"] != PAIRWISE:
        extra = sorted(set(table) - {"task"})
        if extra:
            raise BadInput(f"{w}: {', '.join(extra)} apply to task = \"pairwise\" only")
        return None
    total = len(identities) * len(methods) * (len(methods) - 1) // 2
    n = values["pairs"]
    if values["design"] == "full":
        if n is not None and n != total:
            raise BadInput(f"{w}: design = \"full\" asks every pair ({total} = {len(identities)} "
                           f"identities x {len(methods) * (len(methods) - 1) // 2} pairs); "
                           f"'pairs' = {n} contradicts it (leave it out)")
        n = total
    elif n is None:
        raise BadInput(f"{w}: 'pairs' (answers per participant) is required with "
                       f"design = {values['design']!r}")
    elif values["design"] == "random" and n > total:
        raise BadInput(f"{w}: 'pairs' = {n} but there are only {total} distinct pairs "
                       f"({len(identities)} identities x {len(methods)} methods)")
    return PairwiseTask(values["design"], int(n), values["no_difference"])


def check_study_keys(data: dict, where: str) -> None:
    """Keys of the ranking Part 1 that a pairwise one refuses rather than ignores."""
    for key in ("trials", "practice", "practice_identity"):
        if key in data and not (key == "practice" and data[key] is False):
            raise BadInput(f"{where}: {key!r} applies to a ranking Part 1; with [part1] task = "
                           "\"pairwise\" the number of trials is [part1] pairs and there is "
                           "no practice trial")
    att = data.get("attention", {})
    if isinstance(att, dict) and att.get("repeat_trial"):
        raise BadInput(f"{where} [attention]: repeat_trial repeats a ranking trial; a pairwise "
                       "Part 1 has none")


# ------------------------------------------------------------------ plans
def study_pairs(study):
    """The (identity, a, b) a study may show: both images shown, methods in study order."""
    out = []
    for ident in study.identities:
        shown = study.shown_methods(ident)
        out.extend((ident, a, b) for i, a in enumerate(shown) for b in shown[i + 1:])
    return out


class Balance:
    """Greedy left/right balance of one participant's pairs (see the module docstring)."""

    def __init__(self, history=()):
        self.left: dict = {}
        self.right: dict = {}
        for left, right in history:
            self.add(left, right)

    def add(self, left, right):
        self.left[left] = self.left.get(left, 0) + 1
        self.right[right] = self.right.get(right, 0) + 1

    def orient(self, left, right):
        """(left, right) of a pair given in its seeded orientation."""
        def excess(m):
            return self.left.get(m, 0) - self.right.get(m, 0)
        if excess(left) - excess(right) > 0:
            left, right = right, left
        self.add(left, right)
        return left, right


def planned_pairs(study, seq: int, seed: int) -> list:
    """The pairs of participant ``seq`` in order: (identity, left, right), or None
    for an asap trial (assigned when it becomes current)."""
    task = study.pairwise
    if task.design == "asap":
        return [None] * task.pairs
    allowed = set(study_pairs(study))
    if task.design == "full":
        drawn = pairdesign.full_design(study.identities, study.methods, seq, seed)
    else:
        drawn = pairdesign.random_design(study.identities, study.methods, task.pairs, seq, seed)
    drawn = [p for p in drawn if (p.identity, *sorted((p.left, p.right),
                                                       key=study.methods.index)) in allowed]
    balance = Balance()
    return [(p.identity, *balance.orient(p.left, p.right)) for p in drawn]


def trial_items(study, identity, left, right) -> list:
    """[(position, Image)] of a pairwise trial."""
    stim = study.stimuli
    ref = [(0, stim.image(identity, "original"))] if study.reference else []
    return ref + [(LEFT, stim.image(identity, left)), (RIGHT, stim.image(identity, right))]


# ------------------------------------------------------------------ storage
VALUE = sql.RawSql("INSERT INTO pairwise_values (answer_id, chosen_position) VALUES (:a, :v)")
_SLOT_ROW = sql.RawSql("INSERT INTO pairwise_slots (study, next) VALUES (:s, 0) "
                       "ON CONFLICT (study) DO NOTHING")
_SLOT = sql.RawSql("UPDATE pairwise_slots SET next = next + 1 WHERE study = :s RETURNING next")
_ITEM = sql.RawSql("INSERT INTO trial_items (trial_id, position, image_id, identity, method) "
                   "VALUES (:t, :pos, :img, :i, :m)")
_SET_IDENTITY = sql.RawSql("UPDATE trials SET identity = :i WHERE id = :t")
_SEEN = sql.RawSql(
    "SELECT t.identity, l.method, r.method FROM trials t "
    "JOIN trial_items l ON l.trial_id = t.id AND l.position = 1 "
    "JOIN trial_items r ON r.trial_id = t.id AND r.position = 2 "
    "WHERE t.participant_id = :p AND t.kind = 'pairwise'")
#: every stored pairwise answer of a study (what the asap posterior is made of)
ANSWERS = text(
    "SELECT p.public_id AS participant, t.number AS trial, t.identity, l.method AS left_m, "
    "r.method AS right_m, v.chosen_position, a.rt_ms, p.study, p.status, a.id AS answer_id "
    "FROM pairwise_values v JOIN answers a ON a.id = v.answer_id "
    "JOIN trials t ON t.id = a.trial_id JOIN participants p ON p.id = t.participant_id "
    "JOIN trial_items l ON l.trial_id = t.id AND l.position = 1 "
    "JOIN trial_items r ON r.trial_id = t.id AND r.position = 2 ")
#: the games of a study's stored answers, counted: (identity, winner, loser, n)
_GAMES = text(
    "SELECT t.identity, CASE v.chosen_position WHEN 1 THEN l.method ELSE r.method END, "
    "CASE v.chosen_position WHEN 1 THEN r.method ELSE l.method END, count(*) "
    "FROM pairwise_values v JOIN answers a ON a.id = v.answer_id "
    "JOIN trials t ON t.id = a.trial_id JOIN participants p ON p.id = t.participant_id "
    "JOIN trial_items l ON l.trial_id = t.id AND l.position = 1 "
    "JOIN trial_items r ON r.trial_id = t.id AND r.position = 2 "
    "WHERE p.study = :s AND p.status != 'withdrawn' AND NOT p.pilot "
    "AND v.chosen_position IN (1, 2) "
    "GROUP BY 1, 2, 3")
_COUNT = text("SELECT count(*), COALESCE(MAX(v.id), 0) FROM pairwise_values v "
              "JOIN answers a ON a.id = v.answer_id "
              "JOIN participants p ON p.id = a.participant_id WHERE p.study = :s")


def next_slot(conn, slug: str) -> int:
    """The study's next asap slot (0, 1, ...), atomically in ``conn``'s write transaction."""
    _SLOT_ROW.execute(conn, {"s": slug})
    return int(_SLOT.execute(conn, {"s": slug}).fetchone()[0]) - 1


def assign(conn, study, scheduler, participant_id: int, trial_id: int):
    """Give the empty asap trial ``trial_id`` its pair, in ``conn``'s write
    transaction; returns its items ``[(position, Image)]``."""
    seen = [tuple(r) for r in _SEEN.execute(conn, {"p": participant_id}).fetchall()]
    slot = next_slot(conn, study.slug)
    identity, left, right = scheduler.pair(slot, seen)
    items = trial_items(study, identity, left, right)
    _SET_IDENTITY.execute(conn, {"i": identity, "t": trial_id})
    for pos, img in items:
        _ITEM.execute(conn, {"t": trial_id, "pos": pos, "img": img.image_id,
                             "i": img.identity, "m": img.method})
    return items


def fill_layout(layout, trial, items):
    """``layout`` with ``trial``'s images set from ``items`` ``[(position, Image)]``."""
    from .layout import Layout
    items = {pos: img.image_id for pos, img in items}
    new = replace(trial, reference=items.get(0),
                  images=tuple(items[k] for k in sorted(items) if k > 0))
    trials = tuple(new if t.id == trial.id else t for t in layout.trials)
    return Layout(trials=trials, by_id={t.id: t for t in trials})


def answers_frame(conn, keep_sql: str = "", params=None) -> pd.DataFrame:
    """Stored pairwise answers as ``pairwise.csv``'s rows (plus study, status, ...)."""
    rows = conn.execute(text(ANSWERS.text + keep_sql + " ORDER BY p.study, p.seq, t.number"),
                        params or {}).mappings().all()
    out = []
    for r in rows:
        chosen = {LEFT: r["left_m"], RIGHT: r["right_m"]}.get(r["chosen_position"], "")
        out.append({"participant": r["participant"], "trial": r["trial"],
                    "identity": r["identity"], "left": r["left_m"], "right": r["right_m"],
                    "chosen": chosen, "rt_ms": r["rt_ms"],
                    "chosen_position": r["chosen_position"], "study": r["study"],
                    "status": r["status"]})
    cols = ["participant", "trial", "identity", "left", "right", "chosen", "rt_ms",
            "chosen_position", "study", "status"]
    df = pd.DataFrame(out, columns=cols)
    for c in ("trial", "rt_ms", "chosen_position"):
        df[c] = df[c].astype("int64")
    return df


# ------------------------------------------------------------------ asap
class AsapScheduler:
    """The asap batch of one study, rebuilt in the background from the stored answers.

    ``pair(slot, seen)`` serves from the current batch without touching the
    posterior (microseconds); a daemon thread checks the database every
    :data:`ASAP_POLL_S` seconds for new answers (of any server process), or
    sooner when this process stored one, and, when there are, rebuilds the
    posterior from all of them (one grouped query: the cost grows with the
    distinct games, not the answers; ~25 ms for 12 identities x 5 methods
    here) and swaps the batch in, at most once per
    :data:`ASAP_MIN_INTERVAL_S`.  ``close()`` stops the thread.
    """

    def __init__(self, db, study, poll_s: float = ASAP_POLL_S, start: bool = True):
        self.db = db
        self.study = study
        self.poll_s = poll_s
        shown = {m for i in study.identities for m in study.shown_methods(i)}
        self.methods = tuple(m for m in study.methods if m in shown)
        self.allowed = set(study_pairs(study))
        self.size = max(MIN_BATCH, len(self.allowed))
        self.version = None
        self.batch: list = []
        self.rebuilds = 0
        self.last_rebuild_s = 0.0
        self._blas = ThreadpoolController()  # inspects the loaded libraries once
        self._stop = threading.Event()
        self._wake = threading.Event()
        self.rebuild()  # from the database, before the first request
        self._thread = None
        if start:
            self._thread = threading.Thread(target=self._run, name=f"asap-{study.slug}",
                                            daemon=True)
            self._thread.start()

    def _games(self):
        """(version, games): the stored answers as (winner, loser) players of
        :func:`study_app.pairs.ep_solve`, or games None when nothing changed."""
        with read_transaction(self.db) as conn:
            version = tuple(conn.execute(_COUNT, {"s": self.study.slug}).fetchone())
            if version == self.version:
                return version, None
            rows = conn.execute(_GAMES, {"s": self.study.slug}).all()
        ident = {v: i for i, v in enumerate(self.study.identities)}
        meth = {v: m for m, v in enumerate(self.methods)}
        k = len(self.methods)
        pairs_, counts = [], []
        for identity, winner, loser, n in rows:
            if identity in ident and winner in meth and loser in meth:
                base = ident[identity] * k
                pairs_.append((base + meth[winner], base + meth[loser]))
                counts.append(n)
        games = np.repeat(np.array(pairs_, dtype=np.int64).reshape(-1, 2),
                          np.array(counts, dtype=np.int64), axis=0)
        return version, games

    def posterior(self, games) -> "pairdesign.Posterior":
        """The posterior of ``games`` (:meth:`_games`): what
        :func:`study_app.pairs.posterior` gives for the same answers."""
        mean, cov, it = pairdesign.ep_solve(games, len(self.study.identities), len(self.methods))
        return pairdesign.Posterior(tuple(self.study.identities), self.methods, mean, cov,
                                    len(games), it)

    def rebuild(self) -> bool:
        """Rebuild the batch if the stored answers changed; True if it did."""
        t0 = time.perf_counter()
        version, games = self._games()
        if games is None:
            return False
        # one BLAS thread: OpenBLAS's threads on 5 x 5 matrices only spin, and took
        # the request threads' CPU (answer p50 11 ms against 6 ms with one thread)
        with self._blas.limit(limits=1, user_api="blas"):
            post = self.posterior_now = self.posterior(games)
            batch = pairdesign.asap_batch(post, self.size, seed=self.study.seed,
                                          batch=int(version[0]))
        self.batch = [(p.identity, p.left, p.right) for p in batch
                      if (p.identity, *sorted((p.left, p.right), key=self.methods.index))
                      in self.allowed] or self.batch
        self.version = version
        self.rebuilds += 1
        self.last_rebuild_s = time.perf_counter() - t0
        return True

    def notify(self) -> None:
        """An answer was stored: rebuild soon."""
        self._wake.set()

    def _run(self):
        while not self._stop.is_set():
            self._wake.wait(self.poll_s)
            self._wake.clear()
            if self._stop.is_set():
                break
            if self.rebuild() and self._stop.wait(ASAP_MIN_INTERVAL_S):
                break

    def pair(self, slot: int, seen=()):
        """The pair of slot ``slot``: the batch's entry ``slot mod len``, or the next
        one the participant has not seen (of the same unordered pair), oriented to
        balance the participant's left/right positions."""
        batch = self.batch
        done = {(i, frozenset((a, b))) for i, a, b in seen}
        n = len(batch)
        for j in range(n):
            ident, a, b = batch[(slot + j) % n]
            if (ident, frozenset((a, b))) not in done:
                break
        else:
            ident, a, b = batch[slot % n]
        left, right = Balance([(l, r) for _, l, r in seen]).orient(a, b)
        return ident, left, right

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(5)


def start_schedulers(db, studies) -> dict:
    """slug -> a running :class:`AsapScheduler` for every asap study (rebuilt from ``db``)."""
    out = {}
    for study in studies:
        if study.pairwise is not None and study.pairwise.design == "asap":
            out[study.slug] = AsapScheduler(db, study)
    return out
