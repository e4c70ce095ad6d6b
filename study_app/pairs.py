"""Pair designs for pairwise-comparison (2AFC) trials: ``full``, ``random`` and ``asap``.

A pairwise trial shows two caricatures of one identity, ``(identity, left,
right)``, and the participant picks the better one.  Three designs choose the
pairs:

* ``full``: every pair of methods of every identity, in a seeded random order
  per participant (``len(identities) * k (k - 1) / 2`` trials);
* ``random``: a seeded sample of ``n`` distinct pairs per participant, spread
  evenly over the identities;
* ``asap``: active sampling (Mikhailiuk, Wilmot, Perez-Ortiz, Yue & Mantiuk,
  ICPR 2020, "Active Sampling for Pairwise Comparisons via Approximate Message
  Passing and Information Gain Maximization", code at gfxdisp/asap).  A
  Gaussian posterior per identity over the methods' scores is computed from
  every stored answer by expectation propagation on TrueSkill's model (a full
  covariance per identity where asap keeps one variance per score, see
  :func:`ep_solve`); each candidate pair's expected information gain is the
  expected KL divergence between the posterior after its answer and the
  current one (:func:`expected_information_gain`); a batch of pairs for many
  participants at once is made of maximum-gain spanning trees, one per identity
  and round (:func:`asap_batch`), so that concurrent participants get
  different pairs that together connect every method of every identity.

The module is pure numpy/scipy and imports nothing else of the study app: the
benchmark (``benchmarks/pairwise.py``) runs it standalone.  The asap state is a
function of the stored answers alone: :func:`posterior` rebuilds it from a
list of answers (in any order: they are sorted first), and every random choice
takes a seed, so two servers holding the same answers serve the same batch.

Left/right: every design returns pairs already oriented (which method is shown
on the left) by a seeded coin per pair, so that positions are balanced in
expectation; the trial type may re-balance them per participant.

Units: the posterior's scores are in TrueSkill units, in which a difference
``d`` of the true scores is chosen with probability ``Phi(d)`` (performance-
difference noise of variance 1, as in asap's solver).  The analysis reports
JOD, in which ``d`` JOD is chosen with probability ``Phi(d / 1.4826)``
(1 JOD = 75 %); :meth:`Posterior.jod` converts.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from itertools import combinations

import numpy as np
from scipy.special import log_ndtr, ndtr

from caristudy_common.errors import BadInput

#: The designs a study file may name, each with its description.
DESIGNS = {
    "full": "every pair of methods of every identity, shuffled per participant (seeded)",
    "random": "a seeded sample of `pairs` distinct pairs per participant, spread over the identities",
    "asap": "active sampling: the pairs with the largest expected information gain under a "
            "TrueSkill posterior per identity, batched by maximum-gain spanning trees "
            "(Mikhailiuk et al., ICPR 2020)",
}
#: Prior variance of every score (asap's ``pv = 0.5``; prior mean 0).
PRIOR_VAR = 0.5
#: Variance of the noise on a performance difference (asap's full solver: ``vgt = 1 + ...``).
NOISE_VAR = 1.0
#: JOD per TrueSkill unit: Phi(1 / 1.4826) = 0.75, i.e. 1 JOD = 75 % preference (pwcmp).
JOD_PER_UNIT = 1.4826
_EP_TOL = 1e-9
_EP_MAX_ITER = 2000


@dataclass(frozen=True)
class Pair:
    """One trial's pair: the identity and the methods shown on the left and on the right."""
    identity: str
    left: str
    right: str


# ---------------------------------------------------------------------------
# Seeds


def _rng(seed: int, *keys) -> np.random.Generator:
    """A generator for ``seed`` and any number of string/int keys (a participant id,
    a batch number): the same keys give the same stream on every machine."""
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise BadInput(f"seed must be a non-negative integer, got {seed!r}")
    words = [int(seed)]
    for key in keys:
        digest = hashlib.sha256(str(key).encode("utf-8")).digest()
        words.extend(int.from_bytes(digest[i:i + 4], "little") for i in range(0, 16, 4))
    return np.random.default_rng(np.random.SeedSequence(words))


def _check_design(identities, methods) -> tuple[tuple[str, ...], tuple[str, ...]]:
    identities, methods = tuple(identities), tuple(methods)
    if len(methods) < 2:
        raise BadInput(f"a pairwise design needs at least 2 methods, got {list(methods)}")
    if len(set(methods)) != len(methods):
        raise BadInput(f"methods must be distinct, got {list(methods)}")
    if not identities:
        raise BadInput("a pairwise design needs at least one identity")
    if len(set(identities)) != len(identities):
        raise BadInput(f"identities must be distinct, got {list(identities)}")
    return identities, methods


def _orient(identity: str, a: str, b: str, rng: np.random.Generator) -> Pair:
    return Pair(identity, a, b) if rng.random() < 0.5 else Pair(identity, b, a)


def all_pairs(identities, methods) -> list[tuple[str, str, str]]:
    """Every unordered pair ``(identity, a, b)`` (``a`` before ``b`` in the method order).

    >>> len(all_pairs(["i1", "i2"], ["m1", "m2", "m3"]))
    6
    """
    identities, methods = _check_design(identities, methods)
    return [(i, a, b) for i in identities for a, b in combinations(methods, 2)]


# ---------------------------------------------------------------------------
# full and random designs


def full_design(identities, methods, participant, seed: int = 0) -> list[Pair]:
    """Every pair of every identity, in a seeded order of the participant's own.

    Parameters
    ----------
    identities, methods : sequence of str
        The study's identities and methods.
    participant : str or int
        The participant's id (or sequence number): with ``seed`` it fixes the order.
    seed : int
        The study's seed.

    Returns
    -------
    list of Pair
        ``len(identities) * k (k - 1) / 2`` pairs, each oriented by a seeded coin.

    >>> trials = full_design(["i1", "i2"], ["a", "b", "c"], "P1", seed=3)
    >>> len(trials), trials == full_design(["i1", "i2"], ["a", "b", "c"], "P1", seed=3)
    (6, True)
    """
    pairs = all_pairs(identities, methods)
    rng = _rng(seed, "full", participant)
    order = rng.permutation(len(pairs))
    return [_orient(*pairs[j], rng) for j in order]


def random_design(identities, methods, n: int, participant, seed: int = 0) -> list[Pair]:
    """``n`` distinct pairs for one participant, a seeded sample spread over the identities.

    Identities are visited in rounds (a seeded permutation of all of them per
    round), and each visit draws one of that identity's pairs not yet drawn, so
    that no identity gets two pairs more than another.

    >>> trials = random_design(["i1", "i2", "i3"], ["a", "b", "c"], 4, "P1", seed=0)
    >>> len(trials), len({(t.identity, frozenset((t.left, t.right))) for t in trials})
    (4, 4)
    """
    identities, methods = _check_design(identities, methods)
    per_identity = len(methods) * (len(methods) - 1) // 2
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or not 1 <= n <= per_identity * len(identities):
        raise BadInput(f"pairs must be an integer from 1 to {per_identity * len(identities)} "
                       f"(every pair of {len(identities)} identities x {len(methods)} methods), got {n!r}")
    rng = _rng(seed, "random", participant)
    left = {i: [tuple(p) for p in rng.permutation(list(combinations(methods, 2)))] for i in identities}
    out: list[Pair] = []
    while len(out) < n:
        for j in rng.permutation(len(identities)):
            identity = identities[j]
            if left[identity] and len(out) < n:
                a, b = left[identity].pop()
                out.append(_orient(identity, a, b, rng))
    return out


# ---------------------------------------------------------------------------
# asap: the posterior


@dataclass(frozen=True)
class Posterior:
    """Gaussian posterior of every identity's method scores, in TrueSkill units.

    ``mean[i, m]`` and ``cov[i, m, n]`` for ``identities[i]`` and ``methods[m]``
    (identities are independent: one ``k x k`` covariance each); ``var`` its
    diagonal; ``n_answers`` the answers it comes from; ``iterations`` the EP
    sweeps run.
    """
    identities: tuple[str, ...]
    methods: tuple[str, ...]
    mean: np.ndarray
    cov: np.ndarray
    n_answers: int
    iterations: int

    @property
    def var(self) -> np.ndarray:
        return np.diagonal(self.cov, axis1=1, axis2=2)

    def jod(self) -> np.ndarray:
        """Posterior means in JOD (1 JOD = 75 % preference), centred per identity."""
        m = self.mean * JOD_PER_UNIT
        return m - m.mean(axis=1, keepdims=True)


def _field(answer, name):
    if isinstance(answer, dict):
        if name not in answer:
            raise BadInput(f"answer {answer!r} has no {name!r}")
        return answer[name]
    if not hasattr(answer, name):
        raise BadInput(f"answer {answer!r} has no {name!r}")
    return getattr(answer, name)


def answers_to_games(answers, identities, methods) -> np.ndarray:
    """Answers (mappings or objects with ``identity``, ``left``, ``right``, ``chosen``, as
    the rows of ``pairwise.csv``) -> an ``(n, 2)`` int array of (winner, loser) players,
    player ``i * k + m`` being method ``m`` of identity ``i``, sorted (so that the
    posterior does not depend on the answers' order).  BadInput names a bad answer."""
    identities, methods = _check_design(identities, methods)
    ident = {v: i for i, v in enumerate(identities)}
    meth = {v: m for m, v in enumerate(methods)}
    k = len(methods)
    games = []
    for answer in answers:
        identity, left, right, chosen = (_field(answer, f) for f in ("identity", "left", "right", "chosen"))
        if identity not in ident:
            raise BadInput(f"answer {answer!r}: identity {identity!r} is not one of the study's")
        for v in (left, right):
            if v not in meth:
                raise BadInput(f"answer {answer!r}: method {v!r} is not one of the study's")
        if left == right:
            raise BadInput(f"answer {answer!r}: left and right are the same method")
        if chosen not in (left, right):
            raise BadInput(f"answer {answer!r}: chosen {chosen!r} is neither left nor right")
        loser = right if chosen == left else left
        base = ident[identity] * k
        games.append((base + meth[chosen], base + meth[loser]))
    g = np.array(games, dtype=np.int64).reshape(-1, 2)
    if len(g):
        g = g[np.lexsort((g[:, 1], g[:, 0]))]
    return g


def _psi_lambda(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """psi(z) = phi(z) / Phi(z) and lambda(z) = psi (psi + z), stable for very negative z."""
    psi = np.exp(-0.5 * z * z - 0.5 * np.log(2 * np.pi) - log_ndtr(z))
    lam = psi * (psi + z)
    return psi, np.clip(lam, 0.0, 1.0 - 1e-12)


def _assemble(n_id, k, prior_var, onehot, UU, U, weight_tau, weight_nu):
    """The posterior (means, covariances) of every identity from the sites' weights.
    ``onehot`` (games x identities) says whose game each is; ``UU`` the games' u u'."""
    lam = (onehot.T @ (weight_tau[:, None] * UU)).reshape(n_id, k, k) + np.eye(k) / prior_var
    eta = onehot.T @ (weight_nu[:, None] * U)
    cov = np.linalg.inv(lam)
    return np.einsum("ijk,ik->ij", cov, eta), cov


def ep_solve(games: np.ndarray, n_identities: int, k: int, prior_var: float = PRIOR_VAR,
             tol: float = _EP_TOL, max_iter: int = _EP_MAX_ITER):
    """Expectation propagation for the scores of every identity: means, covariances, sweeps.

    The model is TrueSkill's as gfxdisp/asap solves it (``ts_solve_fast.m``,
    ``TrueSkillSolver.solve``): scores ``s ~ N(0, prior_var I)``; an answer
    choosing ``w`` over ``l`` has the likelihood ``Phi(s_w - s_l)`` (a
    performance difference with noise of variance 1, truncated at 0).  asap's
    message passing keeps a fully factorised posterior (one variance per
    score); here each identity keeps a full ``k x k`` Gaussian (EP with one
    Gaussian site per answer along ``e_w - e_l``, as EP for probit models,
    Minka 2001), because scores are identified only up to a common level: their
    differences are known long before the level, and only a full covariance
    says so (factorised marginals then stay wide and make the information gain
    ask the same pairs again and again).  One EP step for one answer from the
    prior is TrueSkill's update (see the tests).

    Sites of copies of one answer (same winner, same loser) start equal and are
    updated from the same posterior, so they stay equal: one site per distinct
    game, counted ``count`` times.  All sites are updated in parallel each sweep,
    damped by half whenever the largest change grows, until it is below ``tol``.

    Parameters
    ----------
    games : (n, 2) int array
        (winner, loser) players, player ``i * k + m`` = method ``m`` of identity ``i``.
    n_identities, k : int
    prior_var, tol, max_iter : float, float, int

    Returns
    -------
    mean : (n_identities, k)
    cov : (n_identities, k, k)
    iterations : int
    """
    g = np.asarray(games, dtype=np.int64).reshape(-1, 2)
    if not len(g):
        return np.zeros((n_identities, k)), np.broadcast_to(np.eye(k) * prior_var,
                                                            (n_identities, k, k)).copy(), 0
    g, count = np.unique(g, axis=0, return_counts=True)
    count = count.astype(float)
    ident = g[:, 0] // k
    rows = np.arange(len(g))
    U = np.zeros((len(g), k))
    U[rows, g[:, 0] % k] = 1.0
    U[rows, g[:, 1] % k] = -1.0
    UU = (U[:, :, None] * U[:, None, :]).reshape(len(g), k * k)
    onehot = np.zeros((len(g), n_identities))
    onehot[rows, ident] = 1.0
    tau, nu = np.zeros(len(g)), np.zeros(len(g))   # site precision and precision-mean along U
    damp, last = 1.0, np.inf
    it = 0
    for it in range(1, max_iter + 1):
        mean, cov = _assemble(n_identities, k, prior_var, onehot, UU, U, count * tau, count * nu)
        cg = cov[ident]
        vu = np.einsum("gj,gjk,gk->g", U, cg, U)
        mu = np.einsum("gj,gj->g", U, mean[ident])
        # cavity: the posterior along U without one copy of the site
        t_cav = 1.0 / vu - tau
        ok = t_cav > 0
        t_cav = np.where(ok, t_cav, 1.0)
        n_cav = mu / vu - nu
        v_c, m_c = 1.0 / t_cav, n_cav / t_cav
        # tilted moments of cavity x Phi(t), t ~ N(m_c, v_c), noise variance 1
        sc = np.sqrt(NOISE_VAR + v_c)
        psi, lam = _psi_lambda(m_c / sc)
        m_new = m_c + v_c * psi / sc
        v_new = v_c * (1.0 - v_c * lam / (NOISE_VAR + v_c))
        tau_new = np.where(ok, 1.0 / v_new - t_cav, tau)
        nu_new = np.where(ok, m_new / v_new - n_cav, nu)
        change = max(np.abs(tau_new - tau).max(), np.abs(nu_new - nu).max())
        if change > last:
            damp = max(damp * 0.5, 1.0 / 64)
        last = change
        tau = tau + damp * (tau_new - tau)
        nu = nu + damp * (nu_new - nu)
        if change < tol:
            break
    mean, cov = _assemble(n_identities, k, prior_var, onehot, UU, U, count * tau, count * nu)
    return mean, cov, it


def posterior(answers, identities, methods, prior_var: float = PRIOR_VAR,
              tol: float = _EP_TOL) -> Posterior:
    """The asap state rebuilt from the stored answers alone.

    Identities are independent blocks (no pair crosses two identities, as
    asap's ``PwcmpASAPScheduler`` blocks).  The cost grows with the number of
    distinct (identity, winner, loser) games, at most ``len(identities) k (k - 1)``,
    not with the number of answers.

    >>> post = posterior([{"identity": "i1", "left": "a", "right": "b", "chosen": "a"}],
    ...                  ["i1"], ["a", "b", "c"])
    >>> bool(post.mean[0, 0] > 0 > post.mean[0, 1]), round(float(post.mean[0, 2]), 6)
    (True, 0.0)
    """
    identities, methods = _check_design(identities, methods)
    if not prior_var > 0:
        raise BadInput(f"prior_var must be positive, got {prior_var!r}")
    games = answers_to_games(answers, identities, methods)
    mean, cov, it = ep_solve(games, len(identities), len(methods), prior_var, tol=tol)
    return Posterior(identities, methods, mean, cov, len(games), it)


# ---------------------------------------------------------------------------
# asap: expected information gain and batches


def _kl(m1, v1, m0, v0):
    """KL(N(m1, v1) || N(m0, v0)), elementwise."""
    return 0.5 * (np.log(v0 / v1) + v1 / v0 + (m1 - m0) ** 2 / v0 - 1.0)


def expected_information_gain(post: Posterior) -> np.ndarray:
    """``gain[i, a, b]``: the expected information gain of comparing methods ``a`` and ``b``
    of identity ``i`` next (symmetric in ``a, b``; 0 on the diagonal), in nats.

    ``gain = P(a > b) KL(post | a > b || post) + P(b > a) KL(post | b > a || post)``
    with ``P(a > b) = Phi((mu_a - mu_b) / sqrt(1 + v))``, as asap's
    ``compute_information_gain_mat``, where ``v = u' Sigma u`` is the posterior
    variance of the difference ``u' s = s_a - s_b`` (asap: ``v_a + v_b``, its
    factorised posterior having no covariance).  The posterior after one more
    answer is the one-answer EP (assumed-density) update, TrueSkill's update
    (asap's ``solve_approx``, here with the solver's noise variance 1: asap's
    approx path uses 2).  One answer changes a Gaussian only along ``u``, so the
    KL between the whole posteriors after and before equals the KL of the
    one-dimensional distributions of ``u' s``: exact, in closed form, and all pairs
    of all identities in one vectorised step.
    """
    mu, cov = post.mean, post.cov
    var = np.diagonal(cov, axis1=1, axis2=2)
    m = mu[:, :, None] - mu[:, None, :]
    v = var[:, :, None] + var[:, None, :] - 2.0 * cov
    k = mu.shape[1]
    eye = np.eye(k, dtype=bool)
    v = np.where(eye[None], 1.0, np.maximum(v, 1e-300))
    c2 = NOISE_VAR + v
    c = np.sqrt(c2)
    z = m / c
    p_ab = ndtr(z)

    def gain_if(zz, sign):
        # sign +1: a beats b; -1: b beats a.  zz = sign * (mu_a - mu_b) / c
        psi, lam = _psi_lambda(zz)
        return _kl(m + sign * v / c * psi, v * (1.0 - v / c2 * lam), m, v)

    gain = p_ab * gain_if(z, 1.0) + (1.0 - p_ab) * gain_if(-z, -1.0)
    gain[:, eye] = 0.0
    return gain


def _find(par: list[int], x: int) -> int:
    while par[x] != x:
        par[x] = par[par[x]]
        x = par[x]
    return x


def asap_batch(post: Posterior, n: int, seed: int = 0, batch: int = 0) -> list[Pair]:
    """The next ``n`` pairs to hand out, for ``n`` participants at once.

    For every identity, the pairs are split into successive edge-disjoint
    spanning trees of maximum total expected information gain (Kruskal on the
    pairs by decreasing gain; each pair goes to the first round whose tree it
    does not close a cycle in).  asap's batch mode takes the minimum spanning
    tree of ``1 / gain`` (``compute_minimum_spanning_tree``): the same tree, since
    a spanning tree depends only on the order of the weights.  Its later rounds
    are the trees of the pairs left, so that many participants at once get
    different pairs.  The batch lists round 1 of every identity, then round 2,
    and so on, each round by decreasing gain; beyond every pair of every
    identity it starts again.  Ties (every pair of a fresh study) are broken by
    a seeded random order, so the first batch is a random spanning tree per
    identity, like asap's first batch.

    Parameters
    ----------
    post : Posterior
    n : int
        Pairs wanted (>= 1).
    seed : int
        The study's seed.
    batch : int
        A number that changes from one batch to the next (e.g. ``post.n_answers``)
        so that ties are broken afresh.

    Returns
    -------
    list of Pair
        ``n`` pairs, each oriented by a seeded coin.

    >>> post = posterior([], ["i1", "i2"], ["a", "b", "c", "d"])
    >>> pairs = asap_batch(post, 12, seed=1)
    >>> len({(p.identity, frozenset((p.left, p.right))) for p in pairs})
    12
    """
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
        raise BadInput(f"the number of pairs wanted must be a positive integer, got {n!r}")
    gain = expected_information_gain(post)
    n_id, k = gain.shape[0], gain.shape[1]
    rng = _rng(seed, "asap", batch)
    ia, ib = np.triu_indices(k, 1)
    g = gain[:, ia, ib]                                     # (n_id, P)
    tiebreak = rng.random(g.shape)
    # per identity: pairs by decreasing gain, ties by the seeded draw
    order = np.array([np.lexsort((tiebreak[i], -g[i])) for i in range(n_id)])
    rounds = np.empty_like(order)
    for i in range(n_id):
        parents: list[list[int]] = []                      # union-find per round
        for e in order[i]:
            a, b = int(ia[e]), int(ib[e])
            r = 0
            while True:
                if r == len(parents):
                    parents.append(list(range(k)))
                par = parents[r]
                ra, rb = _find(par, a), _find(par, b)
                if ra != rb:
                    par[ra] = rb
                    rounds[i, e] = r
                    break
                r += 1
    # the whole list: by round, then decreasing gain, then the seeded draw
    ids = np.repeat(np.arange(n_id), g.shape[1])
    edges = np.tile(np.arange(g.shape[1]), n_id)
    key = np.lexsort((tiebreak.ravel(), -g.ravel(), rounds.ravel()))
    ids, edges = ids[key], edges[key]
    out: list[Pair] = []
    while len(out) < n:
        for i, e in zip(ids.tolist(), edges.tolist()):
            if len(out) == n:
                break
            out.append(_orient(post.identities[i], post.methods[ia[e]], post.methods[ib[e]], rng))
    return out
