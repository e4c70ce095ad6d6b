"""Analysis of the caricature study: the statistics of the paper's section 5.4.

Public API
----------
load, validate, read_csv_dir   -- read and check the export tables (StudyData)
ExclusionRules, apply_exclusions
run_analysis, write_outputs, analyze, AnalysisResult
friedman, friedman_batch, kendall_w, wilcoxon_r, pairwise_wilcoxon, holm, rm_anova
rank_cube, average_ranks, by_identity, top_k_counts, per_participant, position_bias
likert_means, analyze_statement
fit_plackett_luce
PreferenceModel, simulate_tables, write_tables
power_curve
"""
from analysis.data import StudyData, load, read_csv_dir, validate
from analysis.exclusions import ExclusionRules, apply_exclusions
from analysis.likert import analyze_statement, likert_means
from analysis.pipeline import AnalysisResult, analyze, run_analysis, write_outputs
from analysis.plackett_luce import fit_plackett_luce
from analysis.preference import PreferenceModel
from analysis.rankings import (RankCube, average_ranks, by_identity, per_participant,
                               position_bias, rank_cube, top_k_counts)
from analysis.simulate import simulate_tables, write_tables
from analysis.stats import (friedman, friedman_batch, holm, kendall_w, pairwise_wilcoxon,
                            rm_anova, wilcoxon_r)

__all__ = [
    "StudyData", "load", "read_csv_dir", "validate", "ExclusionRules", "apply_exclusions",
    "analyze_statement", "likert_means", "AnalysisResult", "analyze", "run_analysis",
    "write_outputs", "fit_plackett_luce", "PreferenceModel", "RankCube", "average_ranks",
    "by_identity", "per_participant", "position_bias", "rank_cube", "top_k_counts",
    "simulate_tables", "write_tables", "friedman", "friedman_batch", "holm", "kendall_w",
    "pairwise_wilcoxon", "rm_anova", "wilcoxon_r", "power_curve",
]


def __getattr__(name):
    # power imports the simulator lazily to keep `import analysis` light.
    if name == "power_curve":
        from analysis.power import power_curve
        return power_curve
    raise AttributeError(name)
