"""Throughput, latency and crash safety of the study server.

1. Starts the production server (``caristudy serve``: Granian, SQLite in WAL
   mode) on loopback and runs the simulator with 50 concurrent participants
   through complete studies: prints answers per second, p50/p99 latency of the
   answer endpoint, and lost or duplicated answers (must be 0).
2. Runs the simulator again and SIGKILLs the whole server mid-run, restarts
   it, lets the participants resume: every acknowledged answer must be in the
   database exactly once.
3. Right after each steady-load round (3 by default), runs a bare Flask
   endpoint doing one SQLite insert per request on the same server stack and
   under the same load (same client, same concurrency, same number of
   requests), and prints our throughput as a ratio of it, per round and the
   median.

Usage: python benchmarks/server.py [--participants 200] [--concurrency 50]
       [--workers 2] [--threads 1] [--rounds 3]
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

METHODS = ("original", "edfm", "sela", "geo1", "geo2", "deep")


# --------------------------------------------------------------- bare endpoint
def bare_app():
    """Flask app: POST /answer inserts one row into SQLite (WAL), nothing else."""
    from flask import Flask, jsonify, request

    db = os.environ["BENCH_BARE_DB"]
    local = threading.local()
    app = Flask(__name__)

    def conn():
        if not hasattr(local, "c"):
            local.c = sqlite3.connect(db, timeout=10, isolation_level=None)
            local.c.execute("pragma journal_mode=wal")
            local.c.execute("pragma synchronous=normal")
        return local.c

    @app.post("/answer")
    def answer():
        body = request.get_json()
        c = conn()
        c.execute("insert into answers (submission_id, payload) values (?, ?)",
                  (body["submission_id"], json.dumps(body)))
        return jsonify(status="stored"), 201

    @app.get("/api/studies")
    def ping():
        return jsonify(studies=[])

    return app


# ----------------------------------------------------------------- helpers
def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_up(url, proc, timeout=30):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"server exited:\n{proc.stdout.read().decode()}")
        try:
            with urllib.request.urlopen(url + "/api/studies", timeout=1):
                return
        except OSError:
            time.sleep(0.05)
    raise SystemExit("server did not start")


def make_stimuli(folder: Path, n=12):
    from PIL import Image, ImageDraw

    (folder / "images").mkdir(parents=True)
    lines = ["image_id,identity,method,file"]
    for i in range(1, n + 1):
        for k, m in enumerate(METHODS):
            image_id = f"{i:02d}{k}{abs(hash((i, m))) % 10**6:06d}"
            img = Image.new("RGB", (96, 96), (200 - 8 * i, 160 + 10 * k, 140))
            ImageDraw.Draw(img).ellipse([20, 10, 76, 86], outline=(60, 40, 40), width=3)
            img.save(folder / "images" / f"{image_id}.png")
            lines.append(f"{image_id},id{i:02d},{m},images/{image_id}.png")
    (folder / "manifest.csv").write_text("\n".join(lines) + "\n")


SERVE_ARGS = []  # --serve-args


def serve_cmd(study, db, port, workers, threads):
    return [sys.executable, "-m", "caristudy.cli", "serve", "--study", str(study), "--db",
            str(db), "--port", str(port), "--workers", str(workers), "--threads", str(threads),
            "--insecure-cookies", "--enrol-limit", "0", *SERVE_ARGS]


def start(cmd, url, env=None):
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True, env=dict(os.environ, **(env or {})))
    wait_up(url, proc)
    return proc


def stop(proc, sig=signal.SIGTERM):
    if proc.poll() is None:
        os.killpg(proc.pid, sig)
        proc.wait(15)


def check_db(db, acknowledged):
    con = sqlite3.connect(db)
    rows = con.execute("select p.public_id, a.trial_id, a.submission_id from answers a "
                       "join participants p on p.id = a.participant_id").fetchall()
    con.close()
    stored = {}
    for r in rows:
        stored[r] = stored.get(r, 0) + 1
    lost = sum(1 for a in acknowledged if a not in stored)
    duplicated = sum(n - 1 for n in stored.values() if n > 1)
    per_trial = {}
    for _, trial, _ in rows:
        per_trial[trial] = per_trial.get(trial, 0) + 1
    duplicated += sum(n - 1 for n in per_trial.values() if n > 1)
    return {"stored": len(rows), "lost": lost, "duplicated": duplicated}


def report(title, summary, check):
    lat = summary["latency_ms"]
    print(f"\n== {title}")
    print(f"participants completed   {summary['completed']}/{summary['participants']}")
    print(f"answers acknowledged     {summary['answers_acknowledged']}")
    print(f"answers per second       {summary['answers_per_s']:.0f}")
    print(f"answer latency p50/p99   {lat['p50']:.1f} ms / {lat['p99']:.1f} ms (max {lat['max']:.0f} ms)")
    print(f"client retries           {summary['retries']} (acknowledged as duplicates: {summary['duplicates']})")
    print(f"errors                   {len(summary['errors'])} {summary['errors'][:3]}")
    print(f"lost / duplicated        {check['lost']} / {check['duplicated']}  (stored rows {check['stored']})")


def bare_load(url, requests_total, concurrency):
    """The simulator's HTTP client posting answer-sized bodies to the bare endpoint."""
    import asyncio
    import uuid

    import numpy as np

    from caristudy.simulator import Client

    host, port = url.split("//")[1].split(":")
    latencies = []
    per = [requests_total // concurrency + (1 if i < requests_total % concurrency else 0)
           for i in range(concurrency)]

    async def worker(n):
        c = Client(host, int(port), 30, latencies)
        for _ in range(n):
            status, _ = await c.request("POST", "/answer", {
                "trial_id": 1, "submission_id": uuid.uuid4().hex, "rt_ms": 1234,
                "ranks": [3, 1, 2, 5, 4]}, timed=True)
            if status != 201:
                raise SystemExit(f"bare endpoint answered {status}")
        c.close()

    async def all_workers():
        await asyncio.gather(*(worker(n) for n in per))

    t0 = time.perf_counter()
    asyncio.run(all_workers())
    wall = time.perf_counter() - t0
    lat = np.array(latencies) * 1000
    return {"rps": requests_total / wall, "p50": float(np.percentile(lat, 50)),
            "p99": float(np.percentile(lat, 99))}


def start_bare(tmp, workers, threads):
    bare_db = tmp / "bare.db"
    con = sqlite3.connect(bare_db)
    con.execute("pragma journal_mode=wal")
    con.execute("create table answers (id integer primary key, submission_id text unique, "
                "payload text)")
    con.close()
    url = f"http://127.0.0.1:{free_port()}"
    proc = start([sys.executable, "-m", "granian", "--interface", "wsgi", "--factory",
                  "--working-dir", str(ROOT / "benchmarks"), "--workers", str(workers),
                  "--blocking-threads", str(threads), "--runtime-mode", "st",
                  "--host", "127.0.0.1", "--port", url.rsplit(":", 1)[1], "server:bare_app"],
                 url, env={"BENCH_BARE_DB": str(bare_db)})
    return proc, url


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--participants", type=int, default=200)
    ap.add_argument("--concurrency", type=int, default=50)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=3,
                    help="steady-load rounds, each followed at once by the bare endpoint's")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--browsers", type=int, default=0,
                    help="participants of the browser-shaped open-loop load (0: none)")
    ap.add_argument("--arrival-rate", type=float, default=40.0, help="arrivals per second")
    ap.add_argument("--think", default="5-15", help="seconds of thinking per page, MIN-MAX")
    ap.add_argument("--only-browsers", action="store_true",
                    help="only the browser-shaped load, not the saturation rounds")
    ap.add_argument("--serve-args", default="", help="more options of caristudy serve")
    args = ap.parse_args()
    import shlex

    import numpy as np

    from caristudy.simulator import parse_think, run

    SERVE_ARGS.extend(shlex.split(args.serve_args))

    tmp = Path(tempfile.mkdtemp(prefix="caristudy-bench-"))
    make_stimuli(tmp / "stimuli")
    study = tmp / "study.toml"
    study.write_text('slug = "bench"\ntitle = "Benchmark"\nstimuli = "stimuli"\n'
                     '[attention]\ninstructed_item = true\nrepeat_trial = true\n')
    db = tmp / "bench.db"
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    print(f"server: Granian, {args.workers} worker(s) x {args.threads} thread(s), SQLite WAL "
          f"({db}); {os.cpu_count()} CPU cores; {args.concurrency} concurrent participants; "
          f"serve options: {' '.join(SERVE_ARGS) or '(defaults)'}")
    if args.only_browsers:
        if args.browsers < 1:
            raise SystemExit("--only-browsers needs --browsers N")
        return browsers(args, study, db, port, url, parse_think(args.think), run)

    # 1. steady load, each round followed at once by the bare endpoint under the
    # same client and load: the machine's speed drifts, so the ratio's two halves
    # are measured seconds apart
    proc = start(serve_cmd(study, db, port, args.workers, args.threads), url)
    bproc, burl = start_bare(tmp, args.workers, args.threads)
    rounds = []
    try:
        for r in range(args.rounds):
            s = run(url + "/s/bench/", participants=args.participants,
                    concurrency=args.concurrency, seed=args.seed + r, progress=False)
            bare = bare_load(burl, s["answers_acknowledged"], args.concurrency)
            rounds.append((s, bare))
    finally:
        stop(proc)
        stop(bproc)
    acknowledged = [a for s, _ in rounds for a in s["acknowledged"]]
    c1 = check_db(db, acknowledged)
    print(f"\n== steady load, {args.rounds} round(s) of {args.participants} participants, "
          "each followed by the bare Flask endpoint (one SQLite insert per request, "
          "same stack, same client, same number of requests)")
    print("round   answers/s  p50 / p99 ms      bare req/s  p50 / p99 ms     ratio")
    for r, (s, bare) in enumerate(rounds, start=1):
        lat = s["latency_ms"]
        print(f"{r:5d}   {s['answers_per_s']:9.0f}  {lat['p50']:5.1f} / {lat['p99']:5.1f}    "
              f"{bare['rps']:10.0f}  {bare['p50']:5.1f} / {bare['p99']:5.1f}    "
              f"{s['answers_per_s'] / bare['rps']:.2f}x")
    med = lambda xs: float(np.median(xs))  # noqa: E731
    print(f"median  {med([s['answers_per_s'] for s, _ in rounds]):9.0f}  "
          f"{med([s['latency_ms']['p50'] for s, _ in rounds]):5.1f} / "
          f"{med([s['latency_ms']['p99'] for s, _ in rounds]):5.1f}    "
          f"{med([b['rps'] for _, b in rounds]):10.0f}  {med([b['p50'] for _, b in rounds]):5.1f}"
          f" / {med([b['p99'] for _, b in rounds]):5.1f}    "
          f"{med([s['answers_per_s'] / b['rps'] for s, b in rounds]):.2f}x")
    errors = [e for s, _ in rounds for e in s["errors"]]
    print(f"errors {len(errors)} {errors[:3]}; client retries "
          f"{sum(s['retries'] for s, _ in rounds)}")
    print(f"lost / duplicated        {c1['lost']} / {c1['duplicated']}  (stored rows {c1['stored']})")

    # 2. SIGKILL mid-run, restart, resume
    result = {}
    proc = start(serve_cmd(study, db, port, args.workers, args.threads), url)
    sim = threading.Thread(target=lambda: result.update(run(
        url + "/s/bench/", participants=args.participants, concurrency=args.concurrency,
        seed=args.seed + 1000, retry_for=60)))
    sim.start()
    time.sleep(max(0.5, rounds[0][0]["wall_s"] / 3))
    stop(proc, signal.SIGKILL)
    killed_at = time.perf_counter()
    time.sleep(1.0)
    proc = start(serve_cmd(study, db, port, args.workers, args.threads), url)
    print(f"\nserver SIGKILLed and restarted ({time.perf_counter() - killed_at:.1f} s down)")
    sim.join()
    stop(proc)
    c2 = check_db(db, acknowledged + result["acknowledged"])
    report("SIGKILL mid-run + restart (all runs checked)", result, c2)

    ok = (c1["lost"] == c1["duplicated"] == 0 and c2["lost"] == c2["duplicated"] == 0
          and not errors and not result["errors"])
    print("\nintegrity                " + ("OK: every acknowledged answer stored exactly once"
                                           if ok else "FAILED"))
    if args.browsers > 0:
        ok = browsers(args, study, tmp / "browsers.db", free_port(), None,
                      parse_think(args.think), run) == 0 and ok
    return 0 if ok else 1


def browsers(args, study, db, port, url, think, run):
    """The open-loop, browser-shaped load on a fresh server and database."""
    url = f"http://127.0.0.1:{port}"
    n, rate = args.browsers, args.arrival_rate
    print(f"\n== {n} participants like people in browsers: open loop, {rate:g} arrivals/s "
          f"(Poisson), one keep-alive connection each, {think[0]:g}-{think[1]:g} s of "
          f"thinking per page")
    proc = start(serve_cmd(study, db, port, args.workers, args.threads), url)
    try:
        s = run(url + "/s/bench/", participants=n, arrival_rate=rate, think=think,
                seed=args.seed + 2000, retry_for=600)
    finally:
        stop(proc)
    check = check_db(db, s["acknowledged"])
    lat, ans = s["request_latency_ms"], s["latency_ms"]
    print(f"participants completed   {s['completed']}/{n} in {s['wall_s']:.0f} s")
    print(f"connections at once      {s['connections_max']} (most open at one time)")
    print(f"requests                 {s['requests']} ({s['requests'] / s['wall_s']:.0f}/s), "
          f"answers {s['answers_acknowledged']} ({s['answers_per_s']:.0f}/s)")
    print(f"request latency p50/p99  {lat['p50']:.1f} ms / {lat['p99']:.1f} ms "
          f"(max {lat['max']:.0f} ms)")
    print(f"answer latency p50/p99   {ans['p50']:.1f} ms / {ans['p99']:.1f} ms "
          f"(max {ans['max']:.0f} ms)")
    lag = s["client_lag_ms"]
    print(f"client loop lag p99/max  {lag['p99']:.1f} ms / {lag['max']:.0f} ms (the client's own "
          f"delay, inside the latencies above; longest GC pause by generation {s['client_gc_max_ms']} ms)")
    print(f"client retries           {s['retries']}")
    print(f"errors                   {len(s['errors'])} {s['errors'][:3]}")
    print(f"lost / duplicated        {check['lost']} / {check['duplicated']}  "
          f"(stored rows {check['stored']})")
    ok = not s["errors"] and check["lost"] == check["duplicated"] == 0 and s["completed"] == n
    print("browsers                 " + ("OK" if ok else "FAILED"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
