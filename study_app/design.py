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
* the method order of Part 2 is row ``seq mod R`` of the Williams square over
  the methods (fixed symbol mapping), so that orders are balanced across
  participants; the 12 images of a Likert page are in a seeded random order;
* the optional repeated trial (test-retest) repeats one of the first half of
  the trials later in Part 1 with another row of the square; the optional
  instructed-response item goes on one seeded Likert page.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np

from .constants import LIKERT, PRACTICE, RANKING, REFERENCE, REPEAT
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


def participant_seed(study: Study, seq: int) -> int:
    """A 63-bit seed from the study's seed, its slug and the participant number."""
    ss = np.random.SeedSequence([study.seed, zlib.crc32(study.slug.encode()), seq])
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def plan_participant(study: Study, seq: int) -> Plan:
    """The full trial sequence of participant number ``seq`` (0-based) of ``study``."""
    seed = participant_seed(study, seq)
    rng = np.random.default_rng(seed)
    methods = list(study.methods)
    square = williams_square(len(methods))
    latin_row = seq % len(square)
    symbol_to_method = [methods[i] for i in rng.permutation(len(methods))]
    chosen = [study.identities[i] for i in rng.permutation(len(study.identities))][:study.trials]
    stim = study.stimuli

    def ranking_items(identity: str, row: int) -> list:
        items = [(0, stim.image(identity, REFERENCE))]
        for pos, symbol in enumerate(square[row % len(square)], start=1):
            items.append((pos, stim.image(identity, symbol_to_method[symbol])))
        return items

    trials: list[TrialPlan] = []
    if study.practice:
        ident = study.practice_identity
        if ident is None:
            spare = [i for i in stim.complete_identities((REFERENCE, *methods)) if i not in chosen]
            ident = spare[rng.integers(len(spare))] if spare else chosen[rng.integers(len(chosen))]
        trials.append(TrialPlan(PRACTICE, 0, ident, None,
                                ranking_items(ident, int(rng.integers(len(square))))))
    first_ranking = len(trials)
    for t, ident in enumerate(chosen):
        trials.append(TrialPlan(RANKING, t + 1, ident, None, ranking_items(ident, latin_row + t)))
    if study.attention.repeat_trial:
        n = len(chosen)
        source = int(rng.integers(0, max(1, n // 2)))
        # at least two trials between the two presentations
        after = int(rng.integers(min(n, max(source + 3, n // 2)), n + 1))
        trials.insert(first_ranking + after, TrialPlan(
            REPEAT, n + 1, chosen[source], None,
            ranking_items(chosen[source], latin_row + n + len(square) // 2),
            repeat_of=first_ranking + source))
    order_square = williams_square(len(methods))
    attention_page = int(rng.integers(len(methods))) if study.attention.instructed_item else -1
    for page, symbol in enumerate(order_square[seq % len(order_square)]):
        method = methods[symbol]
        idents = [chosen[i] for i in rng.permutation(len(chosen))]
        items = [(pos, stim.image(ident, method)) for pos, ident in enumerate(idents, start=1)]
        trials.append(TrialPlan(LIKERT, page + 1, None, method, items,
                                attention=page == attention_page))
    return Plan(seed=seed, latin_row=latin_row, trials=trials)
