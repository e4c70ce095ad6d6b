"""Open-loop load on an asap pairwise study (issue #34): trial serve time and
answer integrity with many participants at once, on the production server.

Starts ``caristudy serve`` (Granian, SQLite in WAL mode; ``--workers`` server
processes, each with its own :class:`study_app.pairwise.AsapScheduler`
rebuilding the posterior from the database in the background) with an asap
study (the paper's five methods, 12 identities, ``--pairs`` answers each, no
Part 2), then lets ``--participants`` simulated people arrive open loop
(Poisson, ``--arrival-rate`` per second, whether or not the server keeps up)
and think ``--think`` seconds before each answer.  Each answer's reply carries
the next trial, whose asap pair is assigned in the answer's own transaction:
the answer endpoint's latency *is* the trial serve time.  Prints its p50/p99,
the participants at once, the lost and duplicated answers (must be 0), how
many distinct pairs the first trials of participants served at once got, and
the background rebuilds' cost.

Usage: python benchmarks/pairwise_load.py [--participants 200] [--pairs 20]
       [--arrival-rate 100] [--think 1-3] [--workers 2]
"""
from __future__ import annotations

import argparse
import json
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from server import check_db, free_port, make_stimuli, serve_cmd, start, stop  # noqa: E402

STUDY = """slug = "bench"
title = "Pairwise benchmark"
stimuli = "stimuli"
seed = 3
demographics = false
statements = []

[part1]
task = "pairwise"
design = "{design}"
pairs = {pairs}
"""


def concurrency(db):
    """Most participants between their first and last answer at one time."""
    con = sqlite3.connect(db)
    rows = con.execute("select participant_id, min(received_at), max(received_at) from answers "
                       "group by participant_id").fetchall()
    con.close()
    events = sorted([(a, 1) for _, a, _ in rows] + [(b, -1) for _, _, b in rows])
    now = best = 0
    for _, step in events:
        now += step
        best = max(best, now)
    return best


def spread(db, window_s=1.0):
    """Of the first trials assigned within ``window_s`` of each other: distinct pairs / trials."""
    con = sqlite3.connect(db)
    rows = con.execute(
        "select a.received_at, t.identity, l.method, r.method from trials t "
        "join trial_items l on l.trial_id = t.id and l.position = 1 "
        "join trial_items r on r.trial_id = t.id and r.position = 2 "
        "join answers a on a.trial_id = t.id where t.idx = 0 order by a.received_at").fetchall()
    con.close()
    return len({(i, frozenset((a, b))) for _, i, a, b in rows}), len(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--participants", type=int, default=200)
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--arrival-rate", type=float, default=100.0)
    ap.add_argument("--think", default="1-3")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--design", default="asap", choices=("asap", "random"),
                    help="random: the same load without the asap scheduler (the baseline)")
    ap.add_argument("--json", help="write the numbers here")
    args = ap.parse_args(argv)
    from caristudy.simulator import parse_think, run

    tmp = Path(tempfile.mkdtemp(prefix="caristudy-pairwise-bench-"))
    make_stimuli(tmp / "stimuli")
    study = tmp / "study.toml"
    study.write_text(STUDY.format(pairs=args.pairs, design=args.design))
    db = tmp / "bench.db"
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = start(serve_cmd(study, db, port, args.workers, args.threads), url)
    try:
        t0 = time.perf_counter()
        s = run(url + "/s/bench/", participants=args.participants,
                arrival_rate=args.arrival_rate, think=parse_think(args.think),
                seed=args.seed, retry_for=120)
        wall = time.perf_counter() - t0
    finally:
        stop(proc)
    check = check_db(db, s["acknowledged"])
    lat = s["latency_ms"]
    distinct, firsts = spread(db)
    out = {"participants": args.participants, "completed": s["completed"],
           "design": args.design, "pairs_each": args.pairs, "workers": args.workers,
           "arrival_rate": args.arrival_rate, "think_s": args.think,
           "participants_at_once": concurrency(db), "answers": s["answers_acknowledged"],
           "serve_ms": lat, "request_ms": s["request_latency_ms"],
           "lost": check["lost"], "duplicated": check["duplicated"], "stored": check["stored"],
           "errors": s["errors"][:3], "first_trials_distinct_pairs": distinct,
           "first_trials": firsts, "wall_s": round(wall, 1)}
    print(json.dumps(out, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    ok = (not s["errors"] and check["lost"] == check["duplicated"] == 0
          and s["completed"] == args.participants and check["stored"] == args.participants * args.pairs)
    print("pairwise load " + ("OK" if ok else "FAILED")
          + f": p99 trial serve time {lat['p99']:.1f} ms (target < 50 ms)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
