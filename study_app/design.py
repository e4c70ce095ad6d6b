"""Per-participant randomization of the protocol (server-side, seeded, stored).

A participant's plan is a pure function of the study and the participant's
sequence number ``seq`` in that study:

* the identity order of Part 1 is a seeded permutation;
* the positions of the caricatures follow a balanced Latin square (Williams
  design) over methods x positions: ranking trial ``t`` of participant ``seq``
  uses row ``(seq + t) mod R`` of the square, with the square's symbols mapped
  to methods by a seeded permutation.  Over any ``R`` consecutive trials each
  method sits at each position equally often, and each ordered pair of methods
  is neighbours equally often, within a participant and therefore across them;
* the method order of Part 2 is a row of the Williams square over the
  methods (fixed symbol mapping): row ``seq mod R``, or with the server's
  blinding key a keyed permutation of the rows within each block of ``R``
  participants, so that orders are balanced across participants; the 12
  images of a Likert page are in a seeded random order;
* the optional repeated trial (test-retest) repeats one of the first half of
  the trials later in Part 1 with another row of the square; the optional
  instructed-response item goes on one seeded Likert page.

Any number of methods works (2-8 a study: :data:`MAX_STUDY_METHODS`): the
squares are of the study's order; with ``reference = false`` the ranking
pages have no position 0 (the original face), and with ``statements = []``
there is no Part 2.

With ``positions = "random"`` each ranking trial (practice and repeat
included) instead shows the methods in a seeded random order, drawn
independently per trial, and with ``likert_order = "random"`` the Part 2
method order is a seeded random permutation (the paper's protocol).  These
draws come from streams of their own, so the identity order, the Likert image
order and the attention draws are the same in either setting.

Images the study hides (flagged ones, see :attr:`Study.hidden`) are left out
after the order is chosen: a trial keeps the square's (or the random) order
of the methods it shows, at positions 1..k, and a Likert page shows only the
method's shown caricatures (a page with none is left out).
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np

from .blinding import keyed_int
from .constants import LIKERT, PRACTICE, RANDOM, RANKING, REFERENCE, REPEAT
from .study import Study


@dataclass
class TrialPlan:
    kind: str
    number: int
    identity: str | None = None
    method: str | None = None
    items: list = field(default_factory=list)  # [(position, Image)], 0 = reference
    repeat_of: int | None = None  # idx of the repeated trial
    attention: bool = False


@dataclass
class Plan:
    seed: int
    latin_row: int
    trials: list


def williams_square(n: int) -> list[list[int]]:
    """Balanced Latin square of order ``n`` (Williams 1949).

    ``n`` rows when ``n`` is even, ``2n`` (the rows and their reverses) when odd.
    Every symbol appears once per row and equally often in every column, and
    every ordered pair of distinct symbols is adjacent equally often.
    """
    if n < 1:
        raise ValueError(f"order of a Latin square must be >= 1, got {n}")
    first, lo, hi = [0], 1, n - 1
    while len(first) < n:
        first.append(lo)
        lo += 1
        if len(first) < n:
            first.append(hi)
            hi -= 1
    rows = [[(s + r) % n for s in first] for r in range(n)]
    if n % 2:
        rows += [row[::-1] for row in rows]
    return rows


def participant_seed(study: Study, seq: int, key: bytes | None = None) -> int:
    """A 63-bit seed from the study's seed, its slug, the participant number and
    the server's blinding key (:mod:`study_app.blinding`).

    ``key`` None: the seed follows from the study file alone (the design's
    own tests); the server always passes its key, so that a participant who
    knows the study file and its number still cannot compute its plan."""
    entropy = [study.seed, zlib.crc32(study.slug.encode()), seq]
    if key is not None:
        entropy.append(keyed_int(key, "seed", study.slug, seq))
    ss = np.random.SeedSequence(entropy)
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def likert_row(study: Study, seq: int, n_rows: int, key: bytes | None = None) -> int:
    """The row of the Part 2 Williams square of participant ``seq``: ``seq mod
    n_rows`` without a key; with one, row ``perm_b[seq mod n_rows]`` where
    ``perm_b`` is a keyed permutation of the rows for the block ``b = seq //
    n_rows``, so every block of ``n_rows`` consecutive participants still uses
    every row once (the balance) but nobody can tell which row is whose."""
    if key is None:
        return seq % n_rows
    block_rng = np.random.default_rng(keyed_int(key, "likert-order", study.slug, seq // n_rows))
    return int(block_rng.permutation(n_rows)[seq % n_rows])


#: Sub-streams of a participant's seed for the "random" orderings (kept apart
#: from the main stream so that switching them leaves every other draw alone).
POSITIONS_STREAM, LIKERT_ORDER_STREAM = 1, 2


def plan_participant(study: Study, seq: int, key: bytes | None = None) -> Plan:
    """The full trial sequence of participant number ``seq`` (0-based) of ``study``;
    ``key``: the server's blinding key (see :func:`participant_seed`)."""
    seed = participant_seed(study, seq, key)
    rng = np.random.default_rng(seed)
    methods = list(study.methods)
    square = williams_square(len(methods))
    latin_row = seq % len(square)
    # the draws from rng come in this order (the plan of a seed must never change):
    # symbol mapping, identities, Part 1 (practice, repeat), then Part 2
    symbol_to_method = [methods[i] for i in rng.permutation(len(methods))]
    chosen = [study.identities[i] for i in rng.permutation(len(study.identities))][:study.trials]
    ranking_items = _ranker(study, square, symbol_to_method,
                            np.random.default_rng([seed, POSITIONS_STREAM]))
    trials = _part1_trials(study, seq, seed, rng, chosen, ranking_items, latin_row, len(square))
    if study.has_likert:  # statements = []: no Part 2
        trials += _likert_trials(study, seq, key, seed, rng, chosen)
    return Plan(seed=seed, latin_row=latin_row, trials=trials)


def _ranker(study: Study, square: list, symbol_to_method: list, positions_rng):
    """``ranking_items(identity, row)``: the [(position, Image)] of a ranking
    trial of ``identity`` in ``row`` of ``square`` (or, with ``positions =
    "random"``, in an order drawn from ``positions_rng``, one draw a call)."""
    methods = list(study.methods)
    stim = study.stimuli

    def ranking_items(identity: str, row: int) -> list:
        if study.positions == RANDOM:
            order = [methods[i] for i in positions_rng.permutation(len(methods))]
        else:
            order = [symbol_to_method[symbol] for symbol in square[row % len(square)]]
        order = [m for m in order if study.shown(identity, m)]
        reference = [(0, stim.image(identity, REFERENCE))] if study.reference else []
        return reference + [
            (pos, stim.image(identity, m)) for pos, m in enumerate(order, start=1)]

    return ranking_items


def _part1_trials(study: Study, seq: int, seed: int, rng, chosen: list, ranking_items,
                  latin_row: int, n_rows: int) -> list[TrialPlan]:
    """Part 1: the practice trial, the ranking (or pairwise) trials of the
    ``chosen`` identities and the repeated trial, as the study has them;
    ``n_rows``: the rows of the positions square."""
    trials: list[TrialPlan] = []
    if study.practice:
        ident = study.practice_identity
        if ident is None:
            spare = [i for i in study.eligible if i not in chosen]
            ident = spare[rng.integers(len(spare))] if spare else chosen[rng.integers(len(chosen))]
        trials.append(TrialPlan(PRACTICE, 0, ident, None,
                                ranking_items(ident, int(rng.integers(n_rows)))))
    if study.pairwise is not None:  # [part1] task = "pairwise" (study_app/pairwise.py)
        from .pairwise import PAIRWISE, planned_pairs, trial_items
        for t, pair in enumerate(planned_pairs(study, seq, seed)):
            trials.append(TrialPlan(PAIRWISE, t + 1, pair[0] if pair else None, None,
                                    trial_items(study, *pair) if pair else []))
    first_ranking = len(trials)
    for t, ident in enumerate(chosen if study.pairwise is None else ()):
        trials.append(TrialPlan(RANKING, t + 1, ident, None, ranking_items(ident, latin_row + t)))
    if study.attention.repeat_trial:
        n = len(chosen)
        source = int(rng.integers(0, max(1, n // 2)))
        # at least two trials between the two presentations
        after = int(rng.integers(min(n, max(source + 3, n // 2)), n + 1))
        trials.insert(first_ranking + after, TrialPlan(
            REPEAT, n + 1, chosen[source], None,
            ranking_items(chosen[source], latin_row + n + n_rows // 2),
            repeat_of=first_ranking + source))
    return trials


def _likert_trials(study: Study, seq: int, key: bytes | None, seed: int, rng,
                   chosen: list) -> list[TrialPlan]:
    """Part 2: one Likert page per method showing its caricatures of the
    ``chosen`` identities (a page with none shown is left out), one of them
    with the instructed-response item when the study has it."""
    methods = list(study.methods)
    if study.likert_order == RANDOM:
        page_order = np.random.default_rng([seed, LIKERT_ORDER_STREAM]).permutation(len(methods))
    else:
        order_square = williams_square(len(methods))
        page_order = order_square[likert_row(study, seq, len(order_square), key)]
    attention_page = int(rng.integers(len(methods))) if study.attention.instructed_item else -1
    pages = []
    for page, symbol in enumerate(page_order):
        method = methods[int(symbol)]
        idents = [chosen[i] for i in rng.permutation(len(chosen))]
        pages.append((page, method, [i for i in idents if study.shown(i, method)]))
    shown_pages = [pg for pg in pages if pg[2]]
    if attention_page >= 0 and not any(page == attention_page for page, _, _ in shown_pages):
        attention_page = shown_pages[0][0]  # its page shows nothing: the first page shown gets it
    trials = []
    for number, (page, method, idents) in enumerate(shown_pages, start=1):
        items = [(pos, study.stimuli.image(ident, method))
                 for pos, ident in enumerate(idents, start=1)]
        trials.append(TrialPlan(LIKERT, number, None, method, items,
                                attention=page == attention_page))
    return trials
