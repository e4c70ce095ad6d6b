"""Pair designs (study_app/pairs.py): full, random, and asap's posterior, gain and batches."""
import math
import time
from collections import Counter

import numpy as np
import pytest
import scipy.stats as st

from caristudy_common.errors import BadInput
from study_app import pairs as P

IDS = [f"id{i:02d}" for i in range(12)]
METHODS8 = [f"m{i}" for i in range(8)]


def _key(p):
    return p.identity, frozenset((p.left, p.right))


# ---------------------------------------------------------------------------
# full and random


def test_full_design_has_every_pair_once_in_a_seeded_order():
    a = P.full_design(IDS, METHODS8, "P1", seed=7)
    assert len(a) == 12 * 28 and len({_key(p) for p in a}) == 12 * 28
    assert a == P.full_design(IDS, METHODS8, "P1", seed=7)
    assert a != P.full_design(IDS, METHODS8, "P2", seed=7)
    assert a != P.full_design(IDS, METHODS8, "P1", seed=8)
    left = Counter(p.left for p in a)
    # a seeded coin per pair: each method is on the left about half of its 84 trials (measured 38-49)
    assert all(25 <= left[m] <= 59 for m in METHODS8), left


def test_random_design_spreads_distinct_pairs_over_identities():
    a = P.random_design(IDS, METHODS8, 30, "P1", seed=0)
    assert len(a) == 30 and len({_key(p) for p in a}) == 30
    per_identity = Counter(p.identity for p in a)
    assert max(per_identity.values()) - min(per_identity.values()) <= 1
    assert a == P.random_design(IDS, METHODS8, 30, "P1", seed=0)
    assert len(P.random_design(IDS, METHODS8, 336, "P1", seed=0)) == 336
    with pytest.raises(BadInput, match="pairs must be an integer from 1 to 336"):
        P.random_design(IDS, METHODS8, 337, "P1")
    with pytest.raises(BadInput, match="at least 2 methods"):
        P.random_design(IDS, ["m0"], 1, "P1")
    with pytest.raises(BadInput, match="seed"):
        P.full_design(IDS, METHODS8, "P1", seed=-1)


# ---------------------------------------------------------------------------
# the posterior


def _answers(truth, n, seed):
    """Thurstone answers (TrueSkill units: P(a over b) = Phi(d)) on random pairs."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        i = int(rng.integers(truth.shape[0]))
        a, b = rng.choice(truth.shape[1], 2, replace=False)
        win = a if rng.random() < st.norm.cdf(truth[i, a] - truth[i, b]) else b
        out.append({"identity": IDS[i], "left": METHODS8[a], "right": METHODS8[b],
                    "chosen": METHODS8[win]})
    return out


def test_one_answer_from_the_prior_is_the_trueskill_update():
    # Hand check: prior N(0, 0.5) each; c^2 = 1 + 0.5 + 0.5 = 2, z = 0,
    # psi(0) = phi(0) / Phi(0) = 0.79788, lambda(0) = psi(0)^2 = 0.63662:
    # winner mean 0.5 / sqrt(2) * 0.79788 = 0.28209, variance 0.5 (1 - 0.5 / 2 * 0.63662) = 0.42042.
    post = P.posterior([{"identity": "x", "left": "a", "right": "b", "chosen": "b"}], ["x"], ["a", "b"])
    assert post.mean[0].tolist() == pytest.approx([-0.28209, 0.28209], abs=1e-5)
    assert post.var[0].tolist() == pytest.approx([0.42042, 0.42042], abs=1e-5)


def _serial_ep(games, k, sweeps=500):
    """An independent EP for one identity: one site per answer (copies not merged),
    updated one at a time (serial schedule) on a posterior recomputed from scratch."""
    tau, nu = np.zeros(len(games)), np.zeros(len(games))
    U = np.zeros((len(games), k))
    for j, (w, l) in enumerate(games):
        U[j, w], U[j, l] = 1.0, -1.0

    def post():
        lam = np.eye(k) / P.PRIOR_VAR + (U.T * tau) @ U
        cov = np.linalg.inv(lam)
        return cov @ (U.T @ nu), cov

    for _ in range(sweeps):
        biggest = 0.0
        for j in range(len(games)):
            mean, cov = post()
            vu, mu = U[j] @ cov @ U[j], U[j] @ mean
            t_cav, n_cav = 1 / vu - tau[j], mu / vu - nu[j]
            vc, mc = 1 / t_cav, n_cav / t_cav
            z = mc / math.sqrt(1 + vc)
            psi = math.exp(-z * z / 2) / math.sqrt(2 * math.pi) / (0.5 * (1 + math.erf(z / math.sqrt(2))))
            m_new = mc + vc * psi / math.sqrt(1 + vc)
            v_new = vc - vc * vc * psi * (psi + z) / (1 + vc)
            new_tau, new_nu = 1 / v_new - t_cav, m_new / v_new - n_cav
            biggest = max(biggest, abs(new_tau - tau[j]), abs(new_nu - nu[j]))
            tau[j], nu[j] = new_tau, new_nu
        if biggest < 1e-13:
            break
    return post()


def test_posterior_equals_a_serial_ep_with_one_site_per_answer():
    truth = np.random.default_rng(0).normal(0, 1, (1, 4))
    ans = _answers(truth, 40, seed=1)            # 40 answers on 6 pairs: repeated games
    post = P.posterior(ans, IDS[:1], METHODS8[:4], tol=1e-13)
    games = P.answers_to_games(ans, IDS[:1], METHODS8[:4])
    assert len(games) == 40 and len(np.unique(games, axis=0)) < 13
    mean, cov = _serial_ep(games.tolist(), 4)
    # measured agreement ~1e-15
    assert np.abs(post.mean[0] - mean).max() < 1e-8
    assert np.abs(post.cov[0] - cov).max() < 1e-8


def test_gain_later_on_is_the_expected_kl_of_the_whole_posterior():
    # After some answers, one more answer from the one-answer EP update: compare the
    # closed form (along u) with the KL of the full Gaussians, the update done by hand.
    truth = np.random.default_rng(4).normal(0, 1, (1, 4))
    post = P.posterior(_answers(truth, 30, seed=2), IDS[:1], METHODS8[:4])
    m0, c0 = post.mean[0], post.cov[0]
    a, b = 1, 3
    u = np.zeros(4)
    u[a], u[b] = 1.0, -1.0
    v, d = u @ c0 @ u, u @ m0
    expected = 0.0
    for sign in (1.0, -1.0):
        z = sign * d / math.sqrt(1 + v)
        p = st.norm.cdf(z)
        psi = st.norm.pdf(z) / p
        gain_m = sign * v / math.sqrt(1 + v) * psi                 # change of the mean along u
        shrink = v / (1 + v) * psi * (psi + z)                     # relative change of its variance
        cu = c0 @ u
        m1 = m0 + cu * gain_m / v
        c1 = c0 - np.outer(cu, cu) * shrink / v
        expected += p * _kl(m1, c1, m0, c0)
    assert P.expected_information_gain(post)[0, a, b] == pytest.approx(expected, rel=1e-9)


def test_posterior_is_a_function_of_the_answers_alone():
    truth = np.random.default_rng(2).normal(0, 1, (12, 8))
    ans = _answers(truth, 600, seed=3)
    a = P.posterior(ans, IDS, METHODS8)
    shuffled = [ans[j] for j in np.random.default_rng(9).permutation(len(ans))]
    b = P.posterior(shuffled, IDS, METHODS8)
    assert np.array_equal(a.mean, b.mean) and np.array_equal(a.var, b.var)
    assert P.asap_batch(a, 50, seed=4) == P.asap_batch(b, 50, seed=4)
    # and it learns: the posterior order follows the truth (measured Spearman 0.91 at 600 answers)
    rho = st.spearmanr(a.jod().ravel(), (truth - truth.mean(axis=1, keepdims=True)).ravel()).statistic
    assert rho > 0.6


def test_bad_answers_are_named():
    with pytest.raises(BadInput, match="identity 'nope'"):
        P.posterior([{"identity": "nope", "left": "m0", "right": "m1", "chosen": "m0"}], IDS, METHODS8)
    with pytest.raises(BadInput, match="neither left nor right"):
        P.posterior([{"identity": "id00", "left": "m0", "right": "m1", "chosen": "m2"}], IDS, METHODS8)
    with pytest.raises(BadInput, match="has no 'chosen'"):
        P.posterior([{"identity": "id00", "left": "m0", "right": "m1"}], IDS, METHODS8)


# ---------------------------------------------------------------------------
# expected information gain and batches


def _kl(m1, c1, m0, c0):
    """KL(N(m1, c1) || N(m0, c0)) of two multivariate Gaussians."""
    inv0 = np.linalg.inv(c0)
    d = m1 - m0
    return 0.5 * (np.trace(inv0 @ c1) + d @ inv0 @ d - len(m1)
                  + np.linalg.slogdet(c0)[1] - np.linalg.slogdet(c1)[1])


def test_gain_from_the_prior_is_the_expected_kl_of_the_two_outcomes():
    # With no answers yet, EP after one answer is exact moment matching (one factor):
    # compute it with posterior() and take the expected KL of the whole 3-d Gaussians.
    fresh = P.posterior([], ["x"], ["a", "b", "c"])
    gain = P.expected_information_gain(fresh)
    after = [P.posterior([{"identity": "x", "left": "a", "right": "b", "chosen": w}], ["x"], ["a", "b", "c"])
             for w in ("a", "b")]
    kl = [_kl(p.mean[0], p.cov[0], fresh.mean[0], fresh.cov[0]) for p in after]
    assert gain[0, 0, 1] == pytest.approx(0.5 * kl[0] + 0.5 * kl[1], rel=1e-9)
    assert np.allclose(gain[0], gain[0].T) and np.all(np.diag(gain[0]) == 0)


def test_gain_prefers_uncertain_and_close_pairs():
    ans = [{"identity": "x", "left": "a", "right": "b", "chosen": "a"}] * 30
    post = P.posterior(ans, ["x"], ["a", "b", "c", "d"])
    g = P.expected_information_gain(post)[0]
    assert g[0, 1] < g[2, 3]            # a-b asked 30 times, c-d never


def test_first_batch_is_a_spanning_tree_per_identity():
    post = P.posterior([], IDS, METHODS8)
    batch = P.asap_batch(post, 12 * 7, seed=3)
    for identity in IDS:
        edges = [(p.left, p.right) for p in batch if p.identity == identity]
        assert len(edges) == 7
        # connected: a union-find over the 7 edges joins all 8 methods
        parent = {m: m for m in METHODS8}

        def find(x):
            while parent[x] != x:
                x = parent[x]
            return x
        for a, b in edges:
            parent[find(a)] = find(b)
        assert len({find(m) for m in METHODS8}) == 1
    assert batch != P.asap_batch(post, 12 * 7, seed=3, batch=1)


def test_a_batch_for_200_participants_is_distinct_and_takes_milliseconds():
    truth = np.random.default_rng(5).normal(0, 1, (12, 8))
    post = P.posterior(_answers(truth, 2000, seed=6), IDS, METHODS8)
    batch = P.asap_batch(post, 200, seed=1)
    assert len(batch) == 200 and len({_key(p) for p in batch}) == 200
    # beyond every pair (336) the list starts again
    assert len({_key(p) for p in P.asap_batch(post, 400, seed=1)}) == 336
    best = math.inf
    for _ in range(5):
        t = time.perf_counter()
        P.asap_batch(post, 200, seed=1)
        best = min(best, time.perf_counter() - t)
    # measured 2-3 ms on an idle core of this 2-core machine (up to ~11 ms under load)
    assert best < 0.05, best
    with pytest.raises(BadInput, match="positive integer"):
        P.asap_batch(post, 0)


def test_the_docstring_examples_run():
    import doctest
    assert doctest.testmod(P).failed == 0
