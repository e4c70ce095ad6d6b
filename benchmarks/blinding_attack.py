"""The participant who reads the API and tries to learn which method made each image
(issue #30, the medium blinding finding), played against a live server.

Starts ``caristudy serve`` (Granian, SQLite) on loopback with a study file
like examples/study.toml (its seed published, as there) and a stimulus set
of cartoon faces (tests/study_app/stimuli_factory.py), then:

1. a throw-away participant goes through the whole study; the attacker
   computes its plan from the study file and the source code
   (``plan_participant(study, seq)``, ``seq`` read from the public id, or
   estimated from the trial ids, which are consecutive) and labels every
   image URL it was shown with a method;
2. ``--participants`` fresh participants (30 by default) enrol one after the
   other; for each, the attacker predicts the method at every position of
   Part 1 trial 1 and the Part 2 method order: from the labelled URLs
   where the participant's URLs are among them (pooling), else from the
   participant's own plan as computed above;
3. the truth is read from the database (as the experimenter) and the hit
   rates are printed with their chance level (1 in the number of methods),
   a 95% interval and a binomial p-value against chance.

It also measures what the bytes say, on three participants' pages: the
size and ETag of every image as served, a leave-one-identity-out
nearest-centroid classifier of the method from the size (what someone with
labelled images from elsewhere could do; of the files, and of the bytes as
served), and the median response time per method.

Usage: python benchmarks/blinding_attack.py [--participants 30] [--server-root DIR]

``--server-root`` runs the server of another checkout (e.g. a worktree of
the code before #30) with this attacker, for comparison.
"""
from __future__ import annotations

import argparse
import http.client
import json
import os
import re
import signal
import socket
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
import uuid
from math import comb
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

STUDY = """
slug = "caricatures"
title = "Which 3D caricature works best?"
description = "Rank and rate caricatures."
stimuli = "{stimuli}"
methods = ["edfm", "sela", "geo1", "geo2", "deep"]
trials = 12
seed = 2021
practice = true

[consent]
text = "Do you agree?"

[attention]
instructed_item = true
instructed_answer = 2
repeat_trial = true
"""


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Http:
    """One keep-alive connection speaking JSON, with a participant token."""

    def __init__(self, port):
        self.conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        self.token = None

    def request(self, method, path, body=None, raw=False):
        headers = {"Content-Type": "application/json"} if body is not None else {}
        if self.token:
            headers["X-Participant-Token"] = self.token
        t0 = time.perf_counter()
        self.conn.request(method, path, json.dumps(body) if body is not None else None, headers)
        r = self.conn.getresponse()
        data = r.read()
        elapsed = time.perf_counter() - t0
        if raw:
            return r.status, {k.lower(): v for k, v in r.getheaders()}, data, elapsed
        return r.status, (json.loads(data) if data else None)

    def close(self):
        self.conn.close()


def walk(client, base, st, on_trial=None):
    """Answer every page (demographics skipped) until done; ``on_trial(st)`` first."""
    while True:
        if st["phase"] == "demographics":
            status, st = client.request("POST", f"{base}/api/demographics",
                                        {"age": None, "gender": None})
            st = st["next"]
            continue
        if st["phase"] not in ("practice", "ranking", "likert"):
            return
        if on_trial is not None and on_trial(st) is False:
            return
        t = st["trial"]
        body = {"trial_id": t["id"], "submission_id": uuid.uuid4().hex, "rt_ms": 2000}
        if t["kind"] == "likert":
            body["scores"] = {s["id"]: 2 if s["id"] == "attention" else 3 for s in t["statements"]}
        else:
            body["ranks"] = list(range(1, len(t["items"]) + 1))
        status, reply = client.request("POST", f"{base}/api/answers", body)
        if status not in (200, 201):
            raise RuntimeError(f"answer refused ({status}): {reply}")
        st = reply["next"]


def enrol(client, base, i):
    status, body = client.request("POST", f"{base}/api/participants", {
        "consent": True, "params": {"PROLIFIC_PID": f"att{i:04d}{uuid.uuid4().hex[:8]}",
                                    "SESSION_ID": uuid.uuid4().hex}})
    if status != 201:
        raise RuntimeError(f"enrolment refused ({status}): {body}")
    client.token = body["token"]
    return body


def last(url):
    return url.rsplit("/", 1)[1]


class Attacker:
    """Knows the study file and the code, reads the API; holds no key."""

    def __init__(self, study):
        from study_app.design import plan_participant

        self.study = study
        self.plan_of = plan_participant
        self.labels = {}  # image URL name -> method (pooled across participants)
        self.trials_per_participant = None

    def seq_of(self, public_id, first_trial_id):
        m = re.fullmatch(re.escape(self.study.slug) + r"-(\d{4})", public_id)
        if m:  # the public id said it (before #30)
            return int(m.group(1)) - 1
        # trial ids are consecutive row ids: the first one says how many came before
        return (first_trial_id - 1) // self.trials_per_participant

    def plan(self, public_id, first_trial_id):
        return self.plan_of(self.study, max(0, self.seq_of(public_id, first_trial_id)))

    def learn(self, public_id, pages):
        """Label the URLs a throw-away participant was shown, from its computed plan."""
        self.trials_per_participant = len(pages)
        plan = self.plan(public_id, pages[0]["id"])
        for page, planned in zip(pages, plan.trials):
            for item, (_, img) in zip(page["items"], planned.items[1:] if planned.kind != "likert"
                                      else planned.items):
                self.labels[last(item["url"])] = img.method

    def predict(self, public_id, first_trial_id, trial1, likert_pages):
        plan = self.plan(public_id, first_trial_id)
        planned = [t for t in plan.trials if t.kind == "ranking" and t.number == 1][0]
        by_plan = [img.method for _, img in planned.items[1:]]
        pooled = [self.labels.get(last(it["url"])) for it in trial1["items"]]
        positions = [p or q for p, q in zip(pooled, by_plan)]
        order_by_plan = [t.method for t in plan.trials if t.kind == "likert"]
        order = []
        for k, page in enumerate(likert_pages):
            votes = [self.labels.get(last(it["url"])) for it in page["items"]]
            votes = [v for v in votes if v]
            order.append(max(set(votes), key=votes.count) if votes else
                         (order_by_plan[k] if k < len(order_by_plan) else None))
        return positions, order, any(pooled)


def truth(db, public_id):
    con = sqlite3.connect(db)
    try:
        trial1 = [m for (m,) in con.execute(
            "select i.method from trial_items i join trials t on t.id = i.trial_id "
            "join participants p on p.id = t.participant_id where p.public_id = ? and "
            "t.kind = 'ranking' and t.number = 1 and i.position > 0 order by i.position",
            (public_id,))]
        order = [m for (m,) in con.execute(
            "select t.method from trials t join participants p on p.id = t.participant_id "
            "where p.public_id = ? and t.kind = 'likert' order by t.idx", (public_id,))]
    finally:
        con.close()
    return trial1, order


def binomial_p(hits, n, p):
    """One-sided P(X >= hits) for X ~ Binomial(n, p)."""
    return sum(comb(n, k) * p ** k * (1 - p) ** (n - k) for k in range(hits, n + 1))


def wilson(hits, n, z=1.96):
    if n == 0:
        return (0.0, 1.0)
    phat = hits / n
    centre = (phat + z * z / (2 * n)) / (1 + z * z / n)
    half = z * ((phat * (1 - phat) / n + z * z / (4 * n * n)) ** 0.5) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def size_classifier(sizes):
    """Leave-one-identity-out nearest-centroid accuracy of method from file size.
    ``sizes``: [(identity, method, bytes)] of the caricatures."""
    hits = n = 0
    idents = sorted({i for i, _, _ in sizes})
    for held in idents:
        train = [(m, s) for i, m, s in sizes if i != held]
        centroids = {m: statistics.mean(s for mm, s in train if mm == m) for m, _ in train}
        for i, m, s in sizes:
            if i == held:
                guess = min(centroids, key=lambda c: abs(centroids[c] - s))
                hits += guess == m
                n += 1
    return hits, n


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--participants", type=int, default=30)
    ap.add_argument("--server-root", type=Path, default=ROOT,
                    help="checkout whose server to run (default: this one)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args()

    from study_app.study import load_study
    from study_app.stimulus_set import load_stimulus_set
    from tests.study_app.stimuli_factory import build_set

    tmp = Path(tempfile.mkdtemp(prefix="blinding-attack-"))
    stimuli = build_set(tmp / "stimuli", n_identities=13)
    study_file = tmp / "study.toml"
    study_file.write_text(textwrap.dedent(STUDY.format(stimuli=stimuli)))
    study = load_study(study_file)
    images = load_stimulus_set(stimuli).images
    db = tmp / "study.db"
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(args.server_root),
               CARISTUDY_INSTANCE=str(tmp / "instance"))
    server = subprocess.Popen(
        [sys.executable, "-m", "caristudy.cli", "serve", "--study", str(study_file), "--db",
         str(db), "--port", str(port), "--workers", "2", "--insecure-cookies",
         "--enrol-limit", "0"], cwd=args.server_root, env=env, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, start_new_session=True)
    base = "/s/caricatures"
    try:
        deadline = time.monotonic() + 60
        while True:
            if server.poll() is not None:
                raise SystemExit(f"server exited:\n{server.stdout.read().decode()}")
            try:
                probe = Http(port)
                if probe.request("GET", "/api/studies")[0] == 200:
                    probe.close()
                    break
            except OSError:
                if time.monotonic() > deadline:
                    raise SystemExit("server did not start")
                time.sleep(0.2)

        attacker = Attacker(study)
        # 1. the throw-away participant labels what it is shown
        scout = Http(port)
        body = enrol(scout, base, 0)
        pages = []
        walk(scout, base, body["next"], lambda st: pages.append(st["trial"]))
        attacker.learn(body["participant"], pages)
        scout.close()

        # 2. fresh participants, one after the other
        pos_hits = pos_n = ord_hits = ord_n = pooled_used = 0
        per_participant = []
        served = []  # (url, identity, method) as the experimenter knows them, for the bytes
        for i in range(1, args.participants + 1):
            c = Http(port)
            body = enrol(c, base, i)
            pid = body["participant"]
            seen = []
            walk(c, base, body["next"], lambda st: seen.append(st["trial"]))
            c.close()
            trial1 = [t for t in seen if t["kind"] == "ranking" and t["part"] == 1][0]
            likert = [t for t in seen if t["kind"] == "likert"]
            positions, order, pooled = attacker.predict(pid, seen[0]["id"], trial1, likert)
            true_positions, true_order = truth(db, pid)
            h = sum(a == b for a, b in zip(positions, true_positions))
            o = sum(a == b for a, b in zip(order, true_order))
            pos_hits, pos_n = pos_hits + h, pos_n + len(true_positions)
            ord_hits, ord_n = ord_hits + o, ord_n + len(true_order)
            pooled_used += pooled
            per_participant.append({"participant": pid, "trial1_hits": h, "order_hits": o})
            if i <= 3:  # the bytes of three participants' pages
                served += [(t["id"], it["position"], it["url"]) for t in seen for it in t["items"]]
        k = len(study.methods)

        # 3. the bytes: sizes, ETags, timings of what was served
        con = sqlite3.connect(db)
        cell = {(t, p): (ident, m) for t, p, ident, m in con.execute(
            "select trial_id, position, identity, method from trial_items")}
        con.close()
        c = Http(port)
        by_method, etags, served_sizes = {}, {}, []
        for trial_id, position, url in served:
            ident, method = cell[(trial_id, position)]
            status, headers, data, elapsed = c.request("GET", url, raw=True)
            by_method.setdefault(method, []).append((len(data), elapsed))
            etags.setdefault(method, set()).add(headers.get("etag"))
            served_sizes.append((ident, method, len(data)))
        timings = {m: [] for m in by_method}
        for _ in range(5):  # repeat the timing to get a median per method
            for trial_id, position, url in served:
                timings[cell[(trial_id, position)][1]].append(c.request("GET", url, raw=True)[3])
        c.close()
        sizes = [(img.identity, img.method, Path(img.path).stat().st_size)
                 for img in images.values() if img.method != "original"]
        size_hits, size_n = size_classifier(sizes)
        served_hits, served_n = size_classifier(served_sizes)
        out = {
            "server": str(args.server_root), "participants": args.participants,
            "methods": k, "chance": 1 / k,
            "trial1_positions": {"hits": pos_hits, "n": pos_n, "rate": pos_hits / pos_n,
                                 "ci95": wilson(pos_hits, pos_n),
                                 "p_vs_chance": binomial_p(pos_hits, pos_n, 1 / k)},
            "part2_order": {"hits": ord_hits, "n": ord_n, "rate": ord_hits / ord_n,
                            "ci95": wilson(ord_hits, ord_n),
                            "p_vs_chance": binomial_p(ord_hits, ord_n, 1 / k)},
            "participants_with_pooled_urls": pooled_used,
            "file_size_bytes_by_method": {m: [min(s for _, mm, s in sizes if mm == m),
                                              max(s for _, mm, s in sizes if mm == m)]
                                          for m in study.methods},
            "file_size_classifier": {"hits": size_hits, "n": size_n,
                                     "rate": size_hits / size_n},
            "served_size_classifier": {"hits": served_hits, "n": served_n,
                                       "rate": served_hits / served_n},
            "served_size_by_method": {m: [min(s for s, _ in v), max(s for s, _ in v)]
                                      for m, v in by_method.items()},
            "etags_distinct_per_method": {m: len(v) for m, v in etags.items()},
            "median_response_ms_by_method": {m: 1000 * statistics.median(v)
                                             for m, v in timings.items()},
        }
        print(json.dumps(out, indent=1))
        if args.json:
            args.json.write_text(json.dumps(out, indent=1))
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()


if __name__ == "__main__":
    main()
