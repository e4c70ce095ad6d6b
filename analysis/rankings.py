"""Analyses of Part 1 (ranking trials), paper section 5.4.1-5.4.3, and more.

Input is the long ``rankings`` table (one row per participant, trial and
method).  For speed it is turned once into a participants x identities x
methods cube of ranks (:func:`rank_cube`); the per-participant and
per-identity Friedman tests then run as one vectorised call each.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pandas as pd

from analysis.constants import ALPHA, METHODS
from analysis.stats import friedman, friedman_batch, holm, kendall_w, pairwise_wilcoxon
from caristudy_common.errors import BadInput


@dataclass
class RankCube:
    """Ranks as an array.

    Attributes
    ----------
    ranks : ndarray, shape (n_participants, n_identities, n_methods)
        Rank given (1 = best); NaN where a participant has no trial of an identity.
    positions : ndarray, same shape
        Screen position of each method in that trial.
    participants, identities, methods : list
        Labels of the three axes.
    """

    ranks: np.ndarray
    positions: np.ndarray
    participants: list
    identities: list
    methods: list

    @property
    def complete(self) -> bool:
        return bool(np.isfinite(self.ranks).all())


def rank_cube(rankings: pd.DataFrame, methods: Sequence[str] | None = None,
              identities: Sequence[str] | None = None) -> RankCube:
    """Build the :class:`RankCube` of a validated rankings table."""
    if methods is None:
        present = set(rankings["method"].unique())
        methods = [m for m in METHODS if m in present]
    methods = list(methods)
    p_codes, participants = pd.factorize(rankings["participant"], sort=False)
    if identities is None:
        from analysis.data import _natural_key
        identities = sorted(rankings["identity"].unique(), key=_natural_key)
    identities = list(identities)
    i_codes = pd.Index(identities).get_indexer(rankings["identity"])
    m_codes = pd.Index(methods).get_indexer(rankings["method"])
    if (i_codes < 0).any() or (m_codes < 0).any():
        raise BadInput("rankings hold identities or methods outside the ones analysed")
    shape = (len(participants), len(identities), len(methods))
    ranks = np.full(shape, np.nan)
    pos = np.full(shape, np.nan)
    ranks[p_codes, i_codes, m_codes] = rankings["rank"].to_numpy(dtype=float)
    pos[p_codes, i_codes, m_codes] = rankings["position"].to_numpy(dtype=float)
    return RankCube(ranks, pos, [str(p) for p in participants], identities, methods)


def _long(matrix: np.ndarray, participants, methods, dv: str) -> pd.DataFrame:
    n, k = matrix.shape
    return pd.DataFrame({"participant": np.repeat(np.asarray(participants, dtype=object), k),
                         "method": np.tile(np.asarray(methods, dtype=object), n),
                         dv: matrix.reshape(-1)})


# --------------------------------------------------------------------------- 5.4.1

def average_ranks(cube: RankCube) -> pd.DataFrame:
    """A participant's mean rank of each method over identities (long format).

    Returns
    -------
    DataFrame
        Columns ``participant, method, avg_rank``.
    """
    return _long(np.nanmean(cube.ranks, axis=1), cube.participants, cube.methods, "avg_rank")


def family(data: pd.DataFrame, dv: str, methods) -> dict:
    """Friedman test plus Holm-corrected Wilcoxon post-hoc of one family.

    Returns
    -------
    dict
        ``friedman`` (one-row DataFrame, see :func:`analysis.stats.friedman`)
        and ``posthoc`` (see :func:`analysis.stats.pairwise_wilcoxon`).
    """
    return {"friedman": friedman(data, dv=dv, within="method", subject="participant",
                                 levels=methods),
            "posthoc": pairwise_wilcoxon(data, dv=dv, within="method", subject="participant",
                                         levels=methods)}


def by_identity(cube: RankCube, alpha: float = ALPHA) -> pd.DataFrame:
    """Friedman test of the methods' ranks for each identity (participants as blocks).

    Returns
    -------
    DataFrame
        Columns ``identity, chi2, df, p, kendall_w, n, p_holm, significant``
        (``significant``: uncorrected p < alpha, as the paper counts them;
        ``kendall_w`` is the agreement between participants on that identity).
    """
    k = len(cube.methods)
    x = np.moveaxis(cube.ranks, 1, 0)  # identities x participants x methods
    if np.isfinite(x).all():
        chi2, p = friedman_batch(x)
        n = np.full(len(cube.identities), x.shape[1])
    else:  # incomplete data: each identity on the participants who saw it
        chi2, p, n = [], [], []
        for xi in x:
            xi = xi[np.isfinite(xi).all(axis=1)]
            c, q = friedman_batch(xi) if len(xi) else (np.nan, np.nan)
            chi2.append(float(c)), p.append(float(q)), n.append(len(xi))
        chi2, p, n = map(np.asarray, (chi2, p, n))
    rows = pd.DataFrame({"identity": cube.identities, "chi2": chi2, "df": k - 1, "p": p,
                         "kendall_w": kendall_w(chi2, n, k), "n": n})
    rows["p_holm"] = holm(rows["p"].to_numpy())
    rows["significant"] = rows["p"] < alpha
    return rows


# --------------------------------------------------------------------------- 5.4.2

def top_k_counts(cube: RankCube, k: int) -> pd.DataFrame:
    """Top-X: number of trials in which a participant ranked the method X or better.

    Returns
    -------
    DataFrame
        Columns ``participant, method, count``.
    """
    counts = (cube.ranks <= k).sum(axis=1).astype(float)
    return _long(counts, cube.participants, cube.methods, "count")


# --------------------------------------------------------------------------- 5.4.3

def _friedman_per_participant(x: np.ndarray, min_blocks: int):
    """chi2, p and the number of complete blocks of a Friedman test per participant.

    ``x`` is (participants, blocks, methods); a block with a NaN is left out of
    its participant's test, and a participant with fewer than ``min_blocks``
    complete blocks gets NaN.
    """
    if np.isfinite(x).all():
        chi2, p = friedman_batch(x)
        return chi2, p, np.full(len(x), x.shape[1])
    chi2, p, n = [], [], []
    for xi in x:
        xi = xi[np.isfinite(xi).all(axis=1)]
        c, q = friedman_batch(xi) if len(xi) >= max(min_blocks, 1) else (np.nan, np.nan)
        chi2.append(float(c)), p.append(float(q)), n.append(len(xi))
    return np.asarray(chi2), np.asarray(p), np.asarray(n)


def per_participant(cube: RankCube, alpha: float = ALPHA) -> pd.DataFrame:
    """Friedman test of each participant's ranks, identities as blocks.

    Returns
    -------
    DataFrame
        Columns ``participant, chi2, df, p, kendall_w, n_blocks, significant,
        preferred`` (``preferred``: the method with that participant's best
        mean rank).
    """
    k = len(cube.methods)
    x = cube.ranks
    chi2, p, n = _friedman_per_participant(x, min_blocks=2)
    best = np.asarray(cube.methods, dtype=object)[np.nanargmin(np.nanmean(x, axis=1), axis=1)]
    return pd.DataFrame({"participant": cube.participants, "chi2": chi2, "df": k - 1, "p": p,
                         "kendall_w": kendall_w(chi2, n, k), "n_blocks": n,
                         "significant": p < alpha, "preferred": best})


def top1_indicator(cube: RankCube) -> np.ndarray:
    """1 where a method was ranked first in a trial, 0 elsewhere, NaN where there was no trial.

    Returns
    -------
    ndarray, shape (n_participants, n_identities, n_methods), float
    """
    return np.where(np.isfinite(cube.ranks), (cube.ranks == 1).astype(float), np.nan)


def per_participant_top1(cube: RankCube, alpha: float = ALPHA) -> pd.DataFrame:
    """The paper's per-participant test (5.4.3): Friedman on the Top-1 indicator.

    For each participant, the blocks are the trials (identities) and the
    values the indicator "ranked first" (1 for one method, 0 for the others),
    tie-corrected as R's ``friedman.test`` does (:func:`analysis.stats.friedman_batch`).
    With complete rankings each block holds one 1 and ``k - 1`` tied zeros, and
    R's statistic reduces to Pearson's chi-squared of the first-place counts
    against equal counts: ``sum_j (c_j - n/k)^2 / (n/k)`` (docs/analysis.md).

    Returns
    -------
    DataFrame
        Columns ``participant, chi2, df, p, n_blocks, significant``, then
        ``first_<method>`` (the number of trials in which the method was ranked
        first), ``above_expected`` (the methods ranked first more often than
        ``n/k``, the count under no preference, joined by ";") and
        ``single_method`` (that method when it is the only one: the paper's
        "preference towards a specific method"; else None).
    """
    k = len(cube.methods)
    x = top1_indicator(cube)
    # R's friedman.test takes a single block too; no block at all: undefined.
    chi2, p, n = _friedman_per_participant(x, min_blocks=1)
    counts = np.nansum(x, axis=1)                       # participants x methods
    above = counts > (n / k)[:, None]
    names = np.asarray(cube.methods, dtype=object)
    above_lists = [list(names[row]) for row in above]
    out = pd.DataFrame({"participant": cube.participants, "chi2": chi2, "df": k - 1, "p": p,
                        "n_blocks": n, "significant": p < alpha})
    for j, m in enumerate(cube.methods):
        out[f"first_{m}"] = counts[:, j].astype(int)
    out["above_expected"] = [";".join(a) for a in above_lists]
    out["single_method"] = [a[0] if len(a) == 1 else None for a in above_lists]
    return out


# --------------------------------------------------------------------------- beyond the paper

def position_bias(cube: RankCube) -> dict:
    """Does the screen position drive the rank?  Mean rank per position.

    Each participant's mean rank at each screen position (over trials) is
    compared across positions with a Friedman test (participants as blocks).

    Returns
    -------
    dict
        ``table``: DataFrame ``position, mean_rank, n`` ; ``friedman``: one-row
        DataFrame (chi2, df, p, kendall_w, n, k) or None when it cannot be
        tested; ``reason``: why not (None when tested).
    """
    pos = cube.positions
    levels = np.unique(pos[np.isfinite(pos)])
    table = pd.DataFrame({"position": levels.astype(int),
                          "mean_rank": [float(cube.ranks[pos == v].mean()) for v in levels],
                          "n": [int((pos == v).sum()) for v in levels]})
    if len(levels) < 3:
        return {"table": table, "friedman": None,
                "reason": f"not testable with {len(levels)} screen position(s): the Friedman "
                          f"test across positions needs at least 3"}
    # participants x positions: mean over that participant's (identity, method) cells.
    sums = np.zeros((len(cube.participants), len(levels)))
    cnts = np.zeros_like(sums)
    for j, v in enumerate(levels):
        hit = pos == v
        sums[:, j] = np.where(hit, cube.ranks, 0).sum(axis=(1, 2))
        cnts[:, j] = hit.sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        per = sums / cnts
    ok = np.isfinite(per).all(axis=1)
    if ok.sum() < 2:
        return {"table": table, "friedman": None,
                "reason": f"not testable: {int(ok.sum())} participant(s) saw every screen "
                          f"position; the test compares positions within participants and "
                          f"needs at least 2"}
    data = _long(per[ok], np.asarray(cube.participants, dtype=object)[ok], list(levels.astype(int)),
                 "mean_rank").rename(columns={"method": "position"})
    res = friedman(data, dv="mean_rank", within="position", subject="participant")
    return {"table": table, "friedman": res, "reason": None}


def rank_distribution(cube: RankCube) -> pd.DataFrame:
    """Share of trials in which each method got each rank (paper Fig. 11).

    Returns
    -------
    DataFrame
        Index: methods; columns: ranks 1..k; values: proportions (rows sum to 1).
    """
    k = len(cube.methods)
    r = cube.ranks
    props = np.stack([(r == j).sum(axis=(0, 1)) for j in range(1, k + 1)], axis=1).astype(float)
    props /= np.maximum(props.sum(axis=1, keepdims=True), 1)
    return pd.DataFrame(props, index=cube.methods, columns=list(range(1, k + 1)))


def identity_method_means(cube: RankCube) -> pd.DataFrame:
    """Mean rank per identity x method (the heat map)."""
    return pd.DataFrame(np.nanmean(cube.ranks, axis=0), index=cube.identities,
                        columns=cube.methods)
