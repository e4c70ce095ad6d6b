"""Benchmark of `caristudy analyze`: 50, 1,000 and 10,000 simulated participants.

For each size a study is simulated (a planted preference for EDFM) and written
as the export CSVs.  Then:

* the whole shell command, ``caristudy analyze --data DIR --out OUT``, is run
  as a new process (interpreter start-up, imports, reading and validating the
  CSVs, every test, stats.json, tables, figures, report): wall and CPU seconds
  (the child's user + system time), beside two baselines run by the same
  script, ``python -c pass`` and ``caristudy --help``.  Targets (issue #20): with
  figures, 1,000 participants in under 3 s and 10,000 in under 10 s, wall;
* the analysis in this process, imports paid: seconds without figures and with,
  and the stages of the largest size (``AnalysisResult.timings``).

The machine may be shared: the load average is printed with the figures, and
``--repeat`` keeps the best of several runs.  For reference it also times the
per-participant Friedman tests done the straightforward way (one scipy call per
participant) against the vectorised call.

    .venv/bin/python benchmarks/analysis.py [--sizes 50,1000,10000] [--repeat 1] [--paper]
                                            [--shell-only]
"""
from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import scipy.stats as st  # noqa: E402

from analysis.pipeline import analyze  # noqa: E402
from analysis.preference import PreferenceModel  # noqa: E402
from analysis.synthetic import simulate_tables, write_tables  # noqa: E402
from analysis.stats import friedman_batch  # noqa: E402

TARGETS_S = {1000: 3.0, 10000: 10.0}  # the shell command, with figures, wall


def run_timed(args: list, repeat: int) -> tuple[float, float]:
    """Best wall and CPU seconds (user + system of the child) of a command over ``repeat`` runs."""
    env = dict(os.environ)
    # This tree first, whatever the virtualenv's editable install points at.
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in [env.get("PYTHONPATH")] if p])
    best_wall, best_cpu = np.inf, np.inf
    for _ in range(repeat):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        proc = subprocess.run(args, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if proc.returncode != 0:
            raise SystemExit(f"{' '.join(map(str, args))} failed ({proc.returncode}):\n"
                             f"{proc.stderr}")
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        best_wall, best_cpu = min(best_wall, wall), min(best_cpu, cpu)
    return best_wall, best_cpu


def caristudy(*args) -> list:
    return [sys.executable, "-m", "caristudy.cli", *map(str, args)]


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
    ap.add_argument("--shell-only", action="store_true",
                    help="time only the shell command (not the stages in this process)")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    paper = ["--paper"] if args.paper else []
    failed = False
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        datas = {}
        for n in sizes:
            datas[n] = tmp / f"data{n}"
            write_tables(simulate_tables(PreferenceModel.planted("edfm", 1.3), participants=n,
                                         seed=1), datas[n])

        # The shell command, a new process each time.
        py_wall, py_cpu = run_timed([sys.executable, "-c", "pass"], max(args.repeat, 3))
        help_wall, help_cpu = run_timed(caristudy("--help"), max(args.repeat, 3))
        print(f"`caristudy analyze --data DIR --out OUT` as a new process, with figures "
              f"(best of {args.repeat}; load average {os.getloadavg()[0]:.1f})")
        print(f"baselines: `python -c pass` {py_wall:.2f} s wall / {py_cpu:.2f} s CPU, "
              f"`caristudy --help` {help_wall:.2f} s wall / {help_cpu:.2f} s CPU")
        print(f"{'participants':>12} {'wall (s)':>9} {'CPU (s)':>8} {'x --help':>9}  target")
        for n in sizes:
            wall, cpu = run_timed(caristudy("analyze", "--data", datas[n], "--out",
                                            tmp / f"cli{n}", *paper), args.repeat)
            target = TARGETS_S.get(n)
            ok = target is None or wall < target
            failed |= not ok
            mark = "" if target is None else f"< {target:g} s {'ok' if ok else 'MISSED'}"
            print(f"{n:>12} {wall:>9.2f} {cpu:>8.2f} {wall / help_wall:>9.1f}  {mark}")
        print(f"(load average now {os.getloadavg()[0]:.1f})")
        if args.shell_only:
            return 1 if failed else 0

        # In this process: imports already paid, stages timed.
        write_tables(simulate_tables(participants=5, seed=0), tmp / "warm")
        analyze(data_dir=tmp / "warm", out=tmp / "warm_out", figures=True)
        print(f"\nin this process, imports paid:\n{'participants':>12} {'no figures (s)':>15} "
              f"{'with figures (s)':>17} {'us/participant':>15}")
        rows = []
        for n in sizes:
            t_plain, _ = time_analysis(datas[n], tmp / f"plain{n}", False, args.repeat,
                                       args.paper)
            t_fig, timings = time_analysis(datas[n], tmp / f"fig{n}", True, args.repeat,
                                           args.paper)
            print(f"{n:>12} {t_plain:>15.2f} {t_fig:>17.2f} {1e6 * t_fig / n:>15.0f}")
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
