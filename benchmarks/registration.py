"""Seconds to register one ~10k-vertex scan to the face set's topology, and how well it fits.

The scans are held-out built-in identities (a seed the population does not
use) with the top of the forehead cut off, remeshed to ~10k vertices and
scaled to millimetres (:func:`generators.registration.synthetic_scan`); with
``--hard`` they also get 0.2 mm of noise and a hole over the left cheek.
What is loaded once per process (the face set, MediaPipe, the GL context) is
warmed up first; each run times :func:`register_scan` on one scan and prints
its stages, the median surface distance scan -> registered (as a fraction of
the scan's extent, target < 0.5 %) and the vertex error against the identity
the scan was made from (the correspondence a surface distance cannot see),
against the 10 s target.

    python benchmarks/registration.py [--scans 4] [--vertices 10000] [--hard]
"""
import argparse
import os
import time

import numpy as np

TARGET_S = 10.0
TARGET_FRACTION = 0.005
HELD_OUT_SEED = 777
NOISE_MM = 0.2
HOLE_RADIUS_MM = 15.0


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=4)
    parser.add_argument("--vertices", type=int, default=10000)
    parser.add_argument("--hard", action="store_true", help="add noise and a hole to each scan")
    args = parser.parse_args(argv)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

    from stimuli.registration import FrontalRenderer, builtin_template
    from generators import registration as reg
    from generators.alignment import fit_rigid
    from generators.faces import load_face_model, sampling

    start = time.perf_counter()
    face_set, template = builtin_template()
    model = load_face_model()
    truth = sampling.identity_vertices(sampling.sample_identities(model, args.scans + 1, HELD_OUT_SEED), model)
    rng = np.random.default_rng(HELD_OUT_SEED)
    scans = []
    for v in truth:
        sv, sf = reg.synthetic_scan(v, face_set.faces, target_vertices=args.vertices)
        if args.hard:
            sv = sv + rng.normal(0.0, NOISE_MM, sv.shape)
            # the left cheek (+x is the character's left): 60 % of the way out, mid height
            centre = np.median(sv, axis=0)
            target = centre[:2] + [0.6 * (sv[:, 0].max() - centre[0]), 0.0]
            cheek = sv[np.argmin(np.linalg.norm(sv[:, :2] - target, axis=1))]
            hole = np.linalg.norm(sv - cheek, axis=1) < HOLE_RADIUS_MM
            tri_keep = ~hole[sf].any(axis=1)
            used, local = np.unique(sf[tri_keep], return_inverse=True)
            sv, sf = sv[used], local.reshape(-1, 3)
        scans.append((sv, sf))
    timings = {}

    def timed(name, fn):
        def wrapper(*a, **k):
            t = time.perf_counter()
            out = fn(*a, **k)
            timings[name] = timings.get(name, 0.0) + time.perf_counter() - t
            return out
        return wrapper

    for stage in ("scan_landmarks", "fit_pca", "fit_nonrigid", "surface_distances"):
        setattr(reg, stage, timed(stage, getattr(reg, stage)))
    with FrontalRenderer() as render:
        reg.register_scan(*scans[0], template, render, name="warm-up")
        print(f"warm-up (face set, MediaPipe, GL context, one scan): {time.perf_counter() - start:.1f} s")
        totals = []
        for i, ((sv, sf), v_true) in enumerate(zip(scans[1:], truth[1:])):
            timings.clear()
            t = time.perf_counter()
            r = reg.register_scan(sv, sf, template, render, name=f"scan{i}")
            totals.append(time.perf_counter() - t)
            # vertex error where the scan has data (the forehead top is extrapolated: reported apart)
            covered = v_true[:, 1] < v_true[:, 1].max() - 0.15 * np.ptp(v_true[:, 1])
            aligned = fit_rigid(r.vertices[covered], v_true[covered]).apply(r.vertices)
            err = np.linalg.norm(aligned - v_true, axis=1) * 1000.0
            stages = ", ".join(f"{k} {x:.2f}" for k, x in timings.items())
            print(f"scan{i}: {len(sv)} vertices, {totals[-1]:.2f} s ({stages}); median distance "
                  f"{r.median_distance:.3f} mm = {r.median_distance / r.extent:.3%} of extent, "
                  f"95th {r.p95_distance:.3f} mm, landmarks {r.landmark_error:.2f} mm, units {r.units}; "
                  f"vertex error {np.median(err[covered]):.2f} mm (forehead top, extrapolated: "
                  f"{np.median(err[~covered]):.1f} mm)")
    print(f"median {np.median(totals):.2f} s per scan (target < {TARGET_S:.0f} s)")


if __name__ == "__main__":
    main()
