"""Simulated participants driving a running study server over HTTP.

Each simulated participant consents (with a recruiter id, so that a retried
enrolment resumes instead of creating a second person), answers the optional
demographics and every page exactly as the browser client does, with answers
drawn from :class:`analysis.preference.PreferenceModel`.  Every answer keeps
its client submission id across retries; network errors, 5xx and 429 are
retried with back-off for up to ``retry_for`` seconds (long enough to ride
out a server restart), a 409 makes the participant re-read its state.

The server never says which method an image shows; to apply a non-uniform
preference model pass ``stimuli`` (the folder whose manifest.csv maps image
ids to methods).
"""
from __future__ import annotations

import http.client
import json
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from urllib.parse import urlsplit

import numpy as np

from caristudy.errors import BadInput

from .constants import ATTENTION_STATEMENT, GENDERS, METHODS

RETRY_STATUSES = (429, 500, 502, 503, 504)


class _Gone(Exception):
    """The server stayed unreachable for longer than ``retry_for``."""


class Client:
    """A keep-alive HTTP/1.1 client for one simulated participant."""

    def __init__(self, host, port, retry_for, latencies, lock):
        self.host, self.port, self.retry_for = host, port, retry_for
        self.conn = None
        self.token = None
        self.latencies, self.lock = latencies, lock
        self.retries = 0

    def _connect(self):
        self.conn = http.client.HTTPConnection(self.host, self.port, timeout=30)

    def request(self, method, path, body=None, timed=False):
        """(status, json) of one request, retried while the server is unreachable."""
        deadline = time.monotonic() + self.retry_for
        delay = 0.05
        data = None if body is None else json.dumps(body).encode()
        headers = {"Content-Type": "application/json"} if data is not None else {}
        if self.token:
            headers["X-Participant-Token"] = self.token
        while True:
            try:
                if self.conn is None:
                    self._connect()
                t0 = time.perf_counter()
                self.conn.request(method, path, body=data, headers=headers)
                res = self.conn.getresponse()
                payload = res.read()
                elapsed = time.perf_counter() - t0
                if res.getheader("Connection", "").lower() == "close":
                    self.conn.close()
                    self.conn = None
                if res.status not in RETRY_STATUSES:
                    if timed:
                        with self.lock:
                            self.latencies.append(elapsed)
                    return res.status, (json.loads(payload) if payload else None)
            except (OSError, http.client.HTTPException):
                if self.conn is not None:
                    self.conn.close()
                self.conn = None
            if time.monotonic() > deadline:
                raise _Gone(f"{method} {path}: no answer for {self.retry_for:.0f} s")
            self.retries += 1
            time.sleep(delay)
            delay = min(1.0, delay * 2)

    def close(self):
        if self.conn is not None:
            self.conn.close()


def _manifest_methods(stimuli) -> dict:
    from .stimulus_set import load_stimulus_set

    return {i: img.method for i, img in load_stimulus_set(stimuli).images.items()}


def _resolve(url: str):
    parts = urlsplit(url)
    if parts.scheme != "http" or not parts.hostname:
        raise BadInput(f"simulator URL {url!r} must be http://host:port[/s/<slug>/]")
    return parts


def _participant(i, ctx):
    rng = np.random.default_rng([ctx["seed"], i])
    model, methods_of = ctx["model"], ctx["methods_of"]
    client = Client(ctx["host"], ctx["port"], ctx["retry_for"], ctx["latencies"], ctx["lock"])
    base = ctx["base"]
    acked, stats = [], {"duplicates": 0, "conflicts": 0, "completed": False, "code": None}
    try:
        status, body = client.request("POST", f"{base}/api/participants", {
            "consent": True, "params": {"PROLIFIC_PID": f"sim-{ctx['seed']}-{i}",
                                        "SESSION_ID": uuid.uuid4().hex[:12]}})
        if status != 201:
            raise RuntimeError(f"enrolment refused ({status}): {body}")
        client.token = body["token"]
        public_id = body["participant"]
        worths = model.participant_worths(list(METHODS), rng)
        remembered = {}  # image url -> the rank this participant gave it
        status, st = client.request("GET", f"{base}/api/state")
        while True:
            if status != 200 and status != 201:
                raise RuntimeError(f"unexpected reply {status}: {st}")
            if "next" in st:
                st = st["next"]
            phase = st["phase"]
            if phase == "demographics":
                answer = {"age": int(rng.integers(18, 64)),
                          "gender": str(GENDERS[rng.integers(len(GENDERS))])}
                status, st = client.request("POST", f"{base}/api/demographics", answer)
                if status == 409:
                    status, st = client.request("GET", f"{base}/api/state")
                continue
            if phase not in ("practice", "ranking", "likert"):
                break
            trial = st["trial"]
            body = {"trial_id": trial["id"], "submission_id": uuid.uuid4().hex,
                    "rt_ms": int(rng.integers(800, 9000))}
            if trial["kind"] == "likert":
                ids = [it["url"].rsplit("/", 1)[1] for it in trial["items"]]
                method = methods_of.get(ids[0]) if methods_of else None
                body["scores"] = {
                    s["id"]: (ctx["instructed"] if s["id"] == ATTENTION_STATEMENT
                              else model.likert(method or "", s["id"], rng))
                    for s in trial["statements"]}
            else:
                positions = [it["position"] for it in trial["items"]]
                urls = [it["url"] for it in trial["items"]]
                if all(u in remembered for u in urls):
                    # a repeated trial (test-retest check): a person with a stable
                    # opinion ranks the same images the same way
                    body["ranks"] = [remembered[u] for u in urls]
                elif methods_of:
                    ms = [methods_of[it["url"].rsplit("/", 1)[1]] for it in trial["items"]]
                    rank_of = model.rank(ms, rng, worths={m: worths.get(m, 1.0) for m in ms})
                    body["ranks"] = [rank_of[m] for m in ms]
                else:
                    order = rng.permutation(len(positions))
                    body["ranks"] = [int(r) + 1 for r in order]
                remembered.update(zip(urls, body["ranks"]))
            status, reply = client.request("POST", f"{base}/api/answers", body, timed=True)
            if status in (200, 201):
                if reply["status"] == "duplicate":
                    stats["duplicates"] += 1
                acked.append((public_id, body["trial_id"], body["submission_id"]))
                status, st = status, reply
            elif status == 409:
                stats["conflicts"] += 1
                status, st = client.request("GET", f"{base}/api/state")
            else:
                raise RuntimeError(f"answer refused ({status}): {reply}")
        status, info = client.request("GET", f"{base}/api/completion")
        if status == 200:
            stats["completed"] = True
            stats["code"] = info["code"]
        stats["error"] = None
    except (_Gone, RuntimeError, KeyError, ValueError) as exc:
        stats["error"] = f"participant {i}: {exc}"
    finally:
        client.close()
    stats["acked"] = acked
    stats["retries"] = client.retries
    return stats


def run(url: str, *, participants: int, concurrency: int = 1, seed: int = 0, model=None,
        stimuli=None, retry_for: float = 60.0, instructed_answer: int = 2,
        progress: bool = False) -> dict:
    """Drive ``participants`` simulated people through the study at ``url``.

    Parameters
    ----------
    url : ``http://host:port/s/<slug>/`` (or ``http://host:port`` when the
        server runs a single study).
    participants, concurrency : how many people in all, and at the same time.
    seed : seeds every participant's answers (participant ``i`` uses ``[seed, i]``).
    model : ``analysis.preference.PreferenceModel``; default uniform.
    stimuli : stimulus folder, needed for a non-uniform model (see module doc).
    retry_for : seconds a request is retried while the server is unreachable.
    instructed_answer : what the simulated people answer to the instructed item.

    Returns
    -------
    dict with ``participants``, ``completed``, ``answers_acknowledged``,
    ``duplicates`` (retries acknowledged without a new row), ``conflicts``,
    ``errors`` (list of messages), ``retries``, ``wall_s``,
    ``answers_per_s``, ``latency_ms`` (p50, p90, p99, max of the answer
    endpoint) and ``acknowledged`` (participant, trial_id, submission_id of
    every acknowledged answer).
    """
    from analysis.preference import PreferenceModel

    if participants < 1 or concurrency < 1:
        raise BadInput(f"participants and concurrency must be >= 1, got {participants}, "
                       f"{concurrency}")
    parts = _resolve(url)
    model = model or PreferenceModel.uniform()
    methods_of = _manifest_methods(stimuli) if stimuli is not None else None
    if methods_of is None and (len(set(model.worth.values())) > 1 or model.likert_mean):
        raise BadInput("a non-uniform preference model needs stimuli=<folder with "
                       "manifest.csv>: the server never says which method an image shows")
    path = parts.path.rstrip("/")
    if "/s/" not in path + "/":
        probe = Client(parts.hostname, parts.port or 80, min(retry_for, 10), [], threading.Lock())
        status, body = probe.request("GET", f"{path}/api/studies")
        probe.close()
        slugs = (body or {}).get("studies", []) if status == 200 else []
        if len(slugs) != 1:
            raise BadInput(f"{url} runs studies {slugs}: give the study URL "
                           f"http://host:port/s/<slug>/")
        path = f"{path}/s/{slugs[0]}"
    ctx = {"host": parts.hostname, "port": parts.port or 80, "base": path, "seed": seed,
           "model": model, "methods_of": methods_of, "retry_for": retry_for,
           "latencies": [], "lock": threading.Lock(), "instructed": instructed_answer}
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=participants, desc="participants", unit="p")
    results = []
    with ThreadPoolExecutor(max_workers=concurrency) as pool:
        for res in pool.map(lambda i: _participant(i, ctx), range(participants)):
            results.append(res)
            if bar:
                bar.update()
    if bar:
        bar.close()
    wall = time.perf_counter() - t0
    lat = np.array(ctx["latencies"]) * 1000
    acked = [a for r in results for a in r["acked"]]
    return {
        "participants": participants,
        "completed": sum(r["completed"] for r in results),
        "answers_acknowledged": len(acked),
        "duplicates": sum(r["duplicates"] for r in results),
        "conflicts": sum(r["conflicts"] for r in results),
        "errors": [r["error"] for r in results if r["error"]],
        "retries": sum(r["retries"] for r in results),
        "wall_s": round(wall, 3),
        "answers_per_s": round(len(acked) / wall, 1) if wall > 0 else None,
        "latency_ms": ({q: round(float(np.percentile(lat, p)), 2)
                        for q, p in (("p50", 50), ("p90", 90), ("p99", 99))}
                       | {"max": round(float(lat.max()), 2)}) if lat.size else {},
        "codes": [r["code"] for r in results if r["code"]],
        "acknowledged": acked,
    }
