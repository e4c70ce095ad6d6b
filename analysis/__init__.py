"""Analysis of the caricature study: the statistics of the paper's section 5.4.

Public API (imported on first use, so that ``analysis.preference`` stays light
for the study app's simulator)
----------
load, validate, read_csv_dir, StudyData       -- read and check the export tables
ExclusionRules, apply_exclusions              -- who is left out, and why
run_analysis, write_outputs, analyze, AnalysisResult
friedman, friedman_batch, kendall_w, wilcoxon_r, pairwise_wilcoxon, holm, rm_anova, sphericity
rank_cube, RankCube, average_ranks, by_identity, top_k_counts, per_participant,
per_participant_top1, position_bias
likert_means, analyze_statement
fit_plackett_luce
PreferenceModel, simulate_tables, write_tables
power_curve, fit_model, paper_power
replicate                                     -- the paper's published values beside a study's
mixed_anova, mann_whitney                     -- between-subject conditions compared
"""
import importlib

_EXPORTS = {
    "analysis.data": ["StudyData", "load", "read_csv_dir", "validate"],
    "analysis.exclusions": ["ExclusionRules", "apply_exclusions"],
    "analysis.pipeline": ["AnalysisResult", "analyze", "run_analysis", "write_outputs"],
    "analysis.stats": ["friedman", "friedman_batch", "holm", "kendall_w", "pairwise_wilcoxon",
                       "rm_anova", "sphericity", "wilcoxon_r"],
    "analysis.rankings": ["RankCube", "average_ranks", "by_identity", "per_participant",
                          "per_participant_top1", "position_bias", "rank_cube", "top_k_counts"],
    "analysis.likert": ["analyze_statement", "likert_means"],
    "analysis.plackett_luce": ["fit_plackett_luce"],
    "analysis.preference": ["PreferenceModel"],
    "analysis.synthetic": ["simulate_tables", "write_tables"],
    "analysis.power": ["power_curve", "fit_model", "paper_power"],
    "analysis.replication": ["replicate"],
    "analysis.conditions": ["mann_whitney", "mixed_anova"],
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name):
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'analysis' has no attribute {name!r}")


def __dir__():
    return __all__
