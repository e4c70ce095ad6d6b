"""The simulator against a live Granian server: every acknowledged answer is
in the database exactly once."""
from __future__ import annotations

import asyncio
import sqlite3
import threading
import time

import pytest

from analysis.preference import PreferenceModel
from caristudy_common.errors import BadInput
from study_app import load_tables
from caristudy.simulator import run

from .live import LiveServer


@pytest.fixture
def live(study_file, db_path):
    server = LiveServer(study_file, db_path, workers=2).start()
    yield server
    server.stop()


def stored(db_path):
    con = sqlite3.connect(db_path)
    rows = con.execute("select p.public_id, a.trial_id, a.submission_id from answers a "
                       "join participants p on p.id = a.participant_id").fetchall()
    con.close()
    return rows


def test_simulated_participants_are_stored_exactly_once(live, db_path, stimulus_dir):
    model = PreferenceModel.planted("geo2", strength=4.0)
    summary = run(live.url + "/s/pilot/", participants=8, concurrency=4, seed=3, model=model,
                  stimuli=stimulus_dir)
    assert summary["errors"] == []
    assert summary["completed"] == 8 and len(summary["codes"]) == 8
    assert summary["answers_acknowledged"] == 8 * 19
    rows = stored(db_path)
    assert sorted(rows) == sorted(summary["acknowledged"])  # each exactly once, nothing else
    assert len(set(r[2] for r in rows)) == len(rows)
    tables = load_tables(str(db_path))
    ranks = tables["rankings"].groupby("method")["rank"].mean()
    assert ranks.idxmin() == "geo2"  # the planted preference comes through
    assert summary["latency_ms"]["p99"] > 0


def test_base_url_and_bad_arguments(live, db_path):
    summary = run(live.url, participants=1, seed=1)
    assert summary["completed"] == 1
    with pytest.raises(BadInput, match="needs stimuli"):
        run(live.url, participants=1, model=PreferenceModel.planted("edfm"))
    with pytest.raises(BadInput, match="must be http"):
        run("ftp://x", participants=1)


def test_participants_ride_out_a_server_crash_and_every_answer_is_stored_once(live, db_path):
    result = {}
    sim = threading.Thread(target=lambda: result.update(run(
        live.url + "/s/pilot/", participants=20, concurrency=2, seed=8, retry_for=30)))
    sim.start()
    deadline = time.monotonic() + 30
    while len(stored(db_path)) < 20 and time.monotonic() < deadline:
        time.sleep(0.01)
    live.kill()  # SIGKILL mid-run: replies in flight are lost
    time.sleep(0.5)
    live.start()
    sim.join(90)
    assert result["errors"] == [] and result["completed"] == 20
    assert result["retries"] > 0  # the crash did hit the participants
    rows = stored(db_path)
    assert len(rows) == 20 * 19
    assert sorted(rows) == sorted(result["acknowledged"])


def test_runs_from_inside_a_running_event_loop(live):
    # Playwright's sync API, for one, runs an event loop in the calling thread
    # (a thread of the test's own: the browser tests may have left one in this one)
    summary = {}

    async def inside():
        summary.update(run(live.url + "/s/pilot/", participants=2, concurrency=2, seed=5))

    thread = threading.Thread(target=asyncio.run, args=(inside(),))
    thread.start()
    thread.join(60)
    assert summary["errors"] == [] and summary["completed"] == 2


def test_open_loop_with_think_time_keeps_one_connection_per_participant(live, db_path):
    t0 = time.monotonic()
    summary = run(live.url + "/s/pilot/", participants=6, arrival_rate=30, think=(0.03, 0.06),
                  seed=11)
    wall = time.monotonic() - t0
    assert summary["errors"] == [] and summary["completed"] == 6
    assert sorted(stored(db_path)) == sorted(summary["acknowledged"])
    # 21 pauses of >= 30 ms each (consent, demographics, 19 pages) per participant
    assert wall > 21 * 0.03
    assert 2 <= summary["connections_max"] <= 6  # one keep-alive connection each, at most
    assert summary["requests"] >= 6 * 22 and summary["request_latency_ms"]["p99"] > 0
    with pytest.raises(BadInput, match="MIN-MAX"):
        run(live.url, participants=1, arrival_rate=1, think=("a", 2))
    with pytest.raises(BadInput, match="arrival rate"):
        run(live.url, participants=1, arrival_rate=0)


def test_idle_keep_alive_connections_do_not_lock_newcomers_out(study_file, db_path):
    """#19: Granian's defaults capped the connections a worker serves at
    backlog / workers (1,024 with one worker), idle keep-alive ones included:
    the next participant got no answer (this test fails with ``--backlog 1024
    --max-connections 1024``).  ``caristudy serve``'s defaults hold them all."""
    server = LiveServer(study_file, db_path, workers=1).start()
    request = f"GET /api/studies HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n\r\n".encode()

    async def hold_then_ask(n):
        conns = []
        try:
            for _ in range(n):  # open, one request each, then left idle (a person reading)
                reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
                writer.write(request)
                conns.append((reader, writer))
            for reader, _ in conns:
                assert (await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 20)).startswith(
                    b"HTTP/1.1 200")
            t0 = time.monotonic()
            reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
            conns.append((reader, writer))
            writer.write(request)
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 10)
            return head, time.monotonic() - t0
        finally:
            for _, writer in conns:
                writer.close()

    try:
        head, seconds = asyncio.run(hold_then_ask(1100))
    finally:
        server.stop()
    assert head.startswith(b"HTTP/1.1 200") and seconds < 5
