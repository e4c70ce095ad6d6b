"""Data-quality checks of one participant: attention checks, speeding,
straight-lining, and the study's exclusion rules."""
from __future__ import annotations

from dataclasses import dataclass, field
from statistics import median

from .study import Study

#: Flags shown in the admin even when the study does not exclude on them.
DEFAULT_SPEEDER_MS = 3000


@dataclass
class Quality:
    attention_passed: bool | None = None
    retest_tau: float | None = None
    median_rt_ms: float | None = None
    flags: list = field(default_factory=list)
    excluded: list = field(default_factory=list)


def retest_tau(first: dict, second: dict) -> float:
    """Kendall's tau between two rankings given as method -> rank.

    Rankings are permutations (no ties), so tau = (concordant - discordant)
    pairs / all pairs; computed directly, since scipy's general version costs
    milliseconds on the request that finishes a participant.
    """
    methods = sorted(first)
    if sorted(second) != methods or len(methods) < 2:
        raise ValueError(f"rankings of different items: {sorted(first)} vs {sorted(second)}")
    a = [first[m] for m in methods]
    b = [second[m] for m in methods]
    n = len(a)
    s = sum((1 if (a[i] - a[j]) * (b[i] - b[j]) > 0 else -1)
            for i in range(n) for j in range(i + 1, n))
    return s / (n * (n - 1) / 2)


def assess(study: Study, *, ranking_rts, likert_scores, attention_answer,
           first_ranks=None, repeat_ranks=None) -> Quality:
    """Quality of a participant's completed answers.

    Parameters
    ----------
    ranking_rts : response times (ms) of the exported ranking trials.
    likert_scores : all Likert scores of the study's statements.
    attention_answer : the instructed-response answer, or None if there was none.
    first_ranks, repeat_ranks : method -> rank of the repeated trial's two showings.
    """
    q = Quality()
    rule = study.exclusion
    if attention_answer is not None:
        q.attention_passed = attention_answer == study.attention.instructed_answer
        if not q.attention_passed:
            q.flags.append("attention")
            if rule.attention_failed:
                q.excluded.append("failed the instructed-response item")
    if first_ranks and repeat_ranks:
        q.retest_tau = retest_tau(first_ranks, repeat_ranks)
        threshold = rule.min_retest_tau
        if q.retest_tau < (0.0 if threshold is None else threshold):
            q.flags.append("retest")
        if threshold is not None and q.retest_tau < threshold:
            q.excluded.append(f"test-retest tau {q.retest_tau:.2f} < {threshold}")
    if ranking_rts:
        q.median_rt_ms = float(median(ranking_rts))
        limit = rule.speeder_median_rt_ms
        if q.median_rt_ms < (DEFAULT_SPEEDER_MS if limit is None else limit):
            q.flags.append("speeder")
        if limit is not None and q.median_rt_ms < limit:
            q.excluded.append(f"median ranking time {q.median_rt_ms:.0f} ms < {limit} ms")
    if len(likert_scores) > 1 and len(set(likert_scores)) == 1:
        q.flags.append("straightliner")
        if rule.straightlining:
            q.excluded.append("gave the same Likert score to everything")
    return q
