"""Time to build the built-in face set and population statistics, from a cold
cache (a fresh temporary cache directory) and from a warm one.

Each phase runs in a fresh interpreter so in-memory caches don't hide the cost.
Prints seconds and the cold / warm ratio.
"""
import os
import subprocess
import sys
import tempfile
import time

PHASE = ("from generators.faces import default_face_set;"
         "fs = default_face_set(); fs.stats; print(len(fs), fs.n_vertices, len(fs.caricatures))")


def run(env):
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", PHASE], env=env, check=True, capture_output=True)
    return time.perf_counter() - start


def main():
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, CARISTUDY_CACHE=cache)
        cold = run(env)
        warm = min(run(env) for _ in range(3))
        base = min(run_bare() for _ in range(3))
    print(f"face set + population stats, cold cache: {cold:6.2f} s")
    print(f"face set + population stats, warm cache: {warm:6.2f} s  (interpreter + imports alone: {base:.2f} s)")
    print(f"cold / warm ratio: {cold / warm:.1f}x")


def run_bare():
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import generators.faces"], check=True)
    return time.perf_counter() - start


if __name__ == "__main__":
    main()
