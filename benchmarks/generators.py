"""Per-face cost of the rule-based generators, against one sparse solve.

For the default face set (7,664 vertices) and a 4x finer version (every
population member, caricature and study face Loop-subdivided once more,
~30,600 vertices) this prints, per method:

- set-up: the first caricature in a fresh process with an empty disk cache
  (Sela's factorizations, EDFM's components, the geo model's gradient PCAs
  and kNN data are all built there);
- warm: the median time of one caricature once everything is cached
  (12 study faces x 5 rounds; Sela's default ``metric = "input"`` keeps each
  input's factorization, so rounds 2-5 reuse it);
- first sight: the median of the first round, where each face is new (for
  Sela's default, the input's own operators and factorization are built);
- ratio: warm / one ``scipy.sparse.linalg.spsolve`` of the mesh's cotangent
  Laplacian system with the face set's fixed vertices (three right-hand
  sides), timed between the caricatures so that both see the same load.

Targets (issue 3): ratio <= 0.25 and, on the default mesh, warm < 25 ms.
The machine's BLAS thread count is printed: on a shared 2-core machine
``OPENBLAS_NUM_THREADS=1`` avoids threads spinning for a core (the per-face
products are memory-bound, a second thread gains little).

Usage: ``python benchmarks/generators.py [--levels 0 1] [--rounds 5]``
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

# this file is called generators.py: keep its folder off the import path, or
# "import generators" would find the benchmark instead of the package
_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.getcwd()) != _here]

METHODS = ("edfm", "sela", "geo1", "geo2")
TARGET_RATIO = 0.25
TARGET_MS = 25.0


def finer_face_set(face_set, study):
    """The face set and study faces subdivided once more (4x the triangles)."""
    import numpy as np

    from generators.faces import FaceSet
    from generators.faces.subdivision import subdivision_matrix
    from generators.operators import boundary_vertices

    S, faces = subdivision_matrix(face_set.faces, face_set.n_vertices)
    S = S.tocsr()

    def up(v):
        m, n, _ = v.shape
        return np.ascontiguousarray(
            (S @ v.transpose(1, 0, 2).reshape(n, -1)).reshape(S.shape[0], m, 3).transpose(1, 0, 2))

    regions = S @ face_set.regions
    regions /= regions.sum(axis=1, keepdims=True)
    fixed = np.zeros(face_set.n_vertices, bool)
    fixed[face_set.border] = True
    # a fine vertex is fixed when it is made from fixed coarse vertices only
    inside = np.asarray((S.multiply(~fixed[None, :])).sum(axis=1)).ravel() < 1e-12
    border = np.union1d(boundary_vertices(faces), np.flatnonzero(inside))
    car = face_set.caricatures
    fine_car = FaceSet(up(car.vertices), faces, regions, border, car.names, description="finer")
    fine = FaceSet(up(face_set.vertices), faces, regions, border, face_set.names, fine_car,
                   description="finer")
    return fine, up(study)


def spsolve_problem(face_set, face):
    """The reference system: the mean face's cotangent Laplacian with the
    face set's fixed vertices, right-hand sides from ``face``."""
    import numpy as np

    from generators import operators as op

    L = op.cotangent_laplacian(face_set.stats.mean, face_set.faces)
    fixed = np.asarray(face_set.border)
    free = np.setdiff1d(np.arange(face_set.n_vertices), fixed)
    return L[free][:, free].tocsc(), (L @ face)[free] - L[free][:, fixed] @ face[fixed]


def measure(face_set, study, rounds, methods=METHODS):
    """{method: (set-up s, warm median s, spsolve median s, first-round median s)};
    one spsolve is timed after every identity, so that both medians see the
    same load."""
    import numpy as np
    import scipy.sparse.linalg as spla

    from generators import caricaturize

    face_set.stats  # the population's PCA belongs to the face data layer, not to a method
    A, b = spsolve_problem(face_set, study[0])
    rows = {}
    for method in methods:
        t = time.perf_counter()
        caricaturize(method, study[0], face_set=face_set)
        setup = time.perf_counter() - t
        times, solves = [], []
        for _ in range(rounds):
            for x in study:
                t = time.perf_counter()
                caricaturize(method, x, face_set=face_set)
                times.append(time.perf_counter() - t)
                t = time.perf_counter()
                spla.spsolve(A, b)
                solves.append(time.perf_counter() - t)
        first = float(np.median(times[1:len(study)]))   # face 0 was the set-up call
        rows[method] = (setup, float(np.median(times)), float(np.median(solves)), first)
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description="generators benchmark")
    parser.add_argument("--levels", type=int, nargs="+", default=[0, 1],
                        help="0 = the default mesh, 1 = one more subdivision")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    args = parser.parse_args(argv)
    # an empty cache, so that set-up includes fitting the geo model
    os.environ["CARISTUDY_CACHE"] = tempfile.mkdtemp(prefix="caristudy-bench-")
    from generators.faces import default_face_set, study_faces

    print(f"BLAS threads: OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}, "
          f"{os.cpu_count()} cores")
    base = default_face_set()
    _, study, _ = study_faces()
    print(f"{'mesh':>14} {'method':>7} {'set-up s':>9} {'warm ms':>9} {'spsolve ms':>11} "
          f"{'ratio':>6}  target  {'first-sight ms':>14}")
    for level in args.levels:
        face_set, faces = (base, study) if level == 0 else finer_face_set(base, study)
        for method, (setup, warm, solve, first) in measure(face_set, faces, args.rounds,
                                                            args.methods).items():
            ratio = warm / solve
            ok = ratio <= TARGET_RATIO and (level > 0 or warm * 1e3 < TARGET_MS)
            print(f"{face_set.n_vertices:>8} verts {method:>7} {setup:9.2f} {warm * 1e3:9.2f} "
                  f"{solve * 1e3:11.1f} {ratio:6.3f}  {'ok' if ok else 'MISSED':>6}  "
                  f"{first * 1e3:14.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
