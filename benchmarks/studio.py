"""Benchmark of the caricature studio (issue 11): latency from a knob change
to the new mesh arriving in the page, per method, with a warm server.

A real `caristudy studio` server runs in its own process (models built by its
warm-up before timing starts); Debian's chromium (Playwright, headless) opens
the page and, for each method, moves one knob through ``--steps`` values it
has not had before (so every step is a real computation, never the server's
cache), one change at a time.  The page times each change itself: from the
knob's change (``performance.now()``) to the mesh in its geometry buffer
(request, caricaturize, fast flags, Float32 transfer, decoding, normals).
The full quality flags, which the page asks for once the knob rests, are
not part of it; the benchmark lets them finish before the next method.

Target: median and p95 under 150 ms for the rule-based methods.  Prints a
table, then one JSON object.

    .venv/bin/python benchmarks/studio.py [--steps 30] [--methods edfm,sela,geo1,geo2,deep]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import urllib.request

import numpy as np

TARGET_MS = 150.0
RULE_BASED = ("edfm", "sela", "geo1", "geo2", "geo")
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
# the knob each method sweeps, over a range inside its declared one
KNOBS = {"edfm": ("factor", 0.5, 3.5), "sela": ("gamma", 0.05, 0.45),
         "geo1": ("curvature_full", 0.5, 10.0), "geo2": ("proportion_nose", 0.1, 2.9),
         "geo": ("proportion_full", 0.1, 2.9), "deep": ("strength", 0.1, 2.9)}


def start_server(presets_dir):
    proc = subprocess.Popen([sys.executable, "-m", "caristudy.cli", "studio", "--port", "0",
                             "--presets", presets_dir], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    line = proc.stdout.readline()
    if "http://" not in line:
        proc.kill()
        raise RuntimeError(f"the studio did not start: {line!r}")
    url = line.split("http://", 1)[1].split()[0].rstrip("/")
    url = f"http://{url}"
    deadline = time.time() + 600
    while time.time() < deadline:  # wait for the warm-up (face set, every model)
        state = json.load(urllib.request.urlopen(f"{url}/api/state"))
        if state["warm_up"] is not None:
            return proc, url, state["warm_up"]
        time.sleep(0.5)
    proc.kill()
    raise RuntimeError("the studio's warm-up did not finish in 10 minutes")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--methods", default="edfm,sela,geo1,geo2,deep")
    args = parser.parse_args(argv)
    from playwright.sync_api import sync_playwright

    methods = [m for m in args.methods.split(",") if m]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        proc, url, warm = start_server(tmp)
        warm_s = time.perf_counter() - t0
        results = {}
        try:
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
                page = browser.new_page(viewport={"width": 1400, "height": 860})
                page.goto(url + "/")
                page.wait_for_function("document.querySelector('#status').textContent === 'ready'",
                                       timeout=120000)
                for m in methods:
                    if warm.get(m):
                        results[m] = {"error": warm[m]}
                        continue
                    page.evaluate("(m) => window.studio.selectMethod(m)", m)
                    page.evaluate("window.studio.whenIdle()")
                    name, lo, hi = KNOBS[m]
                    before = len(page.evaluate("window.studio.latencies()"))
                    for v in np.linspace(lo, hi, args.steps):
                        page.evaluate("([n, v]) => window.studio.setParam(n, v)", [name, round(float(v), 6)])
                    page.evaluate("window.studio.whenIdle()")
                    lat = page.evaluate("window.studio.latencies()")[before:]
                    # the full flags of the resting knob follow (seconds of CPU): let them
                    # finish so that they do not compete with the next method's changes
                    page.wait_for_function("window.studio.flags() !== null", timeout=120000)
                    ms = np.array([x["ms"] for x in lat])
                    server = np.array([x["server_ms"] for x in lat])
                    results[m] = {"knob": name, "n": len(ms), "median_ms": float(np.median(ms)),
                                  "p95_ms": float(np.percentile(ms, 95)), "max_ms": float(ms.max()),
                                  "server_median_ms": float(np.median(server)),
                                  "server_p95_ms": float(np.percentile(server, 95)),
                                  "overhead_median_ms": float(np.median(ms - server)),
                                  "overhead_p95_ms": float(np.percentile(ms - server, 95)),
                                  "target_ms": TARGET_MS if m in RULE_BASED else None,
                                  "meets_target": bool(np.percentile(ms, 95) < TARGET_MS) if m in RULE_BASED else None}
                browser.close()
        finally:
            proc.terminate()
            proc.wait(10)
    print(f"studio warm-up (face set + models): {warm_s:.1f} s; {args.steps} knob changes per method")
    print(f"{'method':8} {'knob':16} {'median':>8} {'p95':>8} {'max':>8} {'server':>8} {'srv p95':>8} "
          f"{'rest p95':>8}  target")
    for m, r in results.items():
        if "error" in r:
            print(f"{m:8} unavailable: {r['error']}")
            continue
        verdict = "" if r["target_ms"] is None else ("ok" if r["meets_target"] else "MISSED")
        print(f"{m:8} {r['knob']:16} {r['median_ms']:7.1f}  {r['p95_ms']:7.1f}  {r['max_ms']:7.1f}  "
              f"{r['server_median_ms']:7.1f}  {r['server_p95_ms']:7.1f}  {r['overhead_p95_ms']:7.1f}  {verdict}")
    print(json.dumps({"warm_up_s": warm_s, "steps": args.steps, "cpu_count": os.cpu_count(),
                      "methods": results}))


if __name__ == "__main__":
    main()
