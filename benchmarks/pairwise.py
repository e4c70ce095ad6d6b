"""Benchmark of the pair designs: how fast each recovers known scores, against ranking.

Simulated observers with known scores, for 5 and 8 methods x 12 identities:

* true scores ``s[i, m] = mu_m + gamma_im`` (JOD), ``mu_m ~ N(0, 0.8^2)``,
  ``gamma_im ~ N(0, 0.4^2)``, centred per identity;
* each observer has a taste bias per method, ``b_om ~ N(0, 0.3^2)`` JOD (the
  same for every identity), and a side bias ``delta_o ~ N(0, 0.15^2)`` JOD in
  favour of the left image;
* a 2AFC answer is Thurstone Case V: left is chosen with probability
  ``Phi((s_l + b_l + delta - s_r - b_r) / 1.4826)`` (1 JOD = 75 %);
* a ranking trial (the paper's task: all methods of one identity at once) orders
  ``s_m + b_m + e_m`` with ``e_m ~ N(0, 1.4826^2 / 2)`` independent, so that each
  of its ``k (k - 1) / 2`` implied pairs has the 2AFC's probability
  marginally (the answers of one ranking are not independent, which is
  ranking's real handicap; a ranking is not made noisier than 2AFC answers).

Designs (``study_app/pairs.py``): ``full`` (each participant answers every pair
of every identity in a shuffled order), ``random`` (60 distinct pairs per
participant), ``asap`` (participants in waves of 25 at once, 60 answers each;
before every answer of the wave a batch of 25 pairs is taken from the posterior
of all the answers given so far), and ``ranking`` (each participant ranks the k
methods of each of the 12 identities, one trial per identity, in a random
order; the implied pairs are scaled).  Every design is scaled the same way,
per identity, by ``analysis.pairwise.pw_scale`` (pwcmp's scaling), at budgets
on a sqrt(2) grid of participant time.

Error: RMSE between the recovered and the true per-identity scores (JOD) over
all identities and methods, and Kendall's tau between the two orders per
identity, averaged; mean over replications.

Participant time (a documented assumption: no study has measured either yet):
a 2AFC answer takes 3.0 s; a ranking trial of k items takes
``15 s * (k log2 k) / (5 log2 5)``, the simulator's median ranking time of 15 s
for the paper's 5 items (``analysis/synthetic.py``) scaled by the comparisons
a sort needs (15.0 s for 5 items, 31.0 s for 8).

Held out: the reported run uses seeds 1000 + r; the designs' parameters (wave
size, answers per participant, EP tolerance) were fixed on seeds 0-9 and
nothing is tuned on the reported seeds.

    .venv/bin/python benchmarks/pairwise.py [--reps 10] [--methods 5,8] [--seed 1000]
                                            [--out docs/pairwise_efficiency.png]
    .venv/bin/python benchmarks/pairwise.py --methods 8 --reps 3 --seed 2000 --spread 3 --out /tmp/wide.png
    .venv/bin/python benchmarks/pairwise.py --timing
    .venv/bin/python benchmarks/pairwise.py --pwcmp-git-dir /path/to/mantiuk+pwcmp/repo
"""
from __future__ import annotations

import argparse
import io
import math
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import scipy.stats as st  # noqa: E402

from analysis.pairwise import SIGMA, analyze_pairwise, comparison_matrix, pw_scale  # noqa: E402
from study_app import pairs as P  # noqa: E402

N_IDENTITIES = 12
T_2AFC_S = 3.0
PER_PARTICIPANT = 60          # answers per participant, random and asap
WAVE = 25                     # asap: participants at once
FULL_REPEATS = 8              # the budget: 8 participants' worth of the full design
EP_TOL = 1e-6                 # asap's posterior in the benchmark (the server default is 1e-9)


def t_rank_s(k: int) -> float:
    return 15.0 * (k * math.log2(k)) / (5 * math.log2(5))


class World:
    """One replication: true scores, and observers drawn on demand (seeded)."""

    def __init__(self, k: int, seed: int, spread: float = 1.0):
        self.k = k
        self.rng = np.random.default_rng(seed)
        mu = self.rng.normal(0, 0.8 * spread, k)
        s = mu[None, :] + self.rng.normal(0, 0.4 * spread, (N_IDENTITIES, k))
        self.truth = s - s.mean(axis=1, keepdims=True)
        self.ids = [f"id{i:02d}" for i in range(N_IDENTITIES)]
        self.methods = [f"m{j}" for j in range(k)]
        self._obs = {}

    def observer(self, o):
        if o not in self._obs:
            self._obs[o] = (self.rng.normal(0, 0.3, self.k), self.rng.normal(0, 0.15))
        return self._obs[o]

    def answer(self, o, i, left, right) -> int:
        """The winner's index, for observer o shown (left, right) of identity i."""
        b, side = self.observer(o)
        d = self.truth[i, left] + b[left] + side - self.truth[i, right] - b[right]
        return left if self.rng.random() < st.norm.cdf(d / SIGMA) else right

    def rank(self, o, i) -> np.ndarray:
        """Methods from best to worst, for observer o ranking identity i."""
        b, _ = self.observer(o)
        v = self.truth[i] + b + self.rng.normal(0, SIGMA / math.sqrt(2), self.k)
        return np.argsort(-v)


def _streams_full(w: World, n: int, seed: int):
    mi = {m: j for j, m in enumerate(w.methods)}
    ii = {v: j for j, v in enumerate(w.ids)}
    out, o = [], 0
    while len(out) < n:
        for p in P.full_design(w.ids, w.methods, f"full{o}", seed=seed):
            if len(out) == n:
                break
            i, l, r = ii[p.identity], mi[p.left], mi[p.right]
            win = w.answer(("full", o), i, l, r)
            out.append((i, win, r if win == l else l))
        o += 1
    return out


def _streams_random(w: World, n: int, seed: int):
    mi = {m: j for j, m in enumerate(w.methods)}
    ii = {v: j for j, v in enumerate(w.ids)}
    out, o = [], 0
    while len(out) < n:
        for p in P.random_design(w.ids, w.methods, PER_PARTICIPANT, f"rand{o}", seed=seed):
            if len(out) == n:
                break
            i, l, r = ii[p.identity], mi[p.left], mi[p.right]
            win = w.answer(("random", o), i, l, r)
            out.append((i, win, r if win == l else l))
        o += 1
    return out


def _streams_asap(w: World, n: int, seed: int):
    mi = {m: j for j, m in enumerate(w.methods)}
    ii = {v: j for j, v in enumerate(w.ids)}
    out, answers, step, wave = [], [], 0, 0
    hand_out = np.random.default_rng([seed, 11])
    while len(out) < n:
        for _ in range(PER_PARTICIPANT):                     # the wave's answers, in lock step
            post = P.posterior(answers, w.ids, w.methods, tol=EP_TOL)
            batch = P.asap_batch(post, WAVE, seed=seed, batch=step)
            step += 1
            # the batch's pairs go to the wave's participants in a random order (as
            # asap's PwcmpASAPScheduler hands out its batch), not rank j to participant j
            for o, j in enumerate(hand_out.permutation(WAVE)):
                p = batch[j]
                if len(out) == n:
                    return out
                i, l, r = ii[p.identity], mi[p.left], mi[p.right]
                win = w.answer(("asap", wave, o), i, l, r)
                lose = r if win == l else l
                out.append((i, win, lose))
                answers.append({"identity": p.identity, "left": p.left, "right": p.right,
                                "chosen": w.methods[win]})
        wave += 1
    return out


def _streams_ranking(w: World, n_trials: int, seed: int):
    rng = np.random.default_rng([seed, 7])
    out, o = [], 0
    while len(out) < n_trials:
        for i in rng.permutation(N_IDENTITIES):
            if len(out) == n_trials:
                break
            order = w.rank(("ranking", o), int(i))
            out.append([(int(i), int(order[a]), int(order[b]))
                        for a in range(w.k) for b in range(a + 1, w.k)])
        o += 1
    return out


def _errors(w: World, games) -> dict:
    """Errors of the per-identity scores recovered from (identity, winner, loser) games:
    ``rmse`` (JOD) and ``tau`` (Kendall, mean over identities) of pwcmp's scaling
    (``pw_scale``, what the analysis reports), and ``rmse_ep`` of the EP posterior
    means (asap's own state, a Bayesian estimate with the prior N(0, 0.5))."""
    D = np.zeros((N_IDENTITIES, w.k, w.k))
    g = np.asarray(games, dtype=np.int64).reshape(-1, 3)
    np.add.at(D, (g[:, 0], g[:, 1], g[:, 2]), 1)
    est = np.array([pw_scale(D[i])[0] for i in range(N_IDENTITIES)])
    rmse = float(np.sqrt(np.mean((est - w.truth) ** 2)))
    taus = [st.kendalltau(est[i], w.truth[i]).statistic if np.ptp(est[i]) > 0 else 0.0
            for i in range(N_IDENTITIES)]
    players = np.stack([g[:, 0] * w.k + g[:, 1], g[:, 0] * w.k + g[:, 2]], axis=1)
    mean = P.ep_solve(players, N_IDENTITIES, w.k)[0] * P.JOD_PER_UNIT
    mean -= mean.mean(axis=1, keepdims=True)
    rmse_ep = float(np.sqrt(np.mean((mean - w.truth) ** 2)))
    return {"rmse": rmse, "tau": float(np.mean(taus)), "rmse_ep": rmse_ep}


def replicate(k: int, seed: int, spread: float = 1.0) -> pd.DataFrame:
    w = World(k, seed, spread)
    budget_answers = FULL_REPEATS * N_IDENTITIES * k * (k - 1) // 2
    budget_s = budget_answers * T_2AFC_S
    times = budget_s / 2 ** (np.arange(10, -1, -1) / 2)          # sqrt(2) grid, 1/32 .. 1 of the budget
    n_max = budget_answers
    streams = {"full": _streams_full(w, n_max, seed),
               "random": _streams_random(w, n_max, seed),
               "asap": _streams_asap(w, n_max, seed)}
    trials = _streams_ranking(w, int(budget_s // t_rank_s(k)), seed)
    rows = []
    for t in times:
        n = int(round(t / T_2AFC_S))
        for design, stream in streams.items():
            rows.append({"k": k, "seed": seed, "design": design, "minutes": t / 60, "answers": n,
                         **_errors(w, stream[:n])})
        m = int(t // t_rank_s(k))
        rows.append({"k": k, "seed": seed, "design": "ranking", "minutes": t / 60,
                     "answers": m * k * (k - 1) // 2,
                     **_errors(w, [g for trial in trials[:m] for g in trial])})
    return pd.DataFrame(rows)


def crossing(curve: pd.DataFrame, target: float, metric: str = "rmse") -> float:
    """Answers at which a mean-RMSE curve first reaches ``target`` (log-linear interpolation), or nan."""
    x, y = curve["answers"].to_numpy(float), curve[metric].to_numpy(float)
    for j in range(len(x)):
        if y[j] <= target:
            if j == 0:
                return x[0]
            f = (y[j - 1] - target) / (y[j - 1] - y[j])
            return float(np.exp(np.log(x[j - 1]) + f * (np.log(x[j]) - np.log(x[j - 1]))))
    return float("nan")


def summarise(df: pd.DataFrame) -> pd.DataFrame:
    """Per k and design: final errors, and the share of full's budget (in participant
    time) at which the mean error curve first reaches full's final error."""
    mean = df.groupby(["k", "design", "minutes"], as_index=False)[["answers", "rmse", "rmse_ep", "tau"]].mean()
    out = []
    for k, sub in mean.groupby("k"):
        full = sub[sub.design == "full"].sort_values("minutes")
        budget = float(full["answers"].iloc[-1])
        row_k = []
        for design, curve in sub.groupby("design"):
            curve = curve.sort_values("minutes")
            # x in 2AFC-answer equivalents of participant time (ranking included)
            xs = curve.assign(answers=curve["minutes"] * 60 / T_2AFC_S)
            row = {"k": k, "design": design}
            for metric in ("rmse", "rmse_ep"):
                target = float(full[metric].iloc[-1])
                row[f"final_{metric}"] = float(curve[metric].iloc[-1])
                row[f"share_of_budget_to_full_final_{metric}"] = crossing(xs, target, metric) / budget
            row["final_tau"] = float(curve["tau"].iloc[-1])
            row_k.append(row)
        out.extend(row_k)
    return pd.DataFrame(out)


def plot(df: pd.DataFrame, path: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.ticker
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    mean = df.groupby(["k", "design", "minutes"], as_index=False)[["answers", "rmse", "rmse_ep", "tau"]].mean()
    sd = df.groupby(["k", "design", "minutes"], as_index=False)[["rmse", "rmse_ep", "tau"]].std()
    n_rep = df["seed"].nunique()
    ks = sorted(mean["k"].unique())
    fig = Figure(figsize=(5.4 * len(ks), 11.0), dpi=120)
    FigureCanvasAgg(fig)
    style = {"full": ("tab:blue", "o"), "random": ("tab:orange", "s"), "asap": ("tab:green", "^"),
             "ranking": ("tab:red", "D")}
    for c, k in enumerate(ks):
        for r, metric in enumerate(("rmse", "rmse_ep", "tau")):
            ax = fig.add_subplot(3, len(ks), r * len(ks) + c + 1)
            for design, (color, marker) in style.items():
                m = mean[(mean.k == k) & (mean.design == design)].sort_values("minutes")
                s = sd[(sd.k == k) & (sd.design == design)].sort_values("minutes")
                se = s[metric].to_numpy() / math.sqrt(n_rep)
                label = design if design != "ranking" else f"ranking ({t_rank_s(k):.0f} s/trial)"
                ax.errorbar(m["minutes"] / 60, m[metric], yerr=se, color=color, marker=marker, ms=4,
                            lw=1.2, capsize=2, label=label)
            full = mean[(mean.k == k) & (mean.design == "full")].sort_values("minutes")
            if metric.startswith("rmse"):
                ax.axhline(full[metric].iloc[-1], color="tab:blue", lw=0.8, ls=":")
                ax.axvline(full["minutes"].iloc[-1] / 120, color="0.5", lw=0.8, ls="--")
                ax.set_yscale("log")
                ax.set_ylabel("RMSE, per-identity scores [JOD]\n" +
                              ("pwcmp scaling (pw_scale)" if metric == "rmse" else "EP posterior means"))
                if metric == "rmse":
                    ax.set_title(f"{k} methods x {N_IDENTITIES} identities, mean of {n_rep} "
                                 "replications (bars: s.e.)\ndotted: full's final error; dashed: half "
                                 "full's budget", fontsize=9)
            else:
                ax.set_ylabel("Kendall's tau with the truth (per identity, mean)")
                ax.legend(fontsize=8, loc="lower right")
            ax.set_xscale("log")
            ax.set_xlabel(f"participant time [hours] (2AFC: {T_2AFC_S:.0f} s per answer)")
            ax.xaxis.set_major_locator(matplotlib.ticker.LogLocator(subs=(1, 2, 5)))
            ax.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
            if metric.startswith("rmse"):
                ax.yaxis.set_major_locator(matplotlib.ticker.LogLocator(subs=(1, 2, 5)))
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
            ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            top = ax.secondary_xaxis("top", functions=(lambda h: h * 3600 / T_2AFC_S,
                                                       lambda a: a * T_2AFC_S / 3600))
            top.set_xlabel("2AFC answers", fontsize=8)
            top.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
            top.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            top.tick_params(labelsize=7)
            ax.grid(True, which="both", lw=0.3, alpha=0.5)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def timing() -> None:
    """Batch for 200 participants on 8 methods x 12 identities, and the posterior rebuild."""
    w = World(8, 0)
    answers = []
    rng = np.random.default_rng(1)
    for _ in range(6000):
        i = int(rng.integers(N_IDENTITIES))
        a, b = rng.choice(8, 2, replace=False)
        win = w.answer(("t", int(rng.integers(200))), i, int(a), int(b))
        answers.append({"identity": w.ids[i], "left": w.methods[a], "right": w.methods[b],
                        "chosen": w.methods[win]})
    for n in (0, 600, 6000):
        best_post, best_batch = math.inf, math.inf
        for rep in range(5):
            t = time.perf_counter()
            post = P.posterior(answers[:n], w.ids, w.methods)
            best_post = min(best_post, time.perf_counter() - t)
            t = time.perf_counter()
            P.asap_batch(post, 200, seed=0, batch=rep)
            best_batch = min(best_batch, time.perf_counter() - t)
        print(f"{n:5d} answers: posterior rebuild {best_post * 1000:7.1f} ms ({post.iterations} EP sweeps), "
              f"batch of 200 pairs {best_batch * 1000:5.2f} ms (best of 5)")


def pwcmp_check(git_dir: str) -> None:
    """Our scaling against pwcmp's published output on its example data (mantiuk/pwcmp).

    ``examples/ex3_tmo_cmp_scaled.csv`` was last written at commit 80ab538 by
    ``examples/ex3b_tmo_cmp_step1_scale.m`` (``pw_scale_table`` with the default
    Gaussian prior and mean0, 500 bootstrap samples) from that commit's
    ``ex3_tmo_cmp_data.csv``, whose ``selection = 1`` then meant that
    ``condition_1`` was chosen (the file's column was flipped later, at a519d26).
    """
    commit = "80ab538"

    def show(path):
        return subprocess.run(["git", f"--git-dir={git_dir}", "show", f"{commit}:{path}"],
                              capture_output=True, text=True, check=True).stdout

    data = pd.read_csv(io.StringIO(show("examples/ex3_tmo_cmp_data.csv")))
    published = pd.read_csv(io.StringIO(show("examples/ex3_tmo_cmp_scaled.csv")))
    df = pd.DataFrame({"participant": data["observer"], "trial": np.arange(len(data)),
                       "identity": data["scene"], "left": data["condition_1"], "right": data["condition_2"],
                       "chosen": np.where(data["selection"] == 1, data["condition_1"], data["condition_2"]),
                       "rt_ms": 0})
    conditions = sorted(set(df["left"]) | set(df["right"]))
    res = analyze_pairwise(df, conditions, bootstrap=500, seed=0)
    worst, worst_ci = 0.0, 0.0
    for scope in ["all"] + sorted(df["identity"].unique()):
        sub = df if scope == "all" else df[df["identity"] == scope]
        q, _ = pw_scale(comparison_matrix(sub, conditions))
        pub = published[published["scene"] == scope].set_index("tmo").loc[conditions]
        diff = np.abs(q - pub["jod"].to_numpy()).max()
        ours = res.table[res.table["scope"] == ("pooled" if scope == "all" else scope)].set_index("method")
        ours = ours.loc[conditions]
        ci = max(np.abs(ours["ci_low"] - pub["jod_low"]).max(), np.abs(ours["ci_high"] - pub["jod_high"]).max())
        width = (pub["jod_high"] - pub["jod_low"]).mean()
        worst, worst_ci = max(worst, diff), max(worst_ci, ci)
        print(f"{scope:11s} {len(sub):4d} answers: max |JOD - published| = {diff:.2e}; "
              f"CI ends differ by <= {ci:.3f} JOD (published mean CI width {width:.2f}; other random draws)")
    print(f"largest JOD difference {worst:.2e}, largest CI-end difference {worst_ci:.3f} JOD")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--methods", default="5,8")
    ap.add_argument("--seed", type=int, default=1000, help="first seed (reported runs: 1000; development: 0)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "pairwise_efficiency.png")
    ap.add_argument("--spread", type=float, default=1.0,
                    help="multiply the true scores' spread (the reported run: 1; a wide-spread check: 3)")
    ap.add_argument("--csv", type=Path, default=None, help="also write every replication's rows")
    ap.add_argument("--timing", action="store_true", help="only time the batch and the posterior rebuild")
    ap.add_argument("--pwcmp-git-dir", default=None, help="only check against pwcmp's published example")
    args = ap.parse_args(argv)
    if args.timing:
        timing()
        return 0
    if args.pwcmp_git_dir:
        pwcmp_check(args.pwcmp_git_dir)
        return 0
    frames = []
    t0 = time.perf_counter()
    for k in [int(x) for x in args.methods.split(",")]:
        for r in range(args.reps):
            frames.append(replicate(k, args.seed + r, args.spread))
            print(f"k={k} replication {r + 1}/{args.reps} done ({time.perf_counter() - t0:.0f} s)", flush=True)
    df = pd.concat(frames, ignore_index=True)
    if args.csv:
        df.to_csv(args.csv, index=False)
    mean = df.groupby(["k", "design", "minutes"], as_index=False)[["answers", "rmse", "rmse_ep", "tau"]].mean()
    with pd.option_context("display.width", 200, "display.max_rows", 500):
        print(mean.round(4).to_string(index=False))
        print(summarise(df).round(4).to_string(index=False))
    print("wrote", plot(df, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
