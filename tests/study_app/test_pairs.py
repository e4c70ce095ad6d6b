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


def _ep_one_message_per_answer(games, n_players, sweeps=3000):
    """An independent EP: one message pair per answer (not per distinct game), loops
    over the answers for the marginals, the TrueSkill demo's parallel schedule."""
    prior_prec = 1 / P.PRIOR_VAR
    ps, ms = np.full(n_players, prior_prec), np.zeros(n_players)
    pgs, mgs = np.zeros((len(games), 2)), np.zeros((len(games), 2))
    for _ in range(sweeps):
        new_pgs, new_mgs = pgs.copy(), mgs.copy()
        for g, (w, l) in enumerate(games):
            psg = [ps[w] - pgs[g, 0], ps[l] - pgs[g, 1]]
            msg = [(ps[w] * ms[w] - pgs[g, 0] * mgs[g, 0]) / psg[0],
                   (ps[l] * ms[l] - pgs[g, 1] * mgs[g, 1]) / psg[1]]
            vgt = 1 + 1 / psg[0] + 1 / psg[1]
            mgt = msg[0] - msg[1]
            z = mgt / math.sqrt(vgt)
            psi = math.exp(-z * z / 2) / math.sqrt(2 * math.pi) / (0.5 * (1 + math.erf(z / math.sqrt(2))))
            lam = psi * (psi + z)
            mt, pt = mgt + math.sqrt(vgt) * psi, 1 / (vgt * (1 - lam))
            ptg = pt - 1 / vgt
            mtg = (mt * pt - mgt / vgt) / ptg
            new_pgs[g] = [1 / (1 + 1 / ptg + 1 / psg[1]), 1 / (1 + 1 / ptg + 1 / psg[0])]
            new_mgs[g] = [mtg + msg[1], -mtg + msg[0]]
        pgs, mgs = new_pgs, new_mgs
        new_ps, acc = np.full(n_players, prior_prec), np.zeros(n_players)
        for g, (w, l) in enumerate(games):
            new_ps[w] += pgs[g, 0]
            new_ps[l] += pgs[g, 1]
            acc[w] += pgs[g, 0] * mgs[g, 0]
            acc[l] += pgs[g, 1] * mgs[g, 1]
        done = np.abs(acc / new_ps - ms).max() < 1e-12
        ps, ms = new_ps, acc / new_ps
        if done:
            break
    return ms, 1 / ps


def test_posterior_equals_an_ep_with_one_message_per_answer():
    truth = np.random.default_rng(0).normal(0, 1, (2, 4))
    ans = _answers(truth, 60, seed=1)            # 60 answers on 12 pairs: repeated games
    post = P.posterior(ans, IDS[:2], METHODS8[:4], tol=1e-13)
    games = P.answers_to_games(ans, IDS[:2], METHODS8[:4])
    assert len(games) == 60 and len(np.unique(games, axis=0)) < 30
    m, v = _ep_one_message_per_answer(games.tolist(), 8)
    # measured agreement 3e-12 (means), 4e-15 (variances)
    assert np.abs(post.mean.ravel() - m).max() < 1e-8
    assert np.abs(post.var.ravel() - v).max() < 1e-8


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


def _kl(m1, v1, m0, v0):
    return 0.5 * (np.log(v0 / v1) + v1 / v0 + (m1 - m0) ** 2 / v0 - 1)


def test_gain_from_the_prior_is_the_expected_kl_of_the_two_outcomes():
    # With no answers yet, the posterior after one answer is exact (one factor):
    # compute it with posterior() and take the expected KL by hand.
    fresh = P.posterior([], ["x"], ["a", "b", "c"])
    gain = P.expected_information_gain(fresh)
    after = [P.posterior([{"identity": "x", "left": "a", "right": "b", "chosen": w}], ["x"], ["a", "b", "c"])
             for w in ("a", "b")]
    kl = [_kl(p.mean[0], p.var[0], fresh.mean[0], fresh.var[0]).sum() for p in after]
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
