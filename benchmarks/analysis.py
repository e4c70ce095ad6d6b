"""Benchmark of `caristudy analyze`: 50, 1,000 and 10,000 simulated participants.

For each size a study is simulated (a planted preference for EDFM) and written
as the export CSVs; then the full analysis is timed as `caristudy analyze
--data DIR --out OUT` runs it (read and validate the CSVs, exclusions, every
test, stats.json, tables, report), without figures and with.  Targets
(issue 7): 10,000 participants in under 10 s with figures, 1,000 in under 3 s,
cost growing no faster than linearly.  For reference it also times the
per-participant Friedman tests done the straightforward way (one scipy call
per participant) against the vectorised call.

    .venv/bin/python benchmarks/analysis.py [--sizes 50,1000,10000] [--repeat 1] [--paper]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import scipy.stats as st  # noqa: E402

from analysis.pipeline import analyze  # noqa: E402
from analysis.preference import PreferenceModel  # noqa: E402
from analysis.synthetic import simulate_tables, write_tables  # noqa: E402
from analysis.stats import friedman_batch  # noqa: E402

TARGETS_S = {1000: 3.0, 10000: 10.0}  # with figures


def time_analysis(data: Path, out: Path, figures: bool, repeat: int,
                  paper: bool = False) -> tuple[float, dict]:
    best, timings = np.inf, {}
    for _ in range(repeat):
        t = time.perf_counter()
        result = analyze(data_dir=data, out=out, figures=figures, paper=paper)
        dt = time.perf_counter() - t
        if dt < best:
            best, timings = dt, result.timings
    return best, timings


def loop_vs_vectorised(n: int) -> tuple[float, float]:
    ranks = PreferenceModel.uniform().sample_ranks(n, 12, list("abcde"), np.random.default_rng(0))
    t = time.perf_counter()
    for x in ranks:
        st.friedmanchisquare(*x.T)
    loop = time.perf_counter() - t
    t = time.perf_counter()
    friedman_batch(ranks)
    return loop, time.perf_counter() - t


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="50,1000,10000")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--paper", action="store_true",
                    help="paper mode (`caristudy analyze --paper`: calls on uncorrected p)")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    # Warm-up: imports and first-call costs of pandas/pingouin/matplotlib.
    with tempfile.TemporaryDirectory() as tmp:
        write_tables(simulate_tables(participants=5, seed=0), Path(tmp) / "d")
        analyze(data_dir=Path(tmp) / "d", out=Path(tmp) / "o", figures=True)

    print(f"{'participants':>12} {'no figures (s)':>15} {'with figures (s)':>17} "
          f"{'us/participant':>15}  target")
    rows = []
    failed = False
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            data = Path(tmp) / f"data{n}"
            write_tables(simulate_tables(PreferenceModel.planted("edfm", 1.3), participants=n,
                                         seed=1), data)
            t_plain, _ = time_analysis(data, Path(tmp) / f"plain{n}", False, args.repeat,
                                       args.paper)
            t_fig, timings = time_analysis(data, Path(tmp) / f"fig{n}", True, args.repeat,
                                           args.paper)
            target = TARGETS_S.get(n)
            ok = target is None or t_fig < target
            failed |= not ok
            mark = "" if target is None else f"< {target:g} s {'ok' if ok else 'MISSED'}"
            print(f"{n:>12} {t_plain:>15.2f} {t_fig:>17.2f} {1e6 * t_fig / n:>15.0f}  {mark}")
            rows.append((n, t_plain, t_fig, timings))
    n, _, _, timings = rows[-1]
    stages = ", ".join(f"{k} {v:.2f}" for k, v in timings.items() if k != "total")
    print(f"stages at {n} participants (s): {stages}")
    if len(rows) >= 2:
        (n0, a0, _, _), (n1, a1, _, _) = rows[-2], rows[-1]
        print(f"growth {n0} -> {n1} participants ({n1 / n0:.0f}x): time x{a1 / a0:.1f} "
              f"(without figures)")
    loop, vec = loop_vs_vectorised(2000)
    print(f"per-participant Friedman, 2,000 participants: one scipy call each {loop:.2f} s, "
          f"vectorised {vec:.3f} s ({loop / vec:.0f}x)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
