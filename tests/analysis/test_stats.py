"""The statistical tests, pinned to published values (source next to each one).

pingouin and statsmodels are the references: the analysis computes the
repeated-measures ANOVA, Mauchly's test and the Greenhouse-Geisser correction
itself (pingouin's import slowed `caristudy analyze`), and these tests hold it to
pingouin's numbers on many designs.
"""
import math
import warnings

import numpy as np
import pandas as pd
import pingouin as pg
import pytest
from statsmodels.stats.multitest import multipletests

from analysis.stats import (ANOVA_COLUMNS, SPHERICITY_COLUMNS, friedman, friedman_batch, holm,
                            kendall_w, pairwise_wilcoxon, rm_anova, rm_anova_array, sphericity,
                            wilcoxon_r)
from caristudy_common.errors import BadInput

# Agreement with pingouin: the same formulas, summed in another order.
REFERENCE_RTOL = 1e-10

# R's ?friedman.test example: Hollander & Wolfe (1973), p. 140ff, "RoundingTimes":
# times to round first base with three methods, 22 players (it has ties within rows).
ROUNDING_TIMES = np.array([
    [5.40, 5.50, 5.55], [5.85, 5.70, 5.75], [5.20, 5.60, 5.50], [5.55, 5.50, 5.40],
    [5.90, 5.85, 5.70], [5.45, 5.55, 5.60], [5.40, 5.40, 5.35], [5.45, 5.50, 5.35],
    [5.25, 5.15, 5.00], [5.85, 5.80, 5.70], [5.25, 5.20, 5.10], [5.65, 5.55, 5.45],
    [5.60, 5.35, 5.45], [5.05, 5.00, 4.95], [5.50, 5.50, 5.40], [5.45, 5.55, 5.50],
    [5.55, 5.55, 5.35], [5.45, 5.50, 5.55], [5.50, 5.45, 5.25], [5.65, 5.60, 5.40],
    [5.70, 5.65, 5.55], [6.30, 6.30, 6.25]])

# R's ?wilcox.test example: Hollander & Wolfe (1973), p. 29f, Hamilton depression scale
# before (x) and after (y) a tranquilizer, 9 patients.
DEPRESSION_X = np.array([1.83, 0.50, 1.62, 2.48, 1.68, 1.88, 1.55, 3.06, 1.30])
DEPRESSION_Y = np.array([0.878, 0.647, 0.598, 2.05, 1.06, 1.29, 1.06, 3.14, 1.29])

# Field (2013), Discovering Statistics Using IBM SPSS Statistics, 4th ed., ch. 14,
# "Bushtucker" data: time to retch (s) for 8 celebrities eating 4 foods.
# Published: Mauchly's W = .136, chi2(5) = 11.41, p = .047 (sphericity violated);
# F(3, 21) = 3.79, p = .026; Greenhouse-Geisser eps = .533, corrected p = .063;
# SS_M = 83.13, SS_R = 153.38, SS_between subjects = 253.89 - 236.50 = 17.39.
BUSHTUCKER = np.array([[8, 7, 1, 6], [9, 5, 2, 5], [6, 2, 3, 8], [5, 3, 1, 9],
                       [8, 4, 5, 8], [7, 5, 6, 7], [10, 2, 7, 2], [12, 6, 8, 1]], float)


def long(wide: np.ndarray, dv="y", levels=None) -> pd.DataFrame:
    levels = levels or [f"c{j}" for j in range(wide.shape[1])]
    df = pd.DataFrame(wide, columns=levels)
    df.insert(0, "subject", [f"s{i}" for i in range(len(df))])
    return df.melt(id_vars="subject", var_name="cond", value_name=dv)


# --------------------------------------------------------------------------- Friedman

def test_friedman_matches_r_rounding_times_with_ties():
    # R: Friedman chi-squared = 11.143, df = 2, p-value = 0.003805 (?friedman.test)
    res = friedman(long(ROUNDING_TIMES), dv="y", within="cond", subject="subject").iloc[0]
    assert res["chi2"] == pytest.approx(11.143, abs=5e-4)
    assert res["df"] == 2
    assert res["p"] == pytest.approx(0.003805, abs=5e-7)
    assert res["kendall_w"] == pytest.approx(11.142857 / (22 * 2), rel=1e-6)


def test_friedman_ties_correction_changes_the_statistic():
    # Without the ties correction the statistic of RoundingTimes is smaller
    # (ties reduce the rank variance): the correction must be applied.
    x = ROUNDING_TIMES
    r = pd.DataFrame(x).rank(axis=1).to_numpy()
    n, k = x.shape
    uncorrected = 12 / (n * k * (k + 1)) * np.sum(r.sum(axis=0) ** 2) - 3 * n * (k + 1)
    assert uncorrected < 11.0
    chi2, _ = friedman_batch(x)
    assert float(chi2) > uncorrected + 0.1


def test_friedman_matches_pingouin_documented_example():
    # pingouin 0.7 docs, pingouin.friedman example (wine tasting, 12 x 3):
    # W = 0.083333, ddof1 = 2, Q = 2.0, p_unc = 0.367879.
    white = [10, 8, 7, 9, 7, 4, 5, 6, 5, 10, 4, 7]
    red = [7, 5, 8, 6, 5, 7, 9, 6, 4, 6, 7, 3]
    rose = [8, 5, 6, 4, 7, 5, 3, 7, 6, 4, 4, 3]
    wide = np.column_stack([white, red, rose]).astype(float)
    res = friedman(long(wide), dv="y", within="cond", subject="subject").iloc[0]
    assert res["chi2"] == pytest.approx(2.0, abs=1e-9)
    assert res["p"] == pytest.approx(0.367879, abs=1e-6)
    assert res["kendall_w"] == pytest.approx(0.083333, abs=1e-6)


def test_friedman_batch_equals_one_test_at_a_time():
    rng = np.random.default_rng(5)
    x = rng.integers(1, 4, size=(40, 12, 5)).astype(float)  # many ties
    chi2, p = friedman_batch(x)
    for i in (0, 7, 39):
        c1, p1 = friedman_batch(x[i])
        ref = pg.friedman(pd.DataFrame(x[i]))
        assert chi2[i] == pytest.approx(float(c1))
        assert chi2[i] == pytest.approx(float(ref["Q"].iloc[0]))
        assert p[i] == pytest.approx(float(ref["p_unc"].iloc[0]))


def test_friedman_all_tied_is_undefined_not_a_crash():
    chi2, p = friedman_batch(np.ones((6, 5)))
    assert math.isnan(float(chi2)) and math.isnan(float(p))


def test_kendall_w_definition():
    assert kendall_w(12.0, 10, 5) == pytest.approx(12.0 / (10 * 4))


# --------------------------------------------------------------------------- Wilcoxon

def test_wilcoxon_matches_r_depression_exact():
    # R ?wilcox.test: wilcox.test(x, y, paired = TRUE) -> V = 40, p-value = 0.03906
    # (exact: no ties, no zeros, n < 50).  The help page's one-sided version gives
    # p = 0.01953, half of it.
    r = wilcoxon_r(DEPRESSION_X - DEPRESSION_Y)
    assert r["W"] == 40
    assert r["p"] == pytest.approx(0.03906, abs=5e-6)
    assert r["method"] == "exact"
    assert wilcoxon_r(DEPRESSION_Y - DEPRESSION_X)["W"] == 9 * 10 / 2 - 40


def test_wilcoxon_ties_and_a_zero_use_normal_approximation_like_r():
    # pingouin 0.5.x docs, pingouin.wilcoxon example (12 pairs; one zero difference,
    # one tie): W-val = 20.5, p-val = 0.285765 (normal approximation with continuity
    # correction, which is R's rule).  By hand, as R computes it: zeros dropped, n = 11,
    # V = 20.5, z = (20.5 - 33 + 0.5) / sqrt(126.5 - (2^3 - 2)/48) = -1.0674, p = 0.2858.
    # pingouin 0.7 documents 0.288086 for the same data: scipy's exact-with-ties
    # default, NOT R's convention.
    x = np.array([20, 22, 19, 20, 22, 18, 24, 20, 19, 24, 26, 13])
    y = np.array([38, 37, 33, 29, 14, 12, 20, 22, 17, 25, 26, 16])
    r = wilcoxon_r(x - y)
    assert r["W"] == 20.5
    assert r["n"] == 11
    assert r["p"] == pytest.approx(0.285765, abs=1e-6)
    assert r["method"] == "normal"
    # effect size: matched-pairs rank-biserial correlation, RBC = -0.378788 in both
    # versions of pingouin's documentation
    assert r["rbc"] == pytest.approx(-0.378788, abs=1e-6)


def test_wilcoxon_zeros_force_the_normal_approximation():
    # R: wilcox.test(c(0, 1, 2, 3, 4, 5)) drops the zero and, because there was one,
    # uses the normal approximation ("cannot compute exact p-value with zeroes"):
    # V = 15, z = (15 - 7.5 - 0.5) / sqrt(5*6*11/24) = 1.8878, p = 0.05906.
    # (The exact p without the zero would be 0.0625.)
    r = wilcoxon_r([0, 1, 2, 3, 4, 5])
    assert r["W"] == 15 and r["n"] == 5
    assert r["p"] == pytest.approx(0.05906, abs=1e-5)
    assert wilcoxon_r([1, 2, 3, 4, 5])["p"] == pytest.approx(0.0625)


def test_wilcoxon_rounds_floating_point_noise_to_ties_and_zeros():
    # Differences of means of ranks: 31/12 - 27/12 and 4/12 differ in the last bit
    # but must tie; 0.1 + 0.2 - 0.3 is not exactly zero but must be dropped.
    a = np.array([31 / 12, 1.0, 0.1 + 0.2, 2.0, 3.5, 1.25])
    b = np.array([27 / 12, 1.0 - 4 / 12, 0.3, 1.0, 2.0, 2.0])
    d = a - b
    assert d[0] != d[1] and d[2] != 0  # the noise is real
    r = wilcoxon_r(d)
    assert r["n"] == 5
    assert r["method"] == "normal"  # a tie and a zero
    # ranks of |d| = 1/3, 1/3, 1, 1.5, 0.75 -> 1.5, 1.5, 4, 5, 3; positives all but 0.75
    assert r["W"] == pytest.approx(1.5 + 1.5 + 4 + 5)


def test_wilcoxon_all_zero_is_undefined():
    r = wilcoxon_r([0.0, 0.0, 1e-12])
    assert r["n"] == 0 and math.isnan(r["p"])


def test_wilcoxon_large_sample_uses_normal_approximation():
    rng = np.random.default_rng(1)
    d = rng.normal(0.3, 1, 80)
    r = wilcoxon_r(d)
    assert r["method"] == "normal"
    import scipy.stats as st
    ref = st.wilcoxon(np.round(d, 9), method="approx", correction=True)
    assert r["p"] == pytest.approx(ref.pvalue, rel=1e-9)


# --------------------------------------------------------------------------- Holm

def test_holm_step_down():
    # Holm (1979): sorted p_(i) * (m - i + 1), made monotone.  In R:
    # p.adjust(c(.01, .02, .03, .04, .05), "holm") = 0.05 0.08 0.09 0.09 0.09
    assert holm([0.01, 0.02, 0.03, 0.04, 0.05]) == pytest.approx([0.05, 0.08, 0.09, 0.09, 0.09])
    out = holm([0.04, np.nan, 0.01])
    assert out[0] == pytest.approx(0.04) and out[2] == pytest.approx(0.02) and np.isnan(out[1])


def test_holm_matches_statsmodels_and_pingouin():
    rng = np.random.default_rng(8)
    # Few draws per size: each reference call runs a full gc.collect(), slow
    # in a test process holding the whole suite's objects.
    for m in (1, 2, 5, 10, 30):
        for _ in range(3):
            p = rng.uniform(size=m) ** rng.uniform(0.5, 4)
            ref = multipletests(p, method="holm")[1]
            np.testing.assert_allclose(holm(p), ref, rtol=0, atol=0)
            np.testing.assert_allclose(holm(p), pg.multicomp(p, method="holm")[1], rtol=1e-15)
    # NaN (undefined tests) left out of the family
    p = np.array([0.01, np.nan, 0.04, 0.03])
    out = holm(p)
    assert np.isnan(out[1])
    np.testing.assert_array_equal(out[[0, 2, 3]], multipletests(p[[0, 2, 3]], method="holm")[1])
    assert np.isnan(holm([np.nan, np.nan])).all() and holm([]).shape == (0,)


def test_holm_leaves_the_garbage_collector_as_it_found_it():
    import gc
    assert gc.get_freeze_count() == 0
    holm([0.01, 0.2])
    assert gc.get_freeze_count() == 0
    gc.freeze()  # as a pre-forking server would
    try:
        frozen = gc.get_freeze_count()
        assert holm([0.01, 0.2]) == pytest.approx([0.02, 0.2])
        # Still frozen (holm did not unfreeze them).  Not "== frozen": a frozen
        # object that dies meanwhile leaves the permanent generation.
        assert gc.get_freeze_count() > frozen // 2
    finally:
        gc.unfreeze()


def test_pairwise_wilcoxon_all_pairs_in_level_order_with_holm():
    wide = np.column_stack([DEPRESSION_X, DEPRESSION_Y, DEPRESSION_X + 0.5])
    post = pairwise_wilcoxon(long(wide, dv="v", levels=["x", "y", "z"]), dv="v", within="cond",
                             subject="subject", levels=["x", "y", "z"])
    assert list(zip(post["a"], post["b"])) == [("x", "y"), ("x", "z"), ("y", "z")]
    assert post["W"].iloc[0] == 40
    assert post["p_holm"].tolist() == pytest.approx(holm(post["p"].to_numpy()).tolist())


# --------------------------------------------------------------------------- RM ANOVA

def test_rm_anova_violated_sphericity_matches_field_bushtucker():
    cols = ["stick_insect", "kangaroo_testicle", "fish_eye", "witchetty_grub"]
    res = rm_anova(long(BUSHTUCKER, levels=cols), dv="y", within="cond",
                   subject="subject").iloc[0]
    assert (res["df1"], res["df2"]) == (3, 21)
    assert res["F"] == pytest.approx(3.79, abs=5e-3)
    assert res["p"] == pytest.approx(0.026, abs=5e-4)
    assert res["mauchly_W"] == pytest.approx(0.136, abs=5e-4)
    assert res["p_sphericity"] == pytest.approx(0.047, abs=5e-4)
    assert not res["sphericity"]
    assert res["eps_gg"] == pytest.approx(0.533, abs=5e-4)
    assert res["p_gg"] == pytest.approx(0.063, abs=5e-4)
    # generalized eta squared = SS_M / (SS_M + SS_subjects + SS_R)
    assert res["eta2_g"] == pytest.approx(83.13 / (83.13 + 17.39 + 153.38), abs=1e-3)


def test_rm_anova_matches_pingouin_documented_example():
    # pingouin 0.7 docs, pingouin.rm_anova example 1 ("rm_anova_wide", shipped with
    # pingouin): ddof1 = 3, ddof2 = 24, F = 5.200652, p_unc = 0.006557,
    # ng2 = 0.346392, eps = 0.694329.
    wide = pg.read_dataset("rm_anova_wide")
    res = rm_anova(long(wide.to_numpy(), levels=list(wide.columns)), dv="y", within="cond",
                   subject="subject").iloc[0]
    assert res["F"] == pytest.approx(5.200652, abs=1e-6)
    assert res["p"] == pytest.approx(0.006557, abs=1e-6)
    assert res["eta2_g"] == pytest.approx(0.346392, abs=1e-6)
    assert res["eps_gg"] == pytest.approx(0.694329, abs=1e-6)
    assert res["p_gg"] > res["p"]


def test_rm_anova_sphericity_values_match_pingouin_docs():
    # pingouin 0.7 docs, pingouin.sphericity / pingouin.epsilon example (5 x 3):
    # Mauchly W = 0.21, p = 0.096; Greenhouse-Geisser epsilon = 0.56.
    wide = np.array([[2.2, 1.1, 8.2], [3.1, 2.5, 4.5], [4.3, 4.1, 3.4], [4.1, 5.2, 6.2],
                     [7.2, 6.4, 7.2]])
    res = rm_anova(long(wide), dv="y", within="cond", subject="subject").iloc[0]
    assert res["mauchly_W"] == pytest.approx(0.21, abs=5e-3)
    assert res["p_sphericity"] == pytest.approx(0.096, abs=5e-4)
    assert res["eps_gg"] == pytest.approx(0.56, abs=5e-3)


def test_rm_anova_without_variance_is_undefined():
    res = rm_anova(long(np.full((6, 5), 3.0)), dv="y", within="cond", subject="subject").iloc[0]
    assert math.isnan(res["F"])


def test_sphericity_matches_field_bushtucker():
    # Field (2013), ch. 14 (BUSHTUCKER above): Mauchly's W = .136, chi2(5) = 11.41, p = .047.
    cols = ["stick_insect", "kangaroo_testicle", "fish_eye", "witchetty_grub"]
    res = sphericity(long(BUSHTUCKER, levels=cols), dv="y", within="cond",
                     subject="subject").iloc[0]
    assert list(res.index) == SPHERICITY_COLUMNS
    assert res["W"] == pytest.approx(0.136, abs=5e-4)
    assert res["chi2"] == pytest.approx(11.41, abs=5e-3)
    assert res["dof"] == 5
    assert res["p"] == pytest.approx(0.047, abs=5e-4)
    assert not res["sphericity"]


def _pingouin_rm_anova(data):
    with warnings.catch_warnings():
        # pingouin 0.7 calls pandas APIs that pandas 3 deprecates.
        warnings.simplefilter("ignore")
        return pg.rm_anova(data=data, dv="y", within="cond", subject="subject",
                           correction=True, detailed=False, effsize="ng2").iloc[0]


def _designs():
    """Repeated-measures designs: Likert-like integers (many ties) and continuous
    values with unequal variances (sphericity violated), 2 to 6 levels, from fewer
    subjects than levels (singular covariance) to 60."""
    rng = np.random.default_rng(21)
    for n, k in [(3, 2), (8, 2), (4, 3), (5, 3), (3, 5), (4, 6), (12, 4), (30, 5), (60, 5),
                 (25, 6), (9, 3), (40, 4)]:
        for kind in ("likert", "continuous"):
            subject = rng.normal(size=(n, 1))
            if kind == "likert":
                y = np.clip(np.round(3 + subject + rng.normal(size=(n, k))
                                     + np.linspace(-0.5, 0.5, k)), 1, 5)
            else:
                y = 10 + subject + rng.normal(size=(n, k)) * rng.uniform(0.2, 3, size=k)
            yield f"{kind} {n}x{k}", y


@pytest.mark.parametrize("name,wide", list(_designs()), ids=lambda v: v if isinstance(v, str) else "")
def test_rm_anova_matches_pingouin(name, wide):
    data = long(wide)
    res = rm_anova(data, dv="y", within="cond", subject="subject").iloc[0]
    ref = _pingouin_rm_anova(data)
    k = wide.shape[1]
    assert list(res.index) == ANOVA_COLUMNS
    assert (res["df1"], res["df2"], res["n"]) == (ref["ddof1"], ref["ddof2"], wide.shape[0])
    pairs = {"F": "F", "p": "p_unc", "eta2_g": "ng2", "eps_gg": "eps"}
    singular = k >= 3 and wide.shape[0] < k
    if k >= 3:
        pairs.update(p_gg="p_GG_corr")
    if k >= 3 and not singular:
        pairs.update(mauchly_W="W_spher", p_sphericity="p_spher")
    for ours, theirs in pairs.items():
        assert res[ours] == pytest.approx(float(ref[theirs]), rel=REFERENCE_RTOL, abs=1e-300), ours
    if singular:
        # Fewer subjects than levels: pingouin (and R's mauchly.test) give W = 0 whatever
        # the data, which tests nothing; here Mauchly's test is undefined.
        # (0 up to rounding: 4.3e-33 measured on "continuous 3x5"; bound 1e-12)
        assert abs(float(ref["W_spher"])) < 1e-12
        assert math.isnan(res["mauchly_W"]) and math.isnan(res["p_sphericity"])
        assert res["sphericity"] is None
    elif k >= 3:
        assert res["sphericity"] == bool(ref["sphericity"])
    else:
        # Two levels: nothing to correct, as pingouin reports it.
        assert res["eps_gg"] == 1 and res["p_gg"] == res["p"]
        assert math.isnan(res["mauchly_W"]) and math.isnan(res["p_sphericity"])
        assert res["sphericity"] is None


@pytest.mark.parametrize("name,wide", list(_designs()), ids=lambda v: v if isinstance(v, str) else "")
def test_sphericity_matches_pingouin(name, wide):
    data = long(wide)
    res = sphericity(data, dv="y", within="cond", subject="subject").iloc[0]
    # (spher, W, chi2, dof, pval); a plain tuple for two levels
    spher, w, chi2, dof, pval = pg.sphericity(data, dv="y", within="cond", subject="subject")
    assert res["dof"] == dof
    if wide.shape[1] >= 3 and wide.shape[0] < wide.shape[1]:
        # pingouin's W = 0 for every data set with fewer subjects than levels: undefined here.
        assert abs(w) < 1e-12 and res["sphericity"] is None  # 0 up to rounding (4.3e-33 seen)
        assert math.isnan(res["W"]) and math.isnan(res["chi2"]) and math.isnan(res["p"])
        return
    assert res["sphericity"] == spher
    for ours, theirs in (("W", w), ("chi2", chi2), ("p", pval)):
        if math.isnan(theirs):
            assert math.isnan(res[ours]), ours
        else:
            assert res[ours] == pytest.approx(theirs, rel=REFERENCE_RTOL, abs=1e-300), ours


def test_rm_anova_singular_covariance_leaves_sphericity_undefined():
    # 3 subjects, 5 levels: the 4 x 4 contrast covariance has rank 2, det = 0, so
    # W = 0 for any data (R's mauchly.test and pingouin then say p = 0): no test.
    y = np.array([[1, 2, 4, 3, 5], [2, 2, 5, 4, 4], [1, 3, 3, 5, 4]], float)
    res = rm_anova(long(y), dv="y", within="cond", subject="subject").iloc[0]
    assert math.isnan(res["mauchly_W"]) and math.isnan(res["p_sphericity"])
    assert res["sphericity"] is None
    assert 0 < res["eps_gg"] < 1 and math.isfinite(res["p_gg"])


def test_two_subjects_three_levels_no_longer_divide_by_zero():
    # n = 2, k = 3: Mauchly's correction factor is 0 (the old ZeroDivisionError).
    y = np.array([[1, 2, 4], [2, 2, 5]], float)
    res = rm_anova(long(y), dv="y", within="cond", subject="subject").iloc[0]
    assert math.isnan(res["mauchly_W"]) and res["sphericity"] is None
    # rank-1 contrast covariance: epsilon at its lower bound 1 / (k - 1)
    assert res["eps_gg"] == pytest.approx(0.5, abs=1e-12)
    assert math.isnan(sphericity(long(y), dv="y", within="cond", subject="subject")
                      .iloc[0]["W"])


def test_rm_anova_array_is_what_rm_anova_reports():
    wide = BUSHTUCKER
    a = rm_anova_array(wide)
    b = rm_anova(long(wide), dv="y", within="cond", subject="subject").iloc[0]
    assert list(a) == ANOVA_COLUMNS
    for c in ANOVA_COLUMNS:
        assert a[c] == b[c], c


def test_sphericity_of_two_levels_and_bad_input():
    res = sphericity(long(BUSHTUCKER[:, :2]), dv="y", within="cond", subject="subject").iloc[0]
    assert bool(res["sphericity"]) and res["p"] == 1 and res["dof"] == 1
    assert math.isnan(res["W"]) and math.isnan(res["chi2"])
    with pytest.raises(BadInput, match="2 subjects"):
        sphericity(long(BUSHTUCKER[:1]), dv="y", within="cond", subject="subject")
    with pytest.raises(BadInput, match="'nope'"):
        sphericity(long(BUSHTUCKER), dv="nope", within="cond", subject="subject")
