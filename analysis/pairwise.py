"""Scaling of pairwise comparisons (2AFC) to JOD scores, per identity and pooled.

Input: the long table of ``pairwise.csv`` (``participant, trial, identity,
left, right, chosen, rt_ms``: one row per answer, ``chosen`` one of the two
methods shown).  :func:`analyze_pairwise` gives, per identity and pooled over
identities:

* **Thurstone Case V scores in JOD** by the maximum-likelihood scaling of
  pwcmp (Perez-Ortiz & Mantiuk 2017, "A practical guide and software for
  analysing pairwise comparison experiments", arXiv:1712.03686; code
  mantiuk/pwcmp; no snapshot of gfxdisp/pwcmp could be fetched here).  The case implemented is pwcmp's
  ``pw_scale(D)`` with its defaults, ``'prior', 'gaussian'`` and
  ``'regularization', 'mean0'``, as in its ``pw_scale.m`` (checked at commit
  07876b2): ``P(i over j) = Phi((q_i - q_j) / sigma)`` with ``sigma = 1.4826``
  (so a difference of 1 JOD is chosen 75 % of the time); the objective is

  ``-sum_a [D_a log P_a + D'_a log(1 - P_a)] - sum_a log(prior_a + 0.1) + 0.01 mean(q)^2``

  over the ordered pairs ``a = (i, j)`` compared at least once (both orders,
  as pwcmp), with the distance prior
  ``prior_a = sum_b P_a^k_b (1 - P_a)^(n_b - k_b) / sum_a' P_a'^k_b (1 - P_a')^(n_b - k_b)``,
  ``n_b`` the comparisons of pair ``b`` and ``k_b`` its count with unanimous
  answers moved one vote towards the other side (pwcmp's ``D_wUA``).  A
  disconnected comparison graph is joined as pwcmp joins it (the best
  condition of each component, by the ISO 20462 score, tied to the others'
  with one vote each way; ``components`` in the result says when).  We
  evaluate the terms in log space (pwcmp multiplies probabilities, which
  underflows with many answers) and minimise with BFGS and an exact gradient
  from zero, pwcmp's start.  The scores have mean 0 per scope.
* **bootstrap 95 % confidence intervals** over participants (participants
  resampled with replacement, seeded; percentiles by MATLAB's ``prctile`` rule,
  numpy's ``hazen``, as pwcmp's ``pw_scale_bootstrp``);
* a **Bradley-Terry** fit with ``choix`` (``ilsr_pairwise``, a small
  regularisation ``alpha`` so that unanimous pairs stay finite) as a cross-check,
  its log-strengths divided by ``ln 3`` (the logistic difference chosen 75 % of
  the time) so that they read in JOD-like units, with Kendall's tau between its
  order and the JOD order;
* the share of **circular triads** per participant (Kendall & Babington Smith's
  consistency): among the triples of methods of one identity whose three pairs
  the participant answered (a pair answered equally often both ways is
  undecided and its triples are left out), the share that are cycles
  ``a > b > c > a``.  Answering at random gives 0.25.

Nothing here is wired into ``analysis/pipeline.py`` yet: see ``docs/pairwise.md``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.optimize as opt
import scipy.stats as st
from scipy.special import log_ndtr

from caristudy_common.contract import PAIRWISE_COLUMNS
from caristudy_common.errors import BadInput

#: Thurstone's sigma in pwcmp: Phi(1 / 1.4826) = 0.75, so 1 JOD = 75 % preference.
SIGMA = 1.4826
PRIORS = ("gaussian", "none")
_PRIOR_OFFSET = 0.1          # pwcmp: log(prior + 0.1)
_MEAN0_WEIGHT = 0.01         # pwcmp: 0.01 * mean(q)^2
_GTOL = 1e-9                 # largest gradient entry at the optimum
_CHORD_STEPS = 60
_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)
#: choix's regularisation for the Bradley-Terry cross-check
BT_ALPHA = 0.01
#: the share of circular triads under random answers
CHANCE_CIRCULAR = 0.25
POOLED = "pooled"
TABLE_COLUMNS = ["scope", "method", "jod", "ci_low", "ci_high", "bt", "n_answers"]


# ---------------------------------------------------------------------------
# pw_scale


def _components(S: np.ndarray) -> np.ndarray:
    """Connected-component label of every condition of the graph ``S > 0``."""
    from scipy.sparse.csgraph import connected_components
    return connected_components(S > 0, directed=False)[1]


def _prepare(D: np.ndarray):
    """pwcmp's preprocessing: join disconnected components, unanimous shift."""
    D = np.array(D, dtype=float)
    n = D.shape[0]
    S = D + D.T
    label = _components(S)
    n_comp = int(label.max()) + 1
    if n_comp > 1:
        with np.errstate(invalid="ignore", divide="ignore"):
            M = D / S
        M[np.isnan(M)] = 0.5
        iso = (-(12 / np.pi * np.arcsin(np.sqrt(M)) - 3) / 2).sum(axis=0)    # ISO 20462
        best = [int(np.flatnonzero(label == c)[np.argmax(iso[label == c])]) for c in range(n_comp)]
        for a, b in combinations(best, 2):
            D[a, b] = D[b, a] = 1.0
        S = D + D.T
    r, c = np.nonzero(S > 0)
    unanimous = (D[r, c] > 0) != (D[c, r] > 0)
    k = D[r, c].copy()
    k[unanimous & (D[r, c] == 0)] = 1.0
    k[unanimous & (D[r, c] != 0)] -= 1.0
    return D, r, c, D[r, c], D[c, r], S[r, c], k, n_comp, n


def _objective(q, r, c, dn, dt, nb, kb, prior: bool):
    """pwcmp's negative log-posterior and its gradient, in log space."""
    z = (q[r] - q[c]) / SIGMA
    lp, lq = log_ndtr(z), log_ndtr(-z)
    lphi = -0.5 * z * z - _LOG_SQRT_2PI
    h1 = np.exp(lphi - lp) / SIGMA                  # dlogP/dd
    h0 = np.exp(lphi - lq) / SIGMA                  # -dlog(1-P)/dd
    f = -(dn @ lp + dt @ lq)
    dd = -(dn * h1 - dt * h0)
    if prior:
        L = np.stack((lp, lq), axis=1) @ np.stack((kb, nb - kb))  # L[a, b] = log P_a^k_b (1-P_a)^(n_b-k_b)
        W = np.exp(L - L.max(axis=0, keepdims=True))                # normalised over a: stable in log space
        W /= W.sum(axis=0, keepdims=True)
        pr = W.sum(axis=1)
        f -= np.log(pr + _PRIOR_OFFSET).sum()
        u = 1.0 / (pr + _PRIOR_OFFSET)
        T = W * (u[:, None] - (u @ W)[None, :])
        dd -= h1 * (T @ kb) - h0 * (T @ (nb - kb))
    mean = q.mean()
    f += _MEAN0_WEIGHT * mean * mean
    grad = np.bincount(r, dd, minlength=len(q)) - np.bincount(c, dd, minlength=len(q))
    grad += 2 * _MEAN0_WEIGHT * mean / len(q)
    return f, grad


def pw_scale(D, prior: str = "gaussian", start=None) -> tuple[np.ndarray, int]:
    """JOD scores from a comparison matrix, as pwcmp's ``pw_scale(D)``.

    Parameters
    ----------
    D : (n, n) array of non-negative integers
        ``D[i, j]``: how often condition ``i`` was chosen over ``j``.
    prior : ``"gaussian"`` (pwcmp's default) or ``"none"``
    start : (n,) array, optional
        Starting scores (default zeros, as pwcmp).

    Returns
    -------
    q : (n,) array
        Scores in JOD, mean 0.
    components : int
        Connected components of the comparison graph before joining (1 = connected).

    >>> q, _ = pw_scale([[0, 3], [1, 0]])          # 3 of 4 answers: 75 % = 1 JOD
    >>> [round(float(x), 4) for x in q]
    [0.5, -0.5]
    """
    q, n_comp, _ = _fit(D, prior, start)
    return q, n_comp


def _fit(D, prior: str = "gaussian", start=None, hess_inv=None):
    """:func:`pw_scale`, and the inverse Hessian at the optimum of a fit from zero.

    The bootstrap fits each resample from the point estimate with that inverse
    Hessian held fixed (Newton's chord method, 3-4 times fewer gradients than BFGS
    here), falling back to BFGS where the steps do not decrease the objective:
    the same optimum to the gradient tolerance (a test compares)."""
    D = np.asarray(D)
    if D.ndim != 2 or D.shape[0] != D.shape[1] or D.shape[0] < 2:
        raise BadInput(f"the comparison matrix must be square with at least 2 conditions, got shape {D.shape}")
    if not np.all(np.isfinite(D)) or np.any(D < 0) or np.any(np.floor(D) != D):
        raise BadInput("the comparison matrix must hold non-negative integers")
    if prior not in PRIORS:
        raise BadInput(f"prior {prior!r} must be one of {PRIORS}")
    _, r, c, dn, dt, nb, kb, n_comp, n = _prepare(D)
    if not len(r):
        return np.zeros(n), n, None
    q0 = np.zeros(n) if start is None else np.array(start, dtype=float)
    args = (r, c, dn, dt, nb, kb, prior == "gaussian")
    if hess_inv is not None:
        # a resample near the point estimate: Newton steps with the point estimate's
        # Hessian (chord method), some 15 gradients to the gradient tolerance
        q = q0.copy()
        f_last = np.inf
        for _ in range(_CHORD_STEPS):
            f, g = _objective(q, *args)
            if np.abs(g).max() < _GTOL:
                return q - q.mean(), n_comp, None
            if not f < f_last + 1e-12:
                break                              # not contracting: BFGS below
            f_last = f
            q = q - hess_inv @ g
    res = opt.minimize(_objective, q0, args=args, jac=True, method="BFGS",
                       options={"gtol": _GTOL, "maxiter": 2000})
    return res.x - res.x.mean(), n_comp, (_inverse_hessian(res.x, args) if start is None else None)


def _inverse_hessian(q, args, h: float = 1e-5):
    """The inverse of the objective's Hessian at ``q`` (central differences of the exact
    gradient), or None where it is not positive definite."""
    n = len(q)
    H = np.empty((n, n))
    for j in range(n):
        e = np.zeros(n)
        e[j] = h
        H[j] = (_objective(q + e, *args)[1] - _objective(q - e, *args)[1]) / (2 * h)
    H = (H + H.T) / 2
    try:
        L = np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        return None
    inv = np.linalg.inv(L)
    return inv.T @ inv


# ---------------------------------------------------------------------------
# tables


def check_pairwise(df: pd.DataFrame, methods=None) -> tuple[pd.DataFrame, tuple[str, ...]]:
    """The answers with the contract's columns checked; the methods in order.

    ``methods`` (the study's order) defaults to the methods seen, sorted.
    BadInput names a missing column or the first bad row.
    """
    missing = [col for col in PAIRWISE_COLUMNS if col not in df.columns]
    if missing:
        raise BadInput(f"pairwise table lacks the column(s) {missing}")
    if df.empty:
        raise BadInput("pairwise table has no answers")
    df = df.copy()
    for col in ("participant", "identity", "left", "right", "chosen"):
        if df[col].isna().any():
            raise BadInput(f"pairwise table: column {col!r} has empty cells "
                           f"(row {int(np.flatnonzero(df[col].isna().to_numpy())[0])})")
        df[col] = df[col].astype(str)
    bad = (df["left"] == df["right"]) | ~((df["chosen"] == df["left"]) | (df["chosen"] == df["right"]))
    if bad.any():
        row = df[bad].iloc[0]
        raise BadInput(f"pairwise table: row with left={row['left']!r}, right={row['right']!r}, "
                       f"chosen={row['chosen']!r}: chosen must be one of two different methods")
    seen = sorted(set(df["left"]) | set(df["right"]))
    if methods is None:
        methods = tuple(seen)
    else:
        methods = tuple(methods)
        unknown = sorted(set(seen) - set(methods))
        if unknown:
            raise BadInput(f"pairwise table: method(s) {unknown} are not among {list(methods)}")
    if len(methods) < 2:
        raise BadInput(f"pairwise table: at least 2 methods are needed, got {list(methods)}")
    return df, methods


def _counts(df: pd.DataFrame, methods, identities, participants) -> np.ndarray:
    """``C[p, i, a, b]``: answers of participant p for identity i choosing a over b."""
    mi = {m: j for j, m in enumerate(methods)}
    ii = {v: j for j, v in enumerate(identities)}
    pi = {v: j for j, v in enumerate(participants)}
    win = df["chosen"].map(mi).to_numpy()
    lose = np.where(df["chosen"] == df["left"], df["right"].map(mi), df["left"].map(mi)).astype(int)
    C = np.zeros((len(participants), len(identities), len(methods), len(methods)))
    np.add.at(C, (df["participant"].map(pi).to_numpy(), df["identity"].map(ii).to_numpy(), win, lose), 1)
    return C


def comparison_matrix(df: pd.DataFrame, methods=None) -> np.ndarray:
    """``D[a, b]``: how often method a was chosen over b, over all rows of ``df``.

    >>> df = pd.DataFrame({"participant": ["p"] * 2, "trial": [1, 2], "identity": ["i"] * 2,
    ...                    "left": ["x", "y"], "right": ["y", "x"], "chosen": ["x", "x"], "rt_ms": [1, 1]})
    >>> comparison_matrix(df, ["x", "y"]).tolist()
    [[0.0, 2.0], [0.0, 0.0]]
    """
    df, methods = check_pairwise(df, methods)
    return _counts(df.assign(identity="_", participant="_"), methods, ["_"], ["_"])[0, 0]


def bradley_terry(D: np.ndarray, alpha: float = BT_ALPHA) -> np.ndarray:
    """Bradley-Terry log-strengths by ``choix.ilsr_pairwise``, divided by ln 3 (JOD-like), mean 0."""
    import choix

    D = np.asarray(D)
    data = [(a, b) for a in range(D.shape[0]) for b in range(D.shape[0]) for _ in range(int(D[a, b]))]
    theta = np.asarray(choix.ilsr_pairwise(D.shape[0], data, alpha=alpha), dtype=float)
    theta /= math.log(3.0)
    return theta - theta.mean()


def circular_triads(df: pd.DataFrame, methods=None) -> pd.DataFrame:
    """Per participant: ``triads`` (triples with all three pairs decided), ``circular``, ``share``.

    >>> rows = [("x", "y", "x"), ("y", "z", "y"), ("z", "x", "z")]       # x > y > z > x
    >>> df = pd.DataFrame([{"participant": "p", "trial": t, "identity": "i", "left": l, "right": r,
    ...                     "chosen": ch, "rt_ms": 1} for t, (l, r, ch) in enumerate(rows)])
    >>> circular_triads(df).to_dict("records")
    [{'participant': 'p', 'triads': 1, 'circular': 1, 'share': 1.0}]
    """
    df, methods = check_pairwise(df, methods)
    identities = sorted(df["identity"].unique())
    participants = sorted(df["participant"].unique())
    C = _counts(df, methods, identities, participants)
    sign = np.sign(C - np.swapaxes(C, 2, 3))                        # +1: a beats b for this participant
    tri = np.array(list(combinations(range(len(methods)), 3)), dtype=int).reshape(-1, 3)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    s1, s2, s3 = sign[:, :, a, b], sign[:, :, b, c], sign[:, :, c, a]
    decided = (s1 != 0) & (s2 != 0) & (s3 != 0)
    circ = decided & (s1 == s2) & (s2 == s3)
    n_tri = decided.sum(axis=(1, 2))
    n_circ = circ.sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(n_tri > 0, n_circ / np.maximum(n_tri, 1), np.nan)
    return pd.DataFrame({"participant": participants, "triads": n_tri.astype(int),
                         "circular": n_circ.astype(int), "share": share})


# ---------------------------------------------------------------------------
# the analysis


@dataclass
class PairwiseResult:
    """``stats``: the ``stats.json`` key ``pairwise``; ``table``: one row per scope
    (``pooled`` or an identity) and method (:data:`TABLE_COLUMNS`); ``consistency``:
    :func:`circular_triads`; ``bootstrap``: ``{scope: (B, k) array}`` of the
    bootstrap scores."""
    stats: dict
    table: pd.DataFrame
    consistency: pd.DataFrame
    bootstrap: dict


def _clean(x):
    x = float(x)
    return None if not math.isfinite(x) else x


def _check_bootstrap(bootstrap, level) -> None:
    """Refuse a bootstrap count that is not a non-negative integer, a level outside (0, 1)."""
    if not isinstance(bootstrap, (int, np.integer)) or isinstance(bootstrap, bool) or bootstrap < 0:
        raise BadInput(f"bootstrap must be a non-negative integer, got {bootstrap!r}")
    if not 0 < level < 1:
        raise BadInput(f"level must be between 0 and 1, got {level!r}")


def _bootstrap_weights(n_participants: int, bootstrap: int, seed: int) -> np.ndarray:
    """``(bootstrap, n_participants)``: how often each participant is drawn in each sample."""
    rng = np.random.default_rng(seed)
    if not bootstrap:
        return np.zeros((0, n_participants))
    return rng.multinomial(n_participants, np.full(n_participants, 1 / n_participants),
                           size=bootstrap)


def _fit_scope(Cp: np.ndarray, prior: str, weights: np.ndarray, level: float) -> dict:
    """Scale one scope: JOD scores, their bootstrap samples and intervals, Bradley-Terry.

    Parameters
    ----------
    Cp : ndarray
        ``(P, k, k)``: each participant's answers choosing a over b.
    prior : str
    weights : ndarray
        :func:`_bootstrap_weights` (no rows: no intervals).
    level : float
        Confidence level of the intervals.

    Returns
    -------
    dict
        ``q``, ``components``, ``samples`` ``(B, k)``, ``lo``, ``hi``, ``bt`` and ``n_answers``.
    """
    k = Cp.shape[-1]
    D = Cp.sum(axis=0)
    q, n_comp, hinv = _fit(D, prior)
    samples = np.array([_fit(np.tensordot(w, Cp, axes=1), prior, start=q, hess_inv=hinv)[0]
                        for w in weights]).reshape(-1, k)
    tail = (1 - level) / 2 * 100
    if len(samples):
        lo, hi = np.percentile(samples, [tail, 100 - tail], axis=0, method="hazen")
    else:
        lo = hi = np.full(k, np.nan)
    return {"q": q, "components": n_comp, "samples": samples, "lo": lo, "hi": hi,
            "bt": bradley_terry(D), "n_answers": int(D.sum())}


def _scope_rows(scope: str, methods, fit: dict) -> list:
    """The table rows (:data:`TABLE_COLUMNS`) of one scope's :func:`_fit_scope`."""
    return [{"scope": scope, "method": m, "jod": fit["q"][j], "ci_low": fit["lo"][j],
             "ci_high": fit["hi"][j], "bt": fit["bt"][j], "n_answers": fit["n_answers"]}
            for j, m in enumerate(methods)]


def _scope_stats(methods, fit: dict) -> dict:
    """``stats.json``'s entry of one scope's :func:`_fit_scope` (non-finite values as null)."""
    q, bt = fit["q"], fit["bt"]
    tau = st.kendalltau(q, bt).statistic if len(methods) > 1 else np.nan
    return {
        "jod": {m: _clean(q[j]) for j, m in enumerate(methods)},
        "ci_low": {m: _clean(fit["lo"][j]) for j, m in enumerate(methods)},
        "ci_high": {m: _clean(fit["hi"][j]) for j, m in enumerate(methods)},
        "bradley_terry": {m: _clean(bt[j]) for j, m in enumerate(methods)},
        "bt_kendall_tau": _clean(tau),
        "bt_max_abs_diff": _clean(np.abs(q - bt).max()),
        "n_answers": fit["n_answers"],
        "components": fit["components"],
    }


def _consistency_stats(cons: pd.DataFrame) -> dict:
    """``stats.json``'s ``consistency``: the circular-triad shares of :func:`circular_triads`."""
    shares = cons["share"].dropna()
    return {
        "mean_circular_share": _clean(shares.mean()) if len(shares) else None,
        "median_circular_share": _clean(shares.median()) if len(shares) else None,
        "chance": CHANCE_CIRCULAR,
        "n_with_triads": int(len(shares)),
        "per_participant": {r.participant: {"triads": int(r.triads), "circular": int(r.circular),
                                            "share": _clean(r.share)} for r in cons.itertuples()},
    }


def _method_stats(prior: str, bootstrap: int, seed: int, level: float) -> dict:
    """``stats.json``'s ``scaling``, ``bootstrap`` and ``bt_alpha``: how the scores were made."""
    return {
        "scaling": {"model": "Thurstone Case V (pwcmp pw_scale)", "sigma": SIGMA,
                    "unit": "1 JOD = 75 % preference", "prior": prior, "regularization": "mean0"},
        "bootstrap": {"samples": int(bootstrap), "seed": int(seed), "level": level,
                      "over": "participants", "percentile": "hazen (MATLAB prctile)"},
        "bt_alpha": BT_ALPHA,
    }


def analyze_pairwise(df: pd.DataFrame, methods=None, bootstrap: int = 500, seed: int = 0,
                     level: float = 0.95, prior: str = "gaussian") -> PairwiseResult:
    """JOD scores per identity and pooled, bootstrap CIs, Bradley-Terry, consistency.

    Parameters
    ----------
    df : DataFrame
        ``pairwise.csv``'s rows (:data:`caristudy_common.contract.PAIRWISE_COLUMNS`).
    methods : sequence of str, optional
        The study's methods in order (default: those seen, sorted).
    bootstrap : int
        Bootstrap samples over participants (0: no intervals; pwcmp suggests 500-2000).
    seed : int
        Seed of the bootstrap.
    level : float
        Confidence level of the intervals.
    prior : str
        ``"gaussian"`` (pwcmp's default) or ``"none"``.

    Returns
    -------
    PairwiseResult

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> rows = []
    >>> for p in range(20):
    ...     for t, (l, r) in enumerate([("a", "b"), ("b", "c"), ("a", "c")] * 2):
    ...         better = {"a": 1.0, "b": 0.0, "c": -1.0}
    ...         pick_l = rng.random() < st.norm.cdf((better[l] - better[r]) / SIGMA)
    ...         rows.append({"participant": f"P{p}", "trial": t, "identity": "id1" if t < 3 else "id2",
    ...                      "left": l, "right": r, "chosen": l if pick_l else r, "rt_ms": 900})
    >>> res = analyze_pairwise(pd.DataFrame(rows), ["a", "b", "c"], bootstrap=20, seed=1)
    >>> sorted(res.stats["jod"], key=res.stats["jod"].get, reverse=True)
    ['a', 'b', 'c']
    >>> sorted(res.stats["by_identity"])
    ['id1', 'id2']
    """
    df, methods = check_pairwise(df, methods)
    _check_bootstrap(bootstrap, level)
    identities = sorted(df["identity"].unique())
    participants = sorted(df["participant"].unique())
    C = _counts(df, methods, identities, participants)              # (P, I, k, k)
    scopes = [POOLED] + identities
    per_participant = [C.sum(axis=1)] + [C[:, i] for i in range(len(identities))]
    weights = _bootstrap_weights(len(participants), bootstrap, seed)
    rows, stats_scopes, boot = [], {}, {}
    for scope, Cp in zip(scopes, per_participant):
        fit = _fit_scope(Cp, prior, weights, level)
        boot[scope] = fit["samples"]
        rows += _scope_rows(scope, methods, fit)
        stats_scopes[scope] = _scope_stats(methods, fit)
    table = pd.DataFrame(rows, columns=TABLE_COLUMNS)
    cons = circular_triads(df, methods)
    pooled = stats_scopes.pop(POOLED)
    stats = {"methods": list(methods), "n_participants": len(participants),
             "n_answers": int(len(df)), **pooled, "by_identity": stats_scopes,
             "consistency": _consistency_stats(cons),
             **_method_stats(prior, bootstrap, seed, level)}
    return PairwiseResult(stats, table, cons, boot)


def scale_figure(table: pd.DataFrame, path, labels=None) -> Path:
    """The JOD scale with its CIs, pooled and per identity (one column each), as a PNG.

    ``table`` is :attr:`PairwiseResult.table`; ``labels`` maps method ids to names.
    """
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    path = Path(path)
    scopes = list(dict.fromkeys(table["scope"]))
    methods = list(dict.fromkeys(table["method"]))
    labels = labels or {}
    fig = Figure(figsize=(max(6.0, 0.75 * len(scopes) + 2.5), 4.2), dpi=150)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    width = 0.7
    offsets = (np.arange(len(methods)) - (len(methods) - 1) / 2) * width / max(len(methods), 1)
    colors = matplotlib.colormaps["tab10"]
    for j, m in enumerate(methods):
        sub = table[table["method"] == m].set_index("scope").reindex(scopes)
        x = np.arange(len(scopes)) + offsets[j]
        y = sub["jod"].to_numpy(float)
        err = np.vstack([y - sub["ci_low"].to_numpy(float), sub["ci_high"].to_numpy(float) - y])
        ax.errorbar(x, y, yerr=np.where(np.isfinite(err), err, 0), fmt="o", ms=4, capsize=2, lw=1,
                    color=colors(j % 10), label=labels.get(m, m))
    ax.axvline(0.5, color="0.6", lw=0.8)
    ax.axhline(0, color="0.85", lw=0.8, zorder=0)
    ax.set_xticks(np.arange(len(scopes)))
    ax.set_xticklabels(scopes, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("quality [JOD], mean 0 per column")
    ax.set_title("Pairwise scaling (Thurstone Case V, 95 % bootstrap CI)", fontsize=10)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path
