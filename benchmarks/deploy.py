"""How the deployment of docs/deployment.md scales: nginx (deploy/nginx.conf)
in front of 1..N ``caristudy serve`` processes on one PostgreSQL server.

For each number of app servers, a closed-loop load (the simulator, no think
time: saturation) runs through nginx; printed: answers per second, answers
per second per app process, and where the CPU went (app servers, PostgreSQL,
nginx, from /proc), so PostgreSQL's share per answer is known.

Usage: python benchmarks/deploy.py [--servers 1 2] [--participants 60]
       [--concurrency 24] [--workers 1]
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

PG_BIN = "/usr/lib/postgresql/15/bin"
TICK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pids) -> float:
    total = 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])  # utime + stime
        except OSError:
            pass
    return total / TICK


def tree(root_pid: int) -> list[int]:
    """``root_pid`` and its descendants."""
    children = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except OSError:
                continue
            children.setdefault(ppid, []).append(int(name))
    out, todo = [], [root_pid]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo.extend(children.get(pid, []))
    return out


def start_postgres(folder: Path):
    from server import free_port

    as_root = os.geteuid() == 0
    prefix = ["runuser", "-u", "postgres", "--"] if as_root else []
    if as_root:
        shutil.chown(folder, "postgres", "postgres")
    port = free_port()
    subprocess.run(prefix + [f"{PG_BIN}/initdb", "-D", str(folder / "db"), "-A", "trust", "-U",
                             "postgres", "-E", "UTF8", "--no-sync"], check=True,
                   capture_output=True)
    # fsync on: the durability a deployment has (the tests turn it off)
    opts = f"-c listen_addresses=127.0.0.1 -p {port} -k {folder} -c max_connections=200"
    subprocess.run(prefix + [f"{PG_BIN}/pg_ctl", "-D", str(folder / "db"), "-o", opts, "-w",
                             "-l", str(folder / "server.log"), "start"], check=True,
                   capture_output=True)
    pid = int((folder / "db" / "postmaster.pid").read_text().split()[0])
    stop = prefix + [f"{PG_BIN}/pg_ctl", "-D", str(folder / "db"), "-m", "fast", "-w", "stop"]
    return f"postgresql://postgres@127.0.0.1:{port}", pid, stop


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--servers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--participants", type=int, default=60)
    ap.add_argument("--concurrency", type=int, default=24)
    ap.add_argument("--workers", type=int, default=1, help="Granian workers per app server")
    args = ap.parse_args()
    import psycopg

    from caristudy.simulator import run
    from server import make_stimuli
    from tests.study_app.live import LiveServer
    from tests.study_app.test_deploy import Nginx

    tmp = Path(tempfile.mkdtemp(prefix="caristudy-deploy-bench-"))
    make_stimuli(tmp / "stimuli")
    study = tmp / "study.toml"
    study.write_text('slug = "bench"\ntitle = "Benchmark"\nstimuli = "stimuli"\n'
                     '[attention]\ninstructed_item = true\nrepeat_trial = true\n')
    pg_dir = Path(tempfile.mkdtemp(prefix="caristudy-deploy-pg-"))
    base_url, pg_pid, pg_stop = start_postgres(pg_dir)
    print(f"{os.cpu_count()} CPU cores; PostgreSQL 15 (fsync on); app servers of "
          f"{args.workers} worker(s) each; closed loop, {args.concurrency} participants at "
          f"a time, {args.participants} per round, through nginx")
    print("servers  answers/s  per server   p50 / p99 ms   CPU s per 1000 answers: "
          "app / PostgreSQL / nginx   PostgreSQL's share of the CPU")
    try:
        for k in args.servers:
            name = f"b{k}_{int(time.time())}"
            with psycopg.connect(f"{base_url}/postgres", autocommit=True) as conn:
                conn.execute(f'CREATE DATABASE "{name}"')
            url = f"{base_url}/{name}"
            servers = [LiveServer(study, url, workers=args.workers,
                                  args=("--trusted-proxies", "1")) for _ in range(k)]
            nginx = None
            try:
                for s in servers:
                    s.start()
                nginx = Nginx(tmp / f"nginx{k}", [s.port for s in servers]).start()
                groups = {"app": lambda: [p for s in servers for p in tree(s.proc.pid)],
                          "pg": lambda: tree(pg_pid), "nginx": lambda: tree(nginx.proc.pid)}
                before = {g: cpu_seconds(f()) for g, f in groups.items()}
                s = run(nginx.url + "/s/bench/", participants=args.participants,
                        concurrency=args.concurrency, seed=k)
                used = {g: cpu_seconds(f()) - before[g] for g, f in groups.items()}
            finally:
                if nginx:
                    nginx.stop()
                for srv in servers:
                    srv.stop()
            if s["errors"]:
                raise SystemExit(f"errors: {s['errors'][:3]}")
            n = s["answers_acknowledged"] / 1000
            total = sum(used.values())
            lat = s["latency_ms"]
            print(f"{k:7d}  {s['answers_per_s']:9.0f}  {s['answers_per_s'] / k:10.0f}  "
                  f"{lat['p50']:6.1f} / {lat['p99']:5.1f}   {used['app'] / n:27.1f} / "
                  f"{used['pg'] / n:.1f} / {used['nginx'] / n:.1f}   "
                  f"{100 * used['pg'] / total:5.0f} %")
    finally:
        subprocess.run(pg_stop, capture_output=True)
        shutil.rmtree(pg_dir, ignore_errors=True)
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
