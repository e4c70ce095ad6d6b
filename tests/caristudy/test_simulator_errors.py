"""The live simulator records the failures it expects (the server unreachable, a
refusal, a reply that is not JSON) per participant, and lets anything else fail
the run (issue 32: it used to swallow KeyError and ValueError, coding errors too).

The "server" is a real HTTP server on a loopback port (the standard library's),
answering each enrolment with the reply a test sets: the simulator's own client
and error handling run unchanged.
"""
from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from caristudy import simulator


def _serve(status: int, body: bytes):
    class Handler(BaseHTTPRequestHandler):
        def do_POST(self):  # noqa: N802 (the standard library's name)
            self.rfile.read(int(self.headers.get("Content-Length", 0)))
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    return server, thread


@pytest.fixture
def server():
    started = []

    def start(status, body):
        started.append(_serve(status, body))
        return f"http://127.0.0.1:{started[-1][0].server_address[1]}/s/x/"

    yield start
    for srv, thread in started:
        srv.shutdown()
        srv.server_close()
        thread.join()


@pytest.mark.parametrize("status, body, message", [
    (403, json.dumps({"error": "closed"}).encode(), "enrolment refused (403)"),
    (201, b"<html>not json</html>", "reply 201 is not JSON"),
])
def test_expected_failures_are_recorded_per_participant(server, status, body, message):
    result = simulator.run(server(status, body), participants=2, concurrency=2, retry_for=1,
                           progress=False)
    assert result["completed"] == 0 and len(result["errors"]) == 2, result["errors"]
    assert all(message in e for e in result["errors"]), result["errors"]


def test_an_unexpected_error_fails_the_run(server):
    """A 201 without the token the protocol promises is a bug, not a participant's bad luck."""
    with pytest.raises(KeyError, match="token"):
        simulator.run(server(201, json.dumps({"participant": "p1"}).encode()), participants=1,
                      retry_for=1, progress=False)
