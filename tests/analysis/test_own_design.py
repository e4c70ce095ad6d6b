"""A lab's own design: methods, statements and scale read from the data (issue #29).

The fixed export ``data/own7`` (7 methods: the paper's five, ``scale2`` and
``blender``; statements ``realism`` and ``fun`` on 7 points; 14 participants) was
written by

    caristudy simulate --out tests/analysis/data/own7 --participants 14 --seed 7 \\
        --methods "edfm,sela,geo1,geo2,deep,scale2=Scale x2,blender=Blender" \\
        --statements "realism=They look like real people,fun=They are funny" \\
        --points 7 --prefer scale2 --strength 1.6

and its statistics are held to R's ``friedman.test``, ``wilcox.test(paired = TRUE)``
and ``afex::aov_ez`` (Greenhouse-Geisser, ges): pinned values computed once with
:data:`R_SCRIPT` (R 4.2.2, afex 1.2.1), and the same script run live where
``Rscript`` with afex is installed.
"""
import functools
import json
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis.data import load
from analysis.design import design_from_mapping
from analysis.figures import likert_figure
from analysis.pipeline import run_analysis
from analysis.plackett_luce import fit_plackett_luce
from analysis.stats import friedman_batch, rm_anova
from caristudy_common.errors import BadInput
from tests.analysis.conftest import run_cli, run_process

OWN7 = Path(__file__).parent / "data" / "own7"
OWN7_METHODS = ["edfm", "sela", "geo1", "geo2", "deep", "scale2", "blender"]
OWN7_STATEMENTS = ["realism", "fun"]
# Agreement with R: measured 3.6e-14 at worst over every value below (pinned and live).
R_TOL = 1e-6

R_SCRIPT = r"""
suppressMessages(library(afex))
args <- commandArgs(trailingOnly = TRUE)
dir <- args[1]
methods <- strsplit(args[2], ",")[[1]]
statements <- strsplit(args[3], ",")[[1]]
rk <- read.csv(file.path(dir, "rankings.csv"), colClasses = c(participant = "character"))
lk <- read.csv(file.path(dir, "likert.csv"), colClasses = c(participant = "character"))
wide <- function(df, value) {
  # participants x methods, in the design's order
  m <- tapply(df[[value]], list(df$participant, factor(df$method, levels = methods)), sum)
  m[, methods]
}
family <- function(x) {
  f <- friedman.test(x)
  pairs <- combn(methods, 2)
  post <- lapply(seq_len(ncol(pairs)), function(j) {
    a <- pairs[1, j]; b <- pairs[2, j]
    w <- suppressWarnings(wilcox.test(x[, a], x[, b], paired = TRUE))
    list(a = a, b = b, V = unname(w$statistic), p = w$p.value)
  })
  list(chi2 = unname(f$statistic), df = unname(f$parameter), p = f$p.value, posthoc = post)
}
out <- list()
# Rank sums over identities: the average rank times 12, which neither test sees,
# and integers, so that no floating-point noise splits a tie.
out$average_rank <- family(wide(rk, "rank"))
for (x in 1:3) {
  rk$top <- as.integer(rk$rank <= x)
  out[[paste0("top", x)]] <- family(wide(rk, "top"))
}
out$by_identity <- lapply(split(rk, rk$identity), function(d) {
  f <- friedman.test(wide(d, "rank"))
  list(chi2 = unname(f$statistic), p = f$p.value)
})
out$likert <- list()
for (s in statements) {
  d <- lk[lk$statement == s, ]
  d$method <- factor(d$method, levels = methods)
  fit <- suppressMessages(aov_ez("participant", "score", d, within = "method",
                                 anova_table = list(correction = "none", es = "ges")))
  gg <- suppressMessages(aov_ez("participant", "score", d, within = "method",
                                anova_table = list(correction = "GG", es = "ges")))
  sm <- suppressWarnings(summary(fit))
  t0 <- fit$anova_table; t1 <- gg$anova_table
  out$likert[[s]] <- list(
    F = t0$F, df1 = t0$`num Df`, df2 = t0$`den Df`, p = t0$`Pr(>F)`,
    eps_gg = unname(sm$pval.adjustments[1, "GG eps"]), p_gg = t1$`Pr(>F)`, ges = t0$ges,
    mauchly_W = unname(sm$sphericity.tests[1, "Test statistic"]),
    p_sphericity = unname(sm$sphericity.tests[1, "p-value"]),
    posthoc = family(wide(d, "score"))$posthoc)
}
cat(jsonlite::toJSON(out, auto_unbox = TRUE, digits = NA))
"""

# R_SCRIPT's output on data/own7 (Rscript ref.R tests/analysis/data/own7
# edfm,sela,geo1,geo2,deep,scale2,blender realism,fun), R 4.2.2, afex 1.2.1.
# Post-hoc pairs in itertools.combinations order of the methods: (V, p).
R_VALUES = {
    "average_rank": {"chi2": 5.07989690721649, "df": 6, "p": 0.53360740155047, "posthoc": [
        (41.5, 0.509484454425373), (68, 0.34577858615116), (35, 0.48437481324609), (38,
        0.624170734147163), (49, 0.45456000940001), (54.5, 0.924886018613606), (70.5,
        0.271356573571598), (56.5, 0.825837576801253), (60, 0.660110622034118), (76,
        0.148278052401365), (73.5, 0.197459295104983), (31, 0.186966308106599), (24.5,
        0.271541417117582), (53, 1), (39, 0.42626953125), (60.5, 0.637268755357983), (79,
        0.102216371650244), (68.5, 0.330297332231516), (58, 0.401678166469773), (66.5,
        0.396143909152074), (35.5, 0.506095679054368)]},
    "top1": {"chi2": 2.54494382022472, "df": 6, "p": 0.863404215668724, "posthoc": [
        (53, 0.285096599869941), (56, 0.848425786689416), (40, 0.213988395866823), (74.5,
        0.16386898659896), (25, 0.808709641651963), (52.5, 0.300073354204125), (29,
        0.440784711155276), (42.5, 0.859466320893348), (30, 0.837207904171206), (23,
        0.679115689292816), (21, 0.904435582827858), (43, 0.393351316918508), (44.5,
        0.324452650089676), (44, 0.943486798056807), (38.5, 0.272668248826584), (22.5,
        0.565218174102244), (29.5, 0.468665111058405), (45, 1), (22.5, 0.367961539794798),
        (28.5, 0.718894234470758), (50, 0.777702851775954)]},
    "top2": {"chi2": 5.37313432835821, "df": 6, "p": 0.496920762733874, "posthoc": [
        (62.5, 0.24522935050432), (28.5, 0.959033439047628), (55.5, 0.206080305508139), (59,
        0.360509888623), (44, 0.608731251437731), (45.5, 0.631908130679323), (30,
        0.501426686887384), (33, 1), (38.5, 1), (26, 0.323803805352725), (19.5,
        0.433630854802807), (47, 0.227248609913033), (65, 0.448451144234127), (33,
        0.659041285812938), (64, 0.482537604842854), (40.5, 0.751309468601443), (17,
        0.0894326906625816), (24.5, 0.147684090651575), (36, 0.312055468577724), (22,
        0.345474573403829), (38.5, 0.652602908649238)]},
    "top3": {"chi2": 5.21351351351351, "df": 6, "p": 0.516734653561831, "posthoc": [
        (57.5, 0.417859460292217), (34.5, 0.459625216501196), (30.5, 0.79612044537486), (47,
        0.554772096828405), (31, 0.552452904881778), (24.5, 0.795987215388627), (28.5,
        0.245813997940016), (39.5, 0.69903758751157), (45.5, 1), (31, 0.325054791075768), (30.5,
        0.30807443529377), (51.5, 0.338979843979122), (71.5, 0.240331140865964), (47.5,
        0.916025246027568), (36, 0.823063273758121), (54, 0.571367058119459), (31,
        0.320986012806316), (19, 0.410225979416082), (13.5, 0.313087633559564), (24.5,
        0.147684090651575), (43.5, 0.915843792376319)]},
    "by_identity": {
        "id01": (7.10204081632653, 0.311513592154312),
        "id02": (8.78571428571429, 0.185992831181037),
        "id03": (8.38775510204082, 0.211049047436009),
        "id04": (4.04081632653061, 0.671152717815041),
        "id05": (6.52040816326531, 0.367481216323252),
        "id06": (6.58163265306122, 0.361274148369024),
        "id07": (12.2142857142857, 0.0573555681082235),
        "id08": (5.20408163265306, 0.517917360555602),
        "id09": (6.76530612244898, 0.343098019211599),
        "id10": (3.88775510204082, 0.691863068094406),
        "id11": (3.8265306122449, 0.700137908294845),
        "id12": (6.52040816326531, 0.367481216323252),
    },
    "likert": {
        "realism": {
            "F": 7.33009099466583, "df1": 6, "df2": 78, "p": 3.1084011542774e-06, "eps_gg":
            0.776085594777403, "p_gg": 3.0218227515913e-05, "ges": 0.335480257630916,
            "mauchly_W": 0.297508375158634, "p_sphericity": 0.882598968961495,
            "posthoc": [
                (11.5, 0.388935310912366), (24, 0.237614126583038), (15, 0.390228541391913),
                (26, 0.713474287060872), (0, 0.00215674494343986), (7, 0.137071899472011),
                (18.5, 0.667485554234453), (23, 1), (37.5, 0.320308080618054), (3,
                0.00292575580406984), (12, 0.433205862418903), (30, 0.824407239075449), (37,
                0.0807081337511929), (0, 0.00861012661730636), (33.5, 0.684579320377584), (39.5,
                0.227039883971132), (0, 0.00220986032382737), (22.5, 0.352900823411015), (0,
                0.000957124232722097), (13.5, 0.0422437197002046), (80, 0.0143901608725958)]},
        "fun": {
            "F": 8.26017699115043, "df1": 6, "df2": 78, "p": 6.24385497032675e-07, "eps_gg":
            0.658230258075336, "p_gg": 3.42331821861333e-05, "ges": 0.359809571535956,
            "mauchly_W": 0.0863970933973862, "p_sphericity": 0.169306339076231,
            "posthoc": [
                (59.5, 0.331955959057425), (21.5, 0.565835631812905), (28.5, 0.958538633985944),
                (15, 0.721664395560096), (0, 0.00223672061991041), (10.5, 0.0460587364969114),
                (8, 0.0927938742943299), (20, 0.236235601117871), (25, 0.145994905779569), (1.5,
                0.00213941739540887), (8, 0.00828247179961483), (49.5, 0.119952142961628), (37,
                0.748583280082509), (2.5, 0.00374819780084126), (3.5, 0.0400667965381699), (14,
                0.613431372955166), (0, 0.00223672061991041), (0, 0.00249395688874482), (0,
                0.00198548850505163), (6, 0.0532127101617046), (42, 0.0207442918741163)]},
    },
}


# --------------------------------------------------------------------------- helpers

def stats_of(data_dir, *args):
    """`caristudy analyze` (no figures) on a folder; stats.json as a dict."""
    out = Path(str(data_dir) + "_out")
    res = run_cli("analyze", "--data", data_dir, "--out", out, "--no-figures", *args)
    assert res.returncode == 0, res.stderr
    return json.loads((out / "stats.json").read_text())


def copy_own7(tmp_path, datapackage=True) -> Path:
    folder = tmp_path / "own7"
    shutil.copytree(OWN7, folder)
    if not datapackage:
        (folder / "datapackage.json").unlink()
    return folder


def compare_with_r(stats: dict, r: dict):
    """Every R value beside the analysis's; returns the largest absolute difference."""
    worst = 0.0

    def close(ours, theirs, what):
        nonlocal worst
        assert ours is not None, what
        worst = max(worst, abs(ours - theirs))
        assert ours == pytest.approx(theirs, abs=R_TOL), what

    def family(ours, theirs, name):
        f = ours["friedman"]
        for key in ("chi2", "df", "p"):
            close(f[key], theirs[key], f"{name} Friedman {key}")
        assert len(ours["posthoc"]) == len(theirs["posthoc"]) == 21
        for mine, (v, p) in zip(ours["posthoc"], _pairs(theirs["posthoc"])):
            close(mine["W"], v, f"{name} {mine['a']}-{mine['b']} V")
            close(mine["p"], p, f"{name} {mine['a']}-{mine['b']} p")

    family(stats["average_rank"], r["average_rank"], "average rank")
    for x in "123":
        family(stats["top_k"][x], r[f"top{x}"], f"Top-{x}")
    assert set(stats["by_identity"]) == set(r["by_identity"])
    for ident, value in r["by_identity"].items():
        chi2, p = value if isinstance(value, (list, tuple)) else (value["chi2"], value["p"])
        close(stats["by_identity"][ident]["chi2"], chi2, f"{ident} chi2")
        close(stats["by_identity"][ident]["p"], p, f"{ident} p")
    for s in OWN7_STATEMENTS:
        a, ex, theirs = (stats["likert"][s]["anova"], stats["extras"]["likert"][s],
                         r["likert"][s])
        for ours, key in (("F", "F"), ("df1", "df1"), ("df2", "df2"), ("p", "p"),
                          ("eps_gg", "eps_gg"), ("p_gg", "p_gg"), ("eta2_g", "ges")):
            close(a[ours], theirs[key], f"{s} {ours}")
        close(ex["mauchly_W"], theirs["mauchly_W"], f"{s} Mauchly W")
        close(ex["p_sphericity"], theirs["p_sphericity"], f"{s} Mauchly p")
        for mine, (v, p) in zip(stats["likert"][s]["posthoc"], _pairs(theirs["posthoc"])):
            close(mine["W"], v, f"{s} {mine['a']}-{mine['b']} V")
            close(mine["p"], p, f"{s} {mine['a']}-{mine['b']} p")
    return worst


def _pairs(posthoc):
    return [(x["V"], x["p"]) if isinstance(x, dict) else x for x in posthoc]


# --------------------------------------------------------------------------- against R

def test_own_design_equals_r_pinned(tmp_path):
    stats = stats_of(copy_own7(tmp_path))
    assert stats["methods"] == OWN7_METHODS and list(stats["likert"]) == OWN7_STATEMENTS
    worst = compare_with_r(stats, R_VALUES)
    assert worst < R_TOL


@functools.lru_cache(maxsize=1)
def _r_with_afex() -> str | None:
    """Why R cannot be run here, or None when Rscript with afex and jsonlite is there."""
    if shutil.which("Rscript") is None:
        return "Rscript is not installed (Debian: r-base-core r-cran-afex)"
    probe = subprocess.run(["Rscript", "-e", "library(afex); library(jsonlite)"],
                           capture_output=True, text=True, timeout=120)
    return None if probe.returncode == 0 else "R has no afex or jsonlite (r-cran-afex)"


@pytest.mark.skipif(_r_with_afex() is not None, reason=str(_r_with_afex()))
def test_own_design_equals_r_live(tmp_path):
    script = tmp_path / "reference.R"
    script.write_text(R_SCRIPT)
    res = subprocess.run(["Rscript", str(script), str(OWN7), ",".join(OWN7_METHODS),
                          ",".join(OWN7_STATEMENTS)], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    live = json.loads(res.stdout)
    stats = stats_of(copy_own7(tmp_path))
    assert compare_with_r(stats, live) < R_TOL
    # and the pinned values are what R still gives
    assert compare_with_r(stats, R_VALUES) < R_TOL


def test_friedman_with_two_methods_equals_r():
    # R: x <- matrix(c(1,2, 2,1, 1,2, 3,3, 1,2, 4,7), ncol = 2, byrow = TRUE)
    # friedman.test(x): chi-squared = 1.8, p = 0.17971249487899982
    x = np.array([[1, 2], [2, 1], [1, 2], [3, 3], [1, 2], [4, 7]], float)
    chi2, p = friedman_batch(x)
    assert float(chi2) == pytest.approx(1.8, abs=1e-12)
    assert float(p) == pytest.approx(0.17971249487899982, abs=1e-12)
    # every block tied: R returns NaN
    assert math.isnan(float(friedman_batch(np.ones((4, 2)))[0]))


# --------------------------------------------------------------------------- the design

def test_design_is_read_from_the_datapackage(tmp_path):
    out = tmp_path / "out"
    res = run_cli("analyze", "--data", copy_own7(tmp_path), "--out", out)
    assert res.returncode == 0, res.stderr
    assert "no replication table" in res.stdout
    stats = json.loads((out / "stats.json").read_text())
    d = stats["design"]
    assert d["source"] == "datapackage" and d["points"] == 7
    assert d["labels"]["scale2"] == "Scale x2" and d["labels"]["edfm"] == "EDFM"
    assert d["statement_text"]["realism"] == "They look like real people"
    # replication: absent for a design not the paper's, with the reason
    assert set(stats["replication"]) == {"skipped"}
    assert "not the paper's" in stats["replication"]["skipped"]
    assert "replication" not in {p.stem for p in (out / "tables").iterdir()}
    html = (out / "report.html").read_text()
    assert "Replication of the paper" not in html and "No replication table" in html
    assert "Scale x2" in html and "They look like real people" in html
    assert "7-point scale" in html
    assert (out / "figures" / "likert_realism.png").is_file()


def test_score_seven_on_a_seven_point_scale_is_analysed(tmp_path):
    folder = copy_own7(tmp_path)
    assert pd.read_csv(folder / "likert.csv")["score"].max() == 7
    data = load(data_dir=folder)
    assert data.design.points == 7 and data.methods == tuple(OWN7_METHODS)


def test_the_csvs_alone_give_the_same_statistics(tmp_path):
    with_dp = stats_of(copy_own7(tmp_path))
    alone = tmp_path / "alone"
    shutil.copytree(OWN7, alone, ignore=shutil.ignore_patterns("datapackage.json"))
    without = stats_of(alone)
    # ids in order (the paper's five first), scale from the largest score (7), labels = ids
    assert without["design"]["source"] == "data" and without["design"]["points"] == 7
    assert without["design"]["labels"]["scale2"] == "scale2"
    for key in ("average_rank", "top_k", "by_identity", "likert", "per_participant"):
        assert without[key] == with_dp[key], key


def test_paper_mode_adds_the_replication_to_any_design(tmp_path):
    stats = stats_of(copy_own7(tmp_path), "--paper")
    assert "claims" in stats["replication"] and stats["design"]["labels"]["edfm"] == "EDFM"


def test_a_method_or_score_outside_the_datapackage_is_an_error(tmp_path):
    folder = copy_own7(tmp_path)
    rk = pd.read_csv(folder / "rankings.csv", dtype={"participant": str})
    rk.loc[3, "method"] = "picasso"
    rk.to_csv(folder / "rankings.csv", index=False)
    with pytest.raises(BadInput) as exc:
        load(data_dir=folder)
    msg = str(exc.value)
    assert "rankings.csv line 5: unknown method 'picasso'" in msg and "datapackage.json" in msg
    folder = copy_own7(tmp_path / "b")
    lk = pd.read_csv(folder / "likert.csv", dtype={"participant": str})
    lk.loc[2, "score"] = 8
    lk.to_csv(folder / "likert.csv", index=False)
    res = run_cli("analyze", "--data", folder, "--out", tmp_path / "o")
    assert res.returncode == 2 and "likert.csv line 4: score is 8, outside 1..7" in res.stderr


@pytest.mark.parametrize("change,key", [
    (lambda d: d["scale"].update(points=1), "design.scale.points"),
    (lambda d: d["methods"][2].update(id="Geo 1"), "design.methods[2].id"),
    (lambda d: d["statements"].append({"id": "fun", "text": "again"}), "design.statements[2].id"),
    (lambda d: d["scale"].update(labels=["a", "b", "c"]), "design.scale.labels"),
    (lambda d: d.pop("methods"), "design.methods"),
])
def test_a_bad_datapackage_names_the_key(tmp_path, change, key):
    folder = copy_own7(tmp_path)
    doc = json.loads((folder / "datapackage.json").read_text())
    change(doc["design"])
    (folder / "datapackage.json").write_text(json.dumps(doc))
    res = run_cli("analyze", "--data", folder, "--out", tmp_path / "o")
    assert res.returncode == 2 and key in res.stderr and "datapackage.json" in res.stderr


def test_a_design_handed_over_with_the_tables_is_used():
    # The route for --db: an exporter that knows the design hands it over as tables["design"].
    tables = {name: pd.read_csv(OWN7 / f"{name}.csv", dtype={"participant": str})
              for name in ("rankings", "likert", "participants")}
    design = json.loads((OWN7 / "datapackage.json").read_text())["design"]
    data = load(tables=dict(tables, design=design), source="study.db")
    assert data.design.source == "datapackage" and data.design.label("blender") == "Blender"
    assert load(tables=tables, source="study.db").design.source == "data"
    assert design_from_mapping(design).is_paper is False


def test_an_unknown_method_id_is_a_method(study_dir, tmp_path):
    # Today's paper export with "deep" renamed: a study comparing its own method.
    for name in ("rankings", "likert"):
        path = study_dir / f"{name}.csv"
        df = pd.read_csv(path, dtype={"participant": str})
        df["method"] = df["method"].replace("deep", "scale2")
        df.to_csv(path, index=False)
    stats = stats_of(study_dir)
    assert stats["methods"] == ["edfm", "sela", "geo1", "geo2", "scale2"]
    assert stats["design"]["labels"]["edfm"] == "edfm"   # the paper's labels only for its design
    assert "skipped" in stats["replication"]


def test_a_custom_statement_is_analysed(study_dir):
    path = study_dir / "likert.csv"
    df = pd.read_csv(path, dtype={"participant": str})
    df["statement"] = df["statement"].replace("like", "realism")
    df.to_csv(path, index=False)
    stats = stats_of(study_dir)
    assert list(stats["likert"]) == ["identity", "expected", "realism"]
    assert stats["likert"]["realism"]["anova"]["F"] is not None


def test_the_paper_design_keeps_its_replication_and_stats_keys(study_dir):
    stats = stats_of(study_dir)
    assert "claims" in stats["replication"] and "design" not in stats


def test_eight_methods(tmp_path):
    folder = tmp_path / "eight"
    res = run_cli("simulate", "--out", folder, "--participants", 12, "--seed", 2,
                  "--methods", "edfm,sela,geo1,geo2,deep,scale2,blender,geo_soft=Geo (soft)",
                  "--prefer", "geo_soft")
    assert res.returncode == 0, res.stderr
    out = tmp_path / "out"
    res = run_cli("analyze", "--data", folder, "--out", out)
    assert res.returncode == 0, res.stderr
    stats = json.loads((out / "stats.json").read_text())
    assert len(stats["methods"]) == 8 and stats["average_rank"]["friedman"]["df"] == 7
    assert len(stats["average_rank"]["posthoc"]) == 28
    dist = pd.read_csv(out / "tables" / "rank_distribution.csv", index_col=0)
    assert list(dist.columns) == [str(r) for r in range(1, 9)]
    assert (out / "figures" / "rank_distribution.png").is_file()
    assert "Geo (soft)" in (out / "report.html").read_text()


def test_the_likert_figure_says_the_scale(tmp_path):
    data = load(data_dir=copy_own7(tmp_path))
    result = run_analysis(data)
    fig = likert_figure(result.tables["likert_means"], "realism", None, points=7,
                        ends=data.design.scale_ends, text=data.design.text("realism"))
    ax = fig.axes[0]
    assert "7 = strongly agree" in ax.get_ylabel() and ax.get_ylim()[1] >= 7
    assert list(ax.get_yticks()) == list(range(1, 8))
    fig = likert_figure(result.tables["likert_means"], "realism", None, points=7, ends=())
    assert "scale 1 to 7" in fig.axes[0].get_ylabel()


# --------------------------------------------------------------------------- tiny pilots

def write_pilot(folder: Path, n: int, methods, statements, constant=True, identities=3):
    """A pilot's export by hand: constant answers (method j ranked j + 1, every score 3)
    or rotating ranks."""
    folder.mkdir(parents=True)
    rk, lk, pp = [], [], []
    for p in range(1, n + 1):
        pid = f"P{p}"
        pp.append({"participant": pid, "status": "completed",
                   "started_at": "2026-01-01T10:00:00Z", "completed_at": "2026-01-01T10:10:00Z",
                   "age": 30, "gender": "female"})
        for t in range(1, identities + 1):
            for j, m in enumerate(methods):
                rank = j + 1 if constant else (j + t + p) % len(methods) + 1
                rk.append({"participant": pid, "trial": t, "identity": f"id{t}", "method": m,
                           "position": (j + t) % len(methods) + 1, "rank": rank, "rt_ms": 900})
        for m in methods:
            for s in statements:
                lk.append({"participant": pid, "method": m, "statement": s, "score": 3,
                           "rt_ms": 500})
    pd.DataFrame(rk).to_csv(folder / "rankings.csv", index=False)
    pd.DataFrame(lk, columns=["participant", "method", "statement", "score", "rt_ms"]).to_csv(
        folder / "likert.csv", index=False)
    pd.DataFrame(pp).to_csv(folder / "participants.csv", index=False)
    return folder


def test_two_participants_three_methods_give_a_report_with_reasons(tmp_path):
    folder = tmp_path / "pilot"
    assert run_cli("simulate", "--out", folder, "--participants", 2, "--seed", 1,
                   "--methods", "a,b,c", "--statements", "q", "--points", 7).returncode == 0
    out = tmp_path / "out"
    res = run_process("analyze", "--data", folder, "--out", out)   # a real process, real exit
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    stats = json.loads((out / "stats.json").read_text())
    notes = " | ".join(stats["notes"])
    assert "Mauchly's test of sphericity is undefined with fewer participants than methods" \
        in notes
    assert "Top-3: not computed with 3 methods" in notes
    assert stats["likert"]["q"]["anova"]["F"] is not None          # the ANOVA itself is defined
    assert stats["extras"]["likert"]["q"]["mauchly_W"] is None
    figures = {p.name for p in (out / "figures").iterdir()}
    assert {"average_rank_box.png", "rank_distribution.png", "likert_q.png",
            "identity_heatmap.png", "position_bias.png"} <= figures
    html = (out / "report.html").read_text()
    assert "Mauchly&#39;s test of sphericity is undefined" in html
    assert "Mauchly\u2019s test undefined: fewer participants (2) than methods (3)" in html
    assert "Replication of the paper" not in html


def test_one_participant_two_methods_constant_answers(tmp_path):
    folder = write_pilot(tmp_path / "one", 1, ["a", "b"], ["q"])
    out = tmp_path / "out"
    res = run_cli("analyze", "--data", folder, "--out", out)
    assert res.returncode == 0, res.stderr
    stats = json.loads((out / "stats.json").read_text())
    notes = " | ".join(stats["notes"])
    assert "1 participant: the tests across participants" in notes
    assert "Likert 'q': the ANOVA is undefined (1 participant(s)" in notes
    assert "Top-2/3: not computed with 2 methods" in notes
    assert "Plackett-Luce: the worths cannot be estimated" in notes
    assert "position bias: not testable with 2 screen position(s)" in notes
    assert "Likert 'q': the Wilcoxon test is undefined for 1 of 1 pair(s)" in notes
    # R's friedman.test on one block of two: chi-squared = 1, p = 0.3173 (a ranked above b)
    f = stats["average_rank"]["friedman"]
    assert f["chi2"] == pytest.approx(1.0) and f["p"] == pytest.approx(0.31731050786291415)
    assert stats["likert"]["q"]["anova"]["F"] is None
    html = (out / "report.html").read_text()
    assert "Plackett-Luce: the worths cannot be estimated" in html


@pytest.mark.parametrize("n,methods,statements,constant,withdrawn", [
    (2, ["a", "b"], ["q"], True, 0),
    (3, ["a", "b", "c"], ["q"], True, 0),
    (1, ["a", "b", "c"], ["q"], False, 0),
    (2, ["a", "b", "c"], [], False, 0),
    (3, ["a", "b", "c"], ["q", "r"], False, 1),   # one excluded: 2 left
])
def test_tiny_pilots_never_traceback(tmp_path, n, methods, statements, constant, withdrawn):
    folder = write_pilot(tmp_path / "p", n, methods, statements, constant)
    if withdrawn:
        pp = pd.read_csv(folder / "participants.csv")
        pp.loc[:withdrawn - 1, "status"] = "withdrawn"
        pp.to_csv(folder / "participants.csv", index=False)
    out = tmp_path / "out"
    res = run_cli("analyze", "--data", folder, "--out", out)
    assert res.returncode == 0, res.stderr
    stats = json.loads((out / "stats.json").read_text())
    assert stats["n_participants"] == n - withdrawn
    assert stats["exclusions"]["n_excluded"] == withdrawn
    assert (out / "report.html").is_file() and (out / "figures" / "average_rank_box.png").is_file()
    # --paper adds the replication with its power table, whatever the design
    res = run_cli("analyze", "--data", folder, "--out", tmp_path / "paper", "--paper")
    assert res.returncode == 0, res.stderr
    power = json.loads((tmp_path / "paper" / "stats.json").read_text())["replication"]["power"]
    assert power and all("power_at_this_n" in row for row in power)


def test_power_from_a_pilot(tmp_path):
    folder = tmp_path / "pilot"
    assert run_cli("simulate", "--out", folder, "--participants", 4, "--seed", 3,
                   "--methods", "a,b,c", "--statements", "q", "--points", 7).returncode == 0
    res = run_cli("power", "--from-data", folder, "--participants", "5,10", "--sims", 20,
                  "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["model"]["points"] == 7
    # constant answers: no ranking model exists, said so (exit 2), not a NaN worth
    constant = write_pilot(tmp_path / "const", 3, ["a", "b", "c"], ["q"])
    res = run_cli("power", "--from-data", constant, "--participants", "5", "--sims", 5)
    assert res.returncode == 2 and "Plackett-Luce worths do not exist" in res.stderr


def test_power_of_an_effect_on_a_studys_own_methods():
    res = run_cli("power", "--effect", "scale2=1.5", "--methods", "edfm,sela,scale2",
                  "--participants", "10", "--sims", 20, "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["model"]["worth"]["scale2"] == 1.5
    res = run_cli("power", "--effect", "scale2=1.5", "--participants", "10", "--sims", 5)
    assert res.returncode == 2 and "unknown method 'scale2'" in res.stderr


def test_plackett_luce_without_an_estimate_says_so():
    # a always first, b second, c third: the worths run off to infinity
    ranks = np.tile([1, 2, 3], (9, 1))
    assert fit_plackett_luce(ranks, ["a", "b", "c"])["converged"] is False
    ranks = np.array([[1, 2, 3], [2, 1, 3], [3, 2, 1], [1, 3, 2]])
    assert fit_plackett_luce(ranks, ["a", "b", "c"])["converged"] is True


def test_rm_anova_with_identical_profiles_says_why():
    # every participant scores the methods 2, 3, 4: no residual variance, F infinite
    y = pd.DataFrame({"participant": np.repeat(["p1", "p2", "p3"], 3),
                      "method": ["a", "b", "c"] * 3, "score": [2, 3, 4] * 3})
    res = rm_anova(y, dv="score", within="method", subject="participant").iloc[0]
    assert math.isinf(res["F"])


# --------------------------------------------------------------------------- simulate

def test_simulate_writes_any_design_with_its_datapackage(tmp_path):
    folder = tmp_path / "s"
    res = run_cli("simulate", "--out", folder, "--participants", 3, "--seed", 1,
                  "--methods", "edfm,scale2=Scale x2", "--statements", "none",
                  "--identities", 4)
    assert res.returncode == 0, res.stderr
    rk = pd.read_csv(folder / "rankings.csv")
    assert set(rk["method"]) == {"edfm", "scale2"} and rk["identity"].nunique() == 4
    assert len(pd.read_csv(folder / "likert.csv")) == 0
    doc = json.loads((folder / "datapackage.json").read_text())
    assert doc["profile"] == "tabular-data-package"
    assert [r["path"] for r in doc["resources"]] == ["rankings.csv", "likert.csv",
                                                    "participants.csv"]
    assert doc["design"]["methods"][1] == {"id": "scale2", "label": "Scale x2",
                                           "source": "simulated", "params": {}}
    stats = stats_of(folder)
    assert stats["methods"] == ["edfm", "scale2"] and stats["likert"] == {}


@pytest.mark.parametrize("args,message", [
    (["--methods", "edfm,Sela"], "--methods: method id 'Sela' must match"),
    (["--methods", "edfm"], "--methods: 1 method(s) given; a study has 2 to 8"),
    (["--methods", "a,b,a"], "--methods: method 'a' is given twice"),
    (["--points", "12"], "--points must be from 2 to 11"),
    (["--methods", "a,b", "--prefer", "edfm"], "--prefer: unknown method 'edfm'"),
])
def test_simulate_design_options_are_checked(tmp_path, args, message):
    res = run_cli("simulate", "--out", tmp_path / "s", "--participants", 2, *args)
    assert res.returncode == 2 and message in res.stderr


def test_the_paper_study_gives_the_same_bytes_with_or_without_its_datapackage(tmp_path):
    # simulate --out writes datapackage.json; the paper's design read from it or from the
    # CSVs gives one stats.json and the same tables
    folder = tmp_path / "paper"
    assert run_cli("simulate", "--out", folder, "--participants", 12, "--seed", 1,
                   "--prefer", "edfm", "--strength", 1.5).returncode == 0
    alone = tmp_path / "alone"
    shutil.copytree(folder, alone, ignore=shutil.ignore_patterns("datapackage.json"))
    outs = []
    for data in (folder, alone):
        out = tmp_path / f"{data.name}_out"
        assert run_cli("analyze", "--data", data, "--out", out, "--no-figures").returncode == 0
        outs.append(out)
    a, b = outs
    stats = json.loads((a / "stats.json").read_text())
    assert stats["mode"]["name"] == "recommended" and "claims" in stats["replication"]
    # the paths differ in nothing the stats record: the bytes are the same
    assert (a / "stats.json").read_bytes() == (b / "stats.json").read_bytes()
    for table in (a / "tables").iterdir():
        assert table.read_bytes() == (b / "tables" / table.name).read_bytes(), table.name
