# R's values for tests/analysis/test_conditions.py on a two-condition export:
#   Rscript ref.R DIR INCLUDE_PILOT(true|false)
# Likert: afex::aov_ez(between = "condition", within = "method") per statement on the
# methods both conditions share (Type III; es = "pes"; uncorrected and Greenhouse-Geisser).
# Rankings: wilcox.test(a, b) (defaults) of the participants' average ranks of each shared
# method, a = the first condition by name, b = the second; Holm over the methods.
suppressMessages(library(afex))
suppressMessages(library(jsonlite))
args <- commandArgs(trailingOnly = TRUE)
dir <- args[1]
include_pilot <- identical(args[2], "true")
cc <- c(participant = "character", condition = "character", method = "character")
pp <- read.csv(file.path(dir, "participants.csv"), colClasses = c(participant = "character",
               condition = "character", pilot = "character"))
pp <- pp[pp$status == "completed" & (include_pilot | pp$pilot == "false"), ]
rk <- read.csv(file.path(dir, "rankings.csv"), colClasses = cc)
lk <- read.csv(file.path(dir, "likert.csv"), colClasses = cc)
rk <- rk[rk$participant %in% pp$participant, ]
lk <- lk[lk$participant %in% pp$participant, ]
conds <- sort(unique(pp$condition))
shared <- Reduce(intersect, lapply(conds, function(k) unique(rk$method[rk$condition == k])))
shared <- unique(rk$method)[unique(rk$method) %in% shared]
out <- list(conditions = conds, shared = shared, likert = list(), rankings = list())
for (s in sort(unique(lk$statement))) {
  d <- lk[lk$statement == s & lk$method %in% shared, ]
  a0 <- aov_ez("participant", "score", d, between = "condition", within = "method",
               anova_table = list(correction = "none", es = "pes"))
  gg <- aov_ez("participant", "score", d, between = "condition", within = "method",
               anova_table = list(correction = "GG", es = "pes"))
  t0 <- a0$anova_table; tg <- gg$anova_table
  adj <- summary(a0$Anova, multivariate = FALSE)$pval.adjustments
  rows <- list()
  names_r <- c("condition", "method", "condition:method")
  names_py <- c("condition", "method", "Interaction")
  for (i in seq_along(names_r)) {
    r <- names_r[i]
    rows[[names_py[i]]] <- list(F = t0[r, "F"], df1 = t0[r, "num Df"], df2 = t0[r, "den Df"],
                               p = t0[r, "Pr(>F)"], np2 = t0[r, "pes"],
                               eps_gg = if (r == "condition") NA else adj[r, "GG eps"],
                               p_gg = if (r == "condition") NA else tg[r, "Pr(>F)"])
  }
  out$likert[[s]] <- rows
}
avg <- aggregate(rank ~ participant + condition + method, data = rk, FUN = mean)
ps <- c()
for (m in shared) {
  a <- round(avg$rank[avg$method == m & avg$condition == conds[1]], 9)
  b <- round(avg$rank[avg$method == m & avg$condition == conds[2]], 9)
  w <- suppressWarnings(wilcox.test(a, b))
  out$rankings[[m]] <- list(U = unname(w$statistic), p = w$p.value)
  ps <- c(ps, w$p.value)
}
holm <- p.adjust(ps, "holm")
for (i in seq_along(shared)) out$rankings[[shared[i]]]$p_holm <- holm[i]
cat(toJSON(out, auto_unbox = TRUE, digits = NA, na = "null", pretty = TRUE), "\n")
