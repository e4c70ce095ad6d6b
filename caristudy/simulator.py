"""Simulated participants driving a running study server over HTTP.

Each simulated participant consents (with a recruiter id, so that a retried
enrolment resumes instead of creating a second person), answers the optional
demographics and every page exactly as the browser client does, with answers
drawn from :class:`analysis.preference.PreferenceModel`.  Every answer keeps
its client submission id across retries; network errors, 5xx and 429 are
retried with back-off for up to ``retry_for`` seconds (long enough to ride
out a server restart), a 409 makes the participant re-read its state.

Two load shapes: closed loop (``concurrency`` participants at a time, each
starting when another ends, no pause between pages: the saturation
throughput) and open loop (``arrival_rate``: people arrive at random, Poisson,
whether or not the server keeps up, and ``think`` seconds pass before each
page is answered, as with people in browsers: thousands of mostly idle
keep-alive connections at once).

The server never says which method an image shows; to apply a non-uniform
preference model pass ``stimuli`` (the folder whose manifest.csv maps image
ids to methods) and, as image URLs are names per participant made with the
server's blinding key, ``instance`` (the server's instance folder, where the
key is; default: the one a server started from this installation uses).
"""
from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import json
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from urllib.parse import urlsplit

import httptools
import numpy as np

from caristudy_common.errors import BadInput

from study_app.constants import (ATTENTION_STATEMENT, GENDERS, LIKERT_MAX, LIKERT_MIN, METHODS,
                                 REFERENCE)

RETRY_STATUSES = (429, 500, 502, 503, 504)
READ_LIMIT = 2 ** 16  # bytes read from the socket at a time
REQUEST_TIMEOUT_S = 30.0


class _Gone(Exception):
    """The server stayed unreachable for longer than ``retry_for``."""


class _Refused(Exception):
    """The server answered, but not with what a participant can go on with: a
    refusal (an unexpected status) or a body that is not JSON.  Anything else a
    participant raises is a bug (the simulator's or the server's) and fails the run."""


class _Full(Exception):
    """The study's "this study is full" reply to an enrolment."""


class _Response:
    """One HTTP response, filled in by httptools' parser callbacks."""

    def __init__(self):
        self.parser = httptools.HttpResponseParser(self)
        self.body = []
        self.keep_alive = True
        self.complete = False

    def on_headers_complete(self):
        # llhttp answers this only while the message is being parsed
        self.keep_alive = self.parser.should_keep_alive()

    def on_body(self, chunk):
        self.body.append(chunk)

    def on_message_complete(self):
        self.complete = True


if hasattr(asyncio, "timeout"):  # Python 3.11: no task per request, unlike wait_for
    async def _with_timeout(coro, seconds):
        async with asyncio.timeout(seconds):
            return await coro
else:
    _with_timeout = asyncio.wait_for


class Client:
    """A keep-alive HTTP/1.1 connection of one simulated participant.

    All participants share one asyncio event loop: a thread per participant
    cost the client three times the CPU per request (GIL hand-offs and
    http.client's header parsing), CPU the server it measures then lacked.
    """

    def __init__(self, host, port, retry_for, latencies, all_latencies=None, connections=None):
        self.host, self.port, self.retry_for = host, port, retry_for
        self.reader = self.writer = None
        self.token = None
        self.latencies = latencies
        self.all_latencies = all_latencies
        self.connections = connections  # shared {"open": n, "max": n}, or None
        self.retries = 0
        self._host_header = f"Host: {host}:{port}\r\n".encode()

    def _encode(self, method, path, data):
        head = [f"{method} {path} HTTP/1.1\r\n".encode(), self._host_header]
        if self.token:
            head.append(f"X-Participant-Token: {self.token}\r\n".encode())
        if data is not None:
            head.append(b"Content-Type: application/json\r\nContent-Length: %d\r\n" % len(data))
        head.append(b"\r\n")
        if data is not None:
            head.append(data)
        return b"".join(head)

    async def _exchange(self, raw):
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
            if self.connections is not None:
                c = self.connections
                c["open"] += 1
                c["max"] = max(c["max"], c["open"])
        self.writer.write(raw)
        res = _Response()
        while not res.complete:
            chunk = await self.reader.read(READ_LIMIT)
            if not chunk:
                raise ConnectionResetError("the server closed the connection")
            res.parser.feed_data(chunk)
        if not res.keep_alive:
            self._drop()
        return res.parser.get_status_code(), b"".join(res.body)

    def _drop(self):
        if self.writer is not None:
            self.writer.close()
            if self.connections is not None:
                self.connections["open"] -= 1
        self.reader = self.writer = None

    async def request(self, method, path, body=None, timed=False):
        """(status, json) of one request, retried while the server is unreachable."""
        deadline = time.monotonic() + self.retry_for
        delay = 0.05
        data = None if body is None else json.dumps(body).encode()
        raw = self._encode(method, path, data)
        # the latency a person sees: from the first try to the answer, retries included
        t0 = time.perf_counter()
        while True:
            try:
                status, payload = await _with_timeout(self._exchange(raw), REQUEST_TIMEOUT_S)
                elapsed = time.perf_counter() - t0
                if status not in RETRY_STATUSES:
                    if timed:
                        self.latencies.append(elapsed)
                    if self.all_latencies is not None:
                        self.all_latencies.append(elapsed)
                    return status, _json(method, path, status, payload)
            except (OSError, asyncio.TimeoutError, httptools.HttpParserError):
                self._drop()
            if time.monotonic() > deadline:
                raise _Gone(f"{method} {path}: no answer for {self.retry_for:.0f} s")
            self.retries += 1
            await asyncio.sleep(delay)
            delay = min(1.0, delay * 2)

    def close(self):
        self._drop()


def _json(method, path, status, payload: bytes):
    """A reply's JSON body (None when empty); :class:`_Refused` when it is not JSON."""
    if not payload:
        return None
    try:
        return json.loads(payload)
    except ValueError:  # json.JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise _Refused(f"{method} {path}: reply {status} is not JSON: {payload[:80]!r}") from None


#: the paper's scale, on which the preference model draws its scores
LIKERT_POINTS = LIKERT_MAX - LIKERT_MIN + 1


def _likert(model, method: str, statement: str, points: int, rng) -> int:
    """A score in 1..points: the model's own when the study's scale is the model's
    (``model.points``, 5 unless its file says otherwise); on another scale its mean
    and spread mapped linearly from 1..model.points onto 1..points."""
    if points == model.points:
        return model.likert(method, statement, rng)
    stretch = (points - 1) / (model.points - 1)
    mu = 1 + (model.likert_mean.get(statement, {}).get(method, model.midpoint)
              - LIKERT_MIN) * stretch
    score = round(float(rng.normal(mu, model.likert_sd * stretch)))
    return min(max(score, 1), points)


def _manifest_methods(stimuli) -> dict:
    from study_app.stimulus_set import load_stimulus_set

    return {i: img.method for i, img in load_stimulus_set(stimuli).images.items()}


def _resolve(url: str):
    parts = urlsplit(url)
    if parts.scheme != "http" or not parts.hostname:
        raise BadInput(f"simulator URL {url!r} must be http://host:port[/s/<slug>/]")
    return parts


#: the phases whose page is a trial to answer (any other but demographics ends the walk)
TRIAL_PHASES = ("practice", "ranking", "likert", "pairwise")


@dataclasses.dataclass
class _Context:
    """What every participant of one run shares: where the study is, how to
    answer, and the tallies the run reports (filled in as participants go)."""

    host: str
    port: int
    base: str  # the study's path on the server, /s/<slug>
    seed: int
    methods: list  # each participant draws a worth for each
    model: object  # analysis.preference.PreferenceModel
    methods_of: dict | None  # image id -> method, from the stimulus set's manifest
    key: bytes | None  # the server's blinding key (with methods_of)
    retry_for: float
    instructed: int  # the answer to the instructed item
    think: tuple | None
    latencies: list = dataclasses.field(default_factory=list)  # of the answer endpoint
    all_latencies: list = dataclasses.field(default_factory=list)
    connections: dict = dataclasses.field(default_factory=lambda: {"open": 0, "max": 0})
    client_lags: list = dataclasses.field(default_factory=list)
    gc_pauses: list = dataclasses.field(default_factory=list)


def _image_names(ctx: _Context, public_id: str) -> dict:
    """URL name -> image id of one participant's images (the server names
    them per participant with its blinding key)."""
    from study_app.blinding import image_tag

    slug = ctx.base.rstrip("/").rsplit("/", 1)[1]
    return {image_tag(ctx.key, slug, public_id, image_id): image_id
            for image_id in ctx.methods_of}


class _Person:
    """One simulated participant: its random streams, its connection, and
    what it has been told and answered so far."""

    def __init__(self, i: int, ctx: _Context):
        self.i, self.ctx = i, ctx
        self.rng = np.random.default_rng([ctx.seed, i])
        # its own stream: the answers do not depend on whether people think
        self.think_rng = np.random.default_rng([ctx.seed, i, 1])
        self.name_of = {}  # URL name -> image id (this participant's)
        self.client = Client(ctx.host, ctx.port, ctx.retry_for, ctx.latencies,
                             ctx.all_latencies, ctx.connections)
        self.public_id = self.worths = None
        self.remembered = {}  # image url -> the rank this participant gave it
        self.acked = []  # (participant, trial_id, submission_id) of each acknowledged answer
        self.stats = {"duplicates": 0, "conflicts": 0, "completed": False, "code": None,
                      "full": False}

    async def pause(self):
        if self.ctx.think is not None:
            await asyncio.sleep(float(self.think_rng.uniform(*self.ctx.think)))

    async def enrol(self) -> dict:
        """Consent (after reading the page); the study's first page.  :class:`_Full`
        when the study is full, :class:`_Refused` for any other refusal."""
        ctx = self.ctx
        await self.pause()  # reading the consent page
        status, body = await self.client.request("POST", f"{ctx.base}/api/participants", {
            "consent": True, "params": {"PROLIFIC_PID": f"sim-{ctx.seed}-{self.i}",
                                        "SESSION_ID": uuid.uuid4().hex[:12]}})
        if status == 409 and isinstance(body, dict) and body.get("full"):
            raise _Full()
        if status != 201:
            raise _Refused(f"enrolment refused ({status}): {body}")
        self.client.token = body["token"]
        self.public_id = body["participant"]
        if ctx.methods_of:
            self.name_of = _image_names(ctx, self.public_id)
        self.worths = ctx.model.participant_worths(ctx.methods, self.rng)
        return body["next"]  # enrolment answers with the first page

    async def answer_pages(self, st: dict) -> None:
        """Answer page after page, from ``st`` on, until a page with nothing to answer."""
        status = 200
        while True:
            if status != 200 and status != 201:
                raise _Refused(f"unexpected reply {status}: {st}")
            if "next" in st:
                st = st["next"]
            phase = st["phase"]
            if phase == "demographics":
                status, st = await self._demographics()
            elif phase in TRIAL_PHASES:
                status, st = await self._answer(st["trial"])
            else:
                return

    async def _demographics(self):
        base = self.ctx.base
        answer = {"age": int(self.rng.integers(18, 64)),
                  "gender": str(GENDERS[self.rng.integers(len(GENDERS))])}
        await self.pause()
        status, st = await self.client.request("POST", f"{base}/api/demographics", answer)
        if status == 409:
            status, st = await self.client.request("GET", f"{base}/api/state")
        return status, st

    async def _answer(self, trial: dict):
        """(status, reply) of answering ``trial``; a 409 re-reads the state."""
        base = self.ctx.base
        body = self._answer_body(trial)
        await self.pause()
        status, reply = await self.client.request("POST", f"{base}/api/answers", body, timed=True)
        if status in (200, 201):
            if reply["status"] == "duplicate":
                self.stats["duplicates"] += 1
            self.acked.append((self.public_id, body["trial_id"], body["submission_id"]))
            return status, reply
        if status == 409:
            self.stats["conflicts"] += 1
            return await self.client.request("GET", f"{base}/api/state")
        raise _Refused(f"answer refused ({status}): {reply}")

    def _answer_body(self, trial: dict) -> dict:
        body = {"trial_id": trial["id"], "submission_id": uuid.uuid4().hex,
                "rt_ms": int(self.rng.integers(800, 9000))}
        if trial["kind"] == "pairwise":
            body["chosen"] = self._chosen(trial)
        elif trial["kind"] == "likert":
            body["scores"] = self._scores(trial)
        else:
            body["ranks"] = self._ranks(trial)
        return body

    def _methods(self, trial: dict) -> list:
        """The method of each of the trial's images."""
        return [self.ctx.methods_of[self.name_of[it["url"].rsplit("/", 1)[1]]]
                for it in trial["items"]]

    def _model_ranks(self, ms: list) -> dict:
        """method -> rank (1 best), drawn from the model with this participant's worths."""
        return self.ctx.model.rank(ms, self.rng, worths={m: self.worths.get(m, 1.0) for m in ms})

    def _chosen(self, trial: dict) -> int:
        """The better of two: the model's first of the two (1 or 2)."""
        if self.ctx.methods_of:
            ms = self._methods(trial)
            return 1 if self._model_ranks(ms)[ms[0]] == 1 else 2
        return int(self.rng.integers(1, 3))

    def _scores(self, trial: dict) -> dict:
        """statement id -> score of a Likert page (the instructed answer to the instructed item)."""
        ctx = self.ctx
        ids = [self.name_of.get(it["url"].rsplit("/", 1)[1]) for it in trial["items"]]
        method = ctx.methods_of.get(ids[0]) if ctx.methods_of else None
        points = (trial.get("scale") or {}).get("points", LIKERT_POINTS)
        return {s["id"]: (ctx.instructed if s["id"] == ATTENTION_STATEMENT
                          else _likert(ctx.model, method or "", s["id"], points, self.rng))
                for s in trial["statements"]}

    def _ranks(self, trial: dict) -> list:
        """The rank of each of the trial's images, remembered for a repeated trial."""
        positions = [it["position"] for it in trial["items"]]
        urls = [it["url"] for it in trial["items"]]
        if all(u in self.remembered for u in urls):
            # a repeated trial (test-retest check): a person with a stable
            # opinion ranks the same images the same way
            ranks = [self.remembered[u] for u in urls]
        elif self.ctx.methods_of:
            ms = self._methods(trial)
            rank_of = self._model_ranks(ms)
            ranks = [rank_of[m] for m in ms]
        else:
            order = self.rng.permutation(len(positions))
            ranks = [int(r) + 1 for r in order]
        self.remembered.update(zip(urls, ranks))
        return ranks

    async def complete(self) -> None:
        status, info = await self.client.request("GET", f"{self.ctx.base}/api/completion")
        if status == 200:
            self.stats["completed"] = True
            self.stats["code"] = info["code"]


async def _participant(i: int, ctx: _Context) -> dict:
    """Participant ``i`` through the study: its tallies (``completed``, ``code``,
    ``full``, ``duplicates``, ``conflicts``, ``error``, ``acked``, ``retries``).
    The failures a participant expects are recorded in ``error``; anything
    else (a bug of the simulator's or the server's) fails the run."""
    person = _Person(i, ctx)
    stats = person.stats
    try:
        await person.answer_pages(await person.enrol())
        await person.complete()
        stats["error"] = None
    except _Full:
        # turned away by the study's cap (max_participants): counted, not an error
        stats["full"], stats["error"] = True, None
    except (_Gone, _Refused) as exc:
        stats["error"] = f"participant {i}: {exc}"
    finally:
        person.client.close()
    stats["acked"] = person.acked
    stats["retries"] = person.client.retries
    return stats


def _run_async(coro):
    """Run ``coro`` to completion, also when called from inside an event loop
    (Playwright's sync API runs one): then on a thread of its own."""
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(coro)
    with ThreadPoolExecutor(max_workers=1) as pool:
        return pool.submit(asyncio.run, coro).result()


async def _probe(host, port, path, retry_for):
    client = Client(host, port, retry_for, [])
    try:
        return await client.request("GET", path)
    finally:
        client.close()


LAG_TICK_S = 0.01


async def _watch_lag(lags, stop):
    """How late the client's own event loop wakes up (GC pauses, CPU taken by
    other processes): latency the client adds to what it measures."""
    while not stop.is_set():
        t0 = time.perf_counter()
        await asyncio.sleep(LAG_TICK_S)
        lags.append(max(0.0, time.perf_counter() - t0 - LAG_TICK_S))


@contextlib.contextmanager
def _no_full_collections(pauses):
    """No automatic full (oldest-generation) garbage collection while the
    participants run; the young generations are collected as usual.

    Thousands of participants keep many objects alive (their state, every
    acknowledged answer), and a full collection walks them all: the client's
    event loop stood still for up to 1.6 s in a 3,000-participant run, a
    delay it then counted in the server's latency.  ``pauses`` gets
    ``(generation, seconds)`` of every collection that happens anyway."""
    started = []

    def timing(phase, info):
        if phase == "start":
            started.append(time.perf_counter())
        elif started:
            pauses.append((info["generation"], time.perf_counter() - started.pop()))

    old = gc.get_threshold()
    gc.callbacks.append(timing)
    gc.set_threshold(old[0], old[1], 10 ** 9)
    try:
        yield
    finally:
        gc.set_threshold(*old)
        gc.callbacks.remove(timing)


async def _with_lag_watch(coro, lags):
    stop = asyncio.Event()
    watch = asyncio.ensure_future(_watch_lag(lags, stop))
    try:
        return await coro
    finally:
        stop.set()
        await watch


async def _arrive_all(participants, rate, ctx, bar):
    """Open loop: participant ``i`` starts at its arrival time (a Poisson
    process of ``rate`` per second), however many are still in the study."""
    gaps = np.random.default_rng([ctx.seed, participants, 2]).exponential(1 / rate, participants)
    arrivals = np.cumsum(gaps) - gaps[0]
    start = time.monotonic()
    results = [None] * participants

    async def one(i):
        await asyncio.sleep(max(0.0, start + arrivals[i] - time.monotonic()))
        results[i] = await _participant(i, ctx)
        if bar:
            bar.update()

    await asyncio.gather(*(one(i) for i in range(participants)))
    return results


async def _run_all(participants, concurrency, ctx, bar):
    """Participants 0..n-1, at most ``concurrency`` at a time, results in order."""
    results = [None] * participants
    todo = iter(range(participants))

    async def worker():
        for i in todo:  # a shared iterator: each index is taken once
            results[i] = await _participant(i, ctx)
            if bar:
                bar.update()

    await asyncio.gather(*(worker() for _ in range(min(concurrency, participants))))
    return results


def _raise_fd_limit(needed: int) -> None:
    """One socket per participant: lift the soft open-file limit to the hard one."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < needed + 64:
        resource.setrlimit(resource.RLIMIT_NOFILE, (hard if hard != resource.RLIM_INFINITY
                                                    else needed + 64, hard))


def parse_think(text: str):
    """``"MIN-MAX"`` (seconds) -> ``(min, max)``; BadInput names a bad value."""
    lo, sep, hi = str(text).partition("-")
    try:
        pair = (float(lo), float(hi if sep else lo))
    except ValueError:
        raise BadInput(f"think time {text!r} must be MIN-MAX seconds, e.g. 1.5-4.5") from None
    if not (0 <= pair[0] <= pair[1] < float("inf")):
        raise BadInput(f"think time {text!r} must be 0 <= MIN <= MAX seconds")
    return pair


def run(url: str, *, participants: int, concurrency: int = 1, seed: int = 0, model=None,
        stimuli=None, instance=None, retry_for: float = 60.0, instructed_answer: int = 2,
        progress: bool = False, arrival_rate: float | None = None,
        think: tuple[float, float] | None = None) -> dict:
    """Drive ``participants`` simulated people through the study at ``url``.

    Parameters
    ----------
    url : ``http://host:port/s/<slug>/`` (or ``http://host:port`` when the
        server runs a single study).
    participants, concurrency : how many people in all, and at the same time.
    seed : seeds every participant's answers (participant ``i`` uses ``[seed, i]``).
    model : ``analysis.preference.PreferenceModel``; default uniform.
    stimuli : stimulus folder, needed for a non-uniform model (see module doc).
    instance : the server's instance folder (its blinding key), with ``stimuli``.
    retry_for : seconds a request is retried while the server is unreachable.
    instructed_answer : what the simulated people answer to the instructed item.
    arrival_rate : people arriving per second (open loop, Poisson); then
        ``concurrency`` is ignored: nobody waits for anybody.  None: closed loop.
    think : ``(min, max)`` seconds drawn uniformly before each page is
        answered (and before consenting); None: no pause.

    Returns
    -------
    dict with ``participants``, ``completed``, ``full`` (turned away by the
    study's cap: the "this study is full" reply), ``answers_acknowledged``,
    ``duplicates`` (retries acknowledged without a new row), ``conflicts``,
    ``errors`` (list of messages), ``retries``, ``wall_s``,
    ``answers_per_s``, ``latency_ms`` (p50, p90, p99, max of the answer
    endpoint; from the first try to the answer, retries included),
    ``request_latency_ms`` (the same over every request), ``client_lag_ms``
    (how late the client's event loop woke up: latency of its own in the
    figures), ``connections_max``
    (connections open at once, at most) and ``acknowledged`` (participant,
    trial_id, submission_id of every acknowledged answer).
    """
    if participants < 1 or concurrency < 1:
        raise BadInput(f"participants and concurrency must be >= 1, got {participants}, "
                       f"{concurrency}")
    if arrival_rate is not None and not 0 < arrival_rate < float("inf"):
        raise BadInput(f"arrival rate must be > 0 people per second, got {arrival_rate}")
    if think is not None:
        think = parse_think("-".join(map(str, think)))
    ctx = _context(url, seed=seed, model=model, stimuli=stimuli, instance=instance,
                   retry_for=retry_for, instructed=instructed_answer, think=think)
    results, wall = _drive(ctx, participants, concurrency, arrival_rate, progress)
    return _summary(ctx, participants, results, wall)


def _context(url: str, *, seed, model, stimuli, instance, retry_for, instructed,
             think) -> _Context:
    """The run's shared context (see :func:`run` for the arguments); BadInput
    for a URL, or a model without the stimulus set it needs."""
    from analysis.preference import PreferenceModel

    parts = _resolve(url)
    model = model or PreferenceModel.uniform()
    methods_of = _manifest_methods(stimuli) if stimuli is not None else None
    key = None
    if methods_of is not None:
        from study_app.blinding import load_key

        key = load_key(instance, create=False)
    if methods_of is None and (len(set(model.worth.values())) > 1 or model.likert_mean):
        raise BadInput("a non-uniform preference model needs stimuli=<folder with "
                       "manifest.csv>: the server never says which method an image shows")
    host, port = parts.hostname, parts.port or 80
    base = _study_path(url, host, port, parts.path.rstrip("/"), retry_for)
    # the paper's five, then any other method of the set (a study of its own):
    # each participant draws a worth for each
    extra = sorted({m for m in (methods_of or {}).values()} - set(METHODS) - {REFERENCE})
    return _Context(host=host, port=port, base=base, seed=seed, methods=list(METHODS) + extra,
                    model=model, methods_of=methods_of, key=key, retry_for=retry_for,
                    instructed=instructed, think=think)


def _study_path(url: str, host: str, port: int, path: str, retry_for: float) -> str:
    """The study's path on the server: ``path`` when it names one (``/s/<slug>``),
    else the server's only study's (BadInput when it runs several or none)."""
    if "/s/" in path + "/":
        return path
    status, body = _run_async(_probe(host, port, f"{path}/api/studies", min(retry_for, 10)))
    slugs = (body or {}).get("studies", []) if status == 200 else []
    if len(slugs) != 1:
        raise BadInput(f"{url} runs studies {slugs}: give the study URL "
                       f"http://host:port/s/<slug>/")
    return f"{path}/s/{slugs[0]}"


def _drive(ctx: _Context, participants: int, concurrency: int, arrival_rate, progress: bool):
    """(every participant's tallies in order, the wall-clock seconds they took)."""
    _raise_fd_limit(participants if arrival_rate is not None else concurrency)
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=participants, desc="participants", unit="p")
    try:
        with _no_full_collections(ctx.gc_pauses):
            results = _run_async(_with_lag_watch(
                _arrive_all(participants, arrival_rate, ctx, bar) if arrival_rate is not None
                else _run_all(participants, concurrency, ctx, bar), ctx.client_lags))
    finally:
        if bar:
            bar.close()
    return results, time.perf_counter() - t0


def _quantiles(seconds) -> dict:
    """p50, p90, p99 and max in milliseconds ({} of none)."""
    lat = np.array(seconds) * 1000
    if not lat.size:
        return {}
    return ({q: round(float(np.percentile(lat, p)), 2)
             for q, p in (("p50", 50), ("p90", 90), ("p99", 99))}
            | {"max": round(float(lat.max()), 2)})


def _summary(ctx: _Context, participants: int, results: list, wall: float) -> dict:
    """The run's result (the keys :func:`run` lists)."""
    acked = [a for r in results for a in r["acked"]]
    return {
        "participants": participants,
        "completed": sum(r["completed"] for r in results),
        "full": sum(r.get("full", False) for r in results),
        "answers_acknowledged": len(acked),
        "duplicates": sum(r["duplicates"] for r in results),
        "conflicts": sum(r["conflicts"] for r in results),
        "errors": [r["error"] for r in results if r["error"]],
        "retries": sum(r["retries"] for r in results),
        "wall_s": round(wall, 3),
        "answers_per_s": round(len(acked) / wall, 1) if wall > 0 else None,
        "latency_ms": _quantiles(ctx.latencies),
        "request_latency_ms": _quantiles(ctx.all_latencies),
        "requests": len(ctx.all_latencies),
        "connections_max": ctx.connections["max"],
        "client_lag_ms": _quantiles(ctx.client_lags),
        "client_gc_max_ms": {g: round(1000 * max((t for gen, t in ctx.gc_pauses if gen == g),
                                                 default=0.0), 2) for g in range(3)},
        "codes": [r["code"] for r in results if r["code"]],
        "acknowledged": acked,
    }
