"""Plackett-Luce model of the rankings: one worth per method, with confidence intervals.

A ranking is read as successive choices: the best method is picked from all
of them with probability worth / sum of worths, the second from the rest, and
so on.  The maximum-likelihood log-worths (identified by summing to zero) are
found by Newton's method on the concave log-likelihood, vectorised over all
rankings (120,000 rankings of 5 methods take a few tens of milliseconds);
standard errors come from the observed information.  A library such as
``choix`` fits the same model but gives no standard errors and loops over
rankings in Python.
"""
from __future__ import annotations

import math

import numpy as np
import pandas as pd
import scipy.stats as st

from caristudy_common.errors import BadInput

PL_COLUMNS = ["method", "worth", "ci_low", "ci_high", "log_worth", "se", "p_first"]
_MAX_ITER = 100
_TOL = 1e-10
# |log-worth| beyond this means the maximum-likelihood estimate does not exist.
_DIVERGED = 25.0


def _orderings(ranks: np.ndarray) -> np.ndarray:
    """(N, k) ranks (1 = best) -> (N, k) item indices from best to worst."""
    return np.argsort(ranks, axis=1, kind="stable")


def _loglik_terms(theta: np.ndarray, order: np.ndarray):
    t = theta[order]                                   # (N, k) log-worths in chosen order
    # L[:, j] = log sum_{l >= j} exp(t[:, l]): the stage-j normaliser.
    L = np.logaddexp.accumulate(t[:, ::-1], axis=1)[:, ::-1]
    return float((t[:, :-1] - L[:, :-1]).sum()), t, L


def _loglik(theta: np.ndarray, order: np.ndarray) -> float:
    """The log-likelihood alone (the line search needs no derivatives)."""
    return _loglik_terms(theta, order)[0]


def _loglik_grad_hess(theta: np.ndarray, order: np.ndarray):
    n, k = order.shape
    ll, t, L = _loglik_terms(theta, order)
    grad = np.zeros(k)
    hess = np.zeros((k, k))
    for j in range(k - 1):
        # choice probabilities at stage j, scattered to item space
        pj = np.zeros((n, k))
        prob = np.exp(t[:, j:] - L[:, j:j + 1])
        np.put_along_axis(pj, order[:, j:], prob, axis=1)
        grad -= pj.sum(axis=0)
        hess -= np.diag(pj.sum(axis=0)) - pj.T @ pj
    grad += np.bincount(order[:, :-1].ravel(), minlength=k)
    return ll, grad, hess


def mle_exists(order: np.ndarray, k: int) -> bool:
    """Whether the Plackett-Luce maximum-likelihood estimate exists (Hunter 2004, Ford 1957).

    It does exactly when the graph "i was ranked above j in some ranking" is
    strongly connected: otherwise a group of methods always beats the rest and
    its worths grow without bound.  ``order``: (N, k) item indices best first.
    """
    beat = np.zeros((k, k), dtype=bool)
    for j in range(k - 1):
        # the item at place j beat every item after it
        above = order[:, j][:, None]
        below = order[:, j + 1:]
        beat[np.repeat(above, below.shape[1], axis=1).ravel(), below.ravel()] = True
    reach = beat | np.eye(k, dtype=bool)
    for m in range(k):  # transitive closure (Warshall); k is at most a handful
        reach |= reach[:, [m]] & reach[[m], :]
    return bool(reach.all())


def fit_plackett_luce(ranks, methods, level: float = 0.95) -> dict:
    """Maximum-likelihood Plackett-Luce worths of the methods.

    Parameters
    ----------
    ranks : array_like, shape (n_rankings, k)
        Each row a complete ranking (1 = best) of the ``k`` methods.
    methods : sequence of str
        Names of the columns.
    level : float
        Confidence level of the intervals.

    Returns
    -------
    dict
        ``table``: DataFrame with columns ``method, worth, ci_low, ci_high,
        log_worth, se, p_first`` (``worth`` normalised to sum to 1, i.e. the
        probability of being ranked first; the interval is the delta-method
        interval on the log scale); ``lr_test``: likelihood-ratio test against
        equal worths (``chi2, df, p``); ``converged``, ``n_rankings``, ``loglik``.
    """
    r = np.asarray(ranks, dtype=float)
    if r.ndim != 2 or r.shape[1] != len(methods) or len(r) == 0:
        raise BadInput(f"Plackett-Luce needs an (n, {len(methods)}) array of rankings, "
                       f"got shape {r.shape}")
    if not np.isfinite(r).all():
        r = r[np.isfinite(r).all(axis=1)]
    order = _orderings(r)
    k = len(methods)
    theta = np.zeros(k)
    ll0 = _loglik(theta, order)
    ll = ll0
    converged = False
    current = None  # (ll, g, h) at theta, when theta has not moved since
    for _ in range(_MAX_ITER):
        ll, g, h = current = _loglik_grad_hess(theta, order)
        if np.abs(g).max() < _TOL * max(1, len(order)):
            converged = True
            break
        # Newton step in the sum-to-zero subspace (the likelihood is flat along 1).
        step = np.linalg.pinv(-h) @ g
        s = 1.0
        while s > 1e-8:
            cand = theta + s * step
            cand -= cand.mean()
            if _loglik(cand, order) >= ll - 1e-12:
                break
            s /= 2
        theta, current = cand, None
        if np.abs(theta).max() > _DIVERGED:
            break  # a method always wins or always loses: the MLE is infinite
        if np.abs(s * step).max() < 1e-12:
            converged = True
            break
    ll, g, h = current if current is not None else _loglik_grad_hess(theta, order)
    if converged and not mle_exists(order, k):
        # Newton's steps shrink as the worths run off: a "converged" fit is not an estimate.
        converged = False
    if not converged:
        nan = np.full(k, np.nan)
        table = pd.DataFrame({"method": list(methods), "worth": nan, "ci_low": nan,
                              "ci_high": nan, "log_worth": nan, "se": nan, "p_first": nan},
                             columns=PL_COLUMNS)
        return {"table": table, "lr_test": {"chi2": np.nan, "df": k - 1, "p": np.nan},
                "converged": False, "n_rankings": int(len(order)), "loglik": np.nan}
    cov = np.linalg.pinv(-h)
    se = np.sqrt(np.clip(np.diag(cov), 0, None))
    z = st.norm.ppf(0.5 + level / 2)
    worth = np.exp(theta - np.logaddexp.reduce(theta))
    # var of log(worth_j) = (e_j - w)^T cov (e_j - w)
    sd_log = np.array([math.sqrt(max(float((np.eye(k)[j] - worth) @ cov @ (np.eye(k)[j] - worth)), 0))
                       for j in range(k)])
    table = pd.DataFrame({"method": list(methods), "worth": worth,
                          "ci_low": worth * np.exp(-z * sd_log), "ci_high": worth * np.exp(z * sd_log),
                          "log_worth": theta, "se": se, "p_first": worth}, columns=PL_COLUMNS)
    lr = max(2 * (ll - ll0), 0.0)
    return {"table": table, "lr_test": {"chi2": lr, "df": k - 1, "p": float(st.chi2.sf(lr, k - 1))},
            "converged": bool(converged and np.isfinite(theta).all()),
            "n_rankings": int(len(order)), "loglik": ll}
