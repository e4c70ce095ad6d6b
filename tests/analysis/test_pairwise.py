"""Pairwise scaling (analysis/pairwise.py): JOD against an independent implementation
of pwcmp's published formulas, hand checks, bootstrap, Bradley-Terry, triads, figure."""
import json
import math

import numpy as np
import pandas as pd
import pytest
import scipy.optimize as opt
import scipy.stats as st

from analysis import pairwise as pw
from caristudy_common.contract import PAIRWISE_COLUMNS
from caristudy_common.errors import BadInput


# ---------------------------------------------------------------------------
# An independent implementation of pw_scale (pwcmp, mantiuk/pwcmp pw_scale.m, the
# loop form of its Gaussian prior as in commit 80ab538), in probability space with
# plain loops, minimised without derivatives (Nelder-Mead) from zero.


def _pwcmp_reference(D):
    D = np.array(D, dtype=float)
    n = len(D)
    S = D + D.T
    sigma = 1.4826
    # unanimous answers moved one vote to the other side (D_wUA)
    Dw = D.copy()
    for i in range(n):
        for j in range(n):
            if S[i, j] > 0 and (D[i, j] > 0) != (D[j, i] > 0):
                Dw[i, j] = 1.0 if D[i, j] == 0 else D[i, j] - 1.0
    compared = [(i, j) for j in range(n) for i in range(n) if S[i, j] > 0]   # column-major as MATLAB

    def objective(q):
        prob = [0.5 * (1 + math.erf((q[i] - q[j]) / (sigma * math.sqrt(2)))) for i, j in compared]
        total = 0.0
        for (i, j), p in zip(compared, prob):
            total += math.log(p ** D[i, j] * (1 - p) ** D[j, i])
        prior = [0.0] * len(compared)
        for zz, hh in compared:
            nn, kk = S[zz, hh], Dw[zz, hh]
            aux = [p ** kk * (1 - p) ** (nn - kk) for p in prob]
            for a in range(len(compared)):
                prior[a] += aux[a] / sum(aux)
        total += sum(math.log(x + 0.1) for x in prior)
        return -total + 0.01 * np.mean(q) ** 2

    res = opt.minimize(objective, np.zeros(n), method="Nelder-Mead",
                       options={"xatol": 1e-10, "fatol": 1e-14, "maxiter": 40000, "maxfev": 40000})
    return res.x - res.x.mean()


@pytest.mark.parametrize("D", [
    # 3 conditions, complete design, one unanimous pair (0 over 2: 5 to 0)
    [[0, 3, 5], [1, 0, 2], [0, 2, 0]],
    # 4 conditions, incomplete (1 and 3 never compared), one unanimous pair
    [[0, 4, 2, 3], [2, 0, 3, 0], [1, 1, 0, 2], [0, 0, 3, 0]],
])
def test_jod_equals_an_independent_implementation_of_pwcmp(D):
    ours, comps = pw.pw_scale(D)
    ref = _pwcmp_reference(D)
    assert comps == 1
    # measured max differences 5e-9 and 2e-8 JOD; the bound is the 1e-4
    assert np.abs(ours - ref).max() < 1e-4, (ours, ref)


def test_two_conditions_three_to_one_is_one_jod():
    # Hand check: with two conditions the Gaussian prior is the same for every
    # distance (its two terms sum to 1), so the MLE solves Phi(d / 1.4826) = 3/4: d = 1.0000 JOD.
    q, _ = pw.pw_scale([[0, 3], [1, 0]])
    assert q[0] - q[1] == pytest.approx(1.4826 * st.norm.ppf(0.75), abs=1e-6)
    assert q[0] - q[1] == pytest.approx(1.0, abs=1e-4)
    q0, _ = pw.pw_scale([[0, 3], [1, 0]], prior="none")
    assert np.allclose(q, q0, atol=1e-6)


def test_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    D = rng.integers(0, 6, (6, 6))
    np.fill_diagonal(D, 0)
    _, r, c, dn, dt, nb, kb, _, _ = pw._prepare(D)
    q = rng.normal(size=6)
    f, g = pw._objective(q, r, c, dn, dt, nb, kb, True)
    num = opt.approx_fprime(q, lambda x: pw._objective(x, r, c, dn, dt, nb, kb, True)[0], 1e-7)
    assert np.abs(num - g).max() < 1e-4      # measured ~1e-6


def test_disconnected_graph_is_joined_as_pwcmp_joins_it():
    # {0, 1} and {2, 3} never compared across: the best of each is tied to the other's
    D = [[0, 3, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 3, 0]]
    q, comps = pw.pw_scale(D)
    assert comps == 2
    joined = np.array(D, dtype=float)
    joined[0, 3] = joined[3, 0] = 1.0            # conditions 0 and 3 are their components' best
    assert np.allclose(q, pw.pw_scale(joined)[0], atol=1e-6)
    assert q[0] == pytest.approx(q[3], abs=1e-4)


def test_pw_scale_refuses_bad_matrices():
    with pytest.raises(BadInput, match="square"):
        pw.pw_scale([[0, 1, 2]])
    with pytest.raises(BadInput, match="non-negative integers"):
        pw.pw_scale([[0, 1.5], [1, 0]])
    with pytest.raises(BadInput, match="prior"):
        pw.pw_scale([[0, 1], [1, 0]], prior="bounded")


# ---------------------------------------------------------------------------
# The analysis on simulated answers


def _simulate(truth, participants=30, seed=0, design="full"):
    """Thurstone observers: every pair of every identity once per participant."""
    rng = np.random.default_rng(seed)
    methods = list(truth.columns)
    rows = []
    for p in range(participants):
        t = 0
        for identity, scores in truth.iterrows():
            for a in range(len(methods)):
                for b in range(a + 1, len(methods)):
                    l, r = (methods[a], methods[b]) if rng.random() < 0.5 else (methods[b], methods[a])
                    pl = st.norm.cdf((scores[l] - scores[r]) / pw.SIGMA)
                    rows.append({"participant": f"P{p:03d}", "trial": t, "identity": identity, "left": l,
                                 "right": r, "chosen": l if rng.random() < pl else r, "rt_ms": 1500})
                    t += 1
    return pd.DataFrame(rows, columns=list(PAIRWISE_COLUMNS))


@pytest.fixture(scope="module")
def truth():
    return pd.DataFrame({"m1": [1.0, 0.8, 1.2], "m2": [0.0, 0.3, -0.2], "m3": [-1.0, -1.1, -1.0]},
                        index=["id01", "id02", "id03"])


@pytest.fixture(scope="module")
def result(truth):
    df = _simulate(truth, participants=30, seed=0)
    return df, pw.analyze_pairwise(df, ["m1", "m2", "m3"], bootstrap=20, seed=5)


def test_scores_recover_the_simulated_truth(truth, result):
    _, res = result
    pooled = res.stats["jod"]
    true_pooled = truth.mean() - truth.mean().mean()
    for m in truth.columns:
        # 90 answers a pair pooled over 3 identities: measured errors 0.12-0.20 JOD
        assert pooled[m] == pytest.approx(true_pooled[m], abs=0.3)
        assert res.stats["ci_low"][m] < pooled[m] < res.stats["ci_high"][m]
    for identity in truth.index:
        by = res.stats["by_identity"][identity]
        assert by["n_answers"] == 90
        assert max(by["jod"], key=by["jod"].get) == "m1"
        assert min(by["jod"], key=by["jod"].get) == "m3"
        assert sum(by["jod"].values()) == pytest.approx(0.0, abs=1e-6)


def test_the_stats_are_json_and_keyed_as_the_contract(result):
    _, res = result
    text = json.dumps(res.stats, allow_nan=False)
    back = json.loads(text)
    assert set(back["jod"]) == {"m1", "m2", "m3"}
    assert back["n_participants"] == 30 and back["n_answers"] == 30 * 9
    assert back["scaling"]["sigma"] == 1.4826 and back["scaling"]["prior"] == "gaussian"
    assert list(res.table.columns) == pw.TABLE_COLUMNS
    assert list(dict.fromkeys(res.table["scope"])) == ["pooled", "id01", "id02", "id03"]


def test_bootstrap_is_seeded_and_resamples_participants(truth, result):
    df, res = result
    again = pw.analyze_pairwise(df, ["m1", "m2", "m3"], bootstrap=20, seed=5)
    assert again.stats == res.stats
    other = pw.analyze_pairwise(df, ["m1", "m2", "m3"], bootstrap=20, seed=6)
    assert other.stats["ci_low"] != res.stats["ci_low"]
    # one participant only: every resample is that participant, the interval is the point
    one = pw.analyze_pairwise(df[df["participant"] == "P000"], ["m1", "m2", "m3"], bootstrap=10, seed=1)
    for m in ("m1", "m2", "m3"):
        assert one.stats["ci_low"][m] == pytest.approx(one.stats["jod"][m], abs=1e-5)


def test_bootstrap_samples_are_the_scaling_of_the_resamples(result):
    # the resamples are fitted from the point estimate (chord method): the same optimum
    # as a fit from zero of the resampled counts, drawn as analyze_pairwise draws them
    df, res = result
    checked, methods = pw.check_pairwise(df, ["m1", "m2", "m3"])
    people = sorted(df["participant"].unique())
    C = pw._counts(checked, methods, ["id01", "id02", "id03"], people)
    weights = np.random.default_rng(5).multinomial(len(people), np.full(len(people), 1 / len(people)), size=20)
    for scope, Cp in (("pooled", C.sum(axis=1)), ("id02", C[:, 1])):
        cold = np.array([pw.pw_scale(np.tensordot(w, Cp, axes=1))[0] for w in weights])
        assert np.abs(cold - res.bootstrap[scope]).max() < 1e-6      # measured 2e-9 and 5e-9


def test_bradley_terry_agrees_in_order(result):
    _, res = result
    assert res.stats["bt_kendall_tau"] == pytest.approx(1.0)
    # logit / ln 3 and probit / 1.4826 agree closely in the middle of the scale; measured 0.016
    assert res.stats["bt_max_abs_diff"] < 0.2


def test_circular_triads():
    def answers(triples, participant):
        return [{"participant": participant, "trial": t, "identity": "i", "left": l, "right": r,
                 "chosen": c, "rt_ms": 1} for t, (l, r, c) in enumerate(triples)]
    cyc = answers([("a", "b", "a"), ("b", "c", "b"), ("c", "a", "c")], "cyclic")
    trans = answers([("a", "b", "a"), ("b", "c", "b"), ("a", "c", "a")], "transitive")
    tied = answers([("a", "b", "a"), ("b", "a", "b"), ("b", "c", "b"), ("c", "a", "c")], "tied")
    out = pw.circular_triads(pd.DataFrame(cyc + trans + tied)).set_index("participant")
    assert out.loc["cyclic", "circular"] == 1 and out.loc["cyclic", "share"] == 1.0
    assert out.loc["transitive", "triads"] == 1 and out.loc["transitive", "share"] == 0.0
    assert out.loc["tied", "triads"] == 0 and np.isnan(out.loc["tied", "share"])


def test_random_answers_give_a_quarter_circular(truth):
    df = _simulate(truth * 0, participants=200, seed=2)           # no preference at all
    shares = pw.circular_triads(df)["share"]
    assert shares.mean() == pytest.approx(pw.CHANCE_CIRCULAR, abs=0.06)   # measured 0.265


def test_bad_tables_are_named():
    good = {"participant": "p", "trial": 1, "identity": "i", "left": "a", "right": "b",
            "chosen": "a", "rt_ms": 1}
    with pytest.raises(BadInput, match="chosen"):
        pw.analyze_pairwise(pd.DataFrame([{**good, "chosen": "c"}]), bootstrap=0)
    with pytest.raises(BadInput, match="lacks the column"):
        pw.analyze_pairwise(pd.DataFrame([good]).drop(columns="rt_ms"), bootstrap=0)
    with pytest.raises(BadInput, match="not among"):
        pw.analyze_pairwise(pd.DataFrame([good]), methods=["a", "x"], bootstrap=0)
    with pytest.raises(BadInput, match="no answers"):
        pw.analyze_pairwise(pd.DataFrame(columns=list(PAIRWISE_COLUMNS)), bootstrap=0)


def test_scale_figure_is_a_png(result, tmp_path):
    _, res = result
    path = pw.scale_figure(res.table, tmp_path / "pairwise_scale.png", labels={"m1": "Method 1"})
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_the_docstring_examples_run():
    import doctest
    assert doctest.testmod(pw).failed == 0
