"""Registration of scans as labs have them, against the faces they were made from.

Held-out built-in identities (a seed the population does not use) become
scan-like inputs in another topology (remeshed: subdivided and decimated):

* ``cut 8 %`` / ``cut 15 %`` / ``cut 25 %``: the top of the mask's triangles
  cut off (a scanner's field of view or a hairline), millimetres;
* ``hole + noise``: a 15 mm hole over the left cheek and 0.2 mm of noise;
* ``z-up cm``: facing -y with +z up (as many scanners export), centimetres;
* ``full head``: anny's whole head (skin, ears, scalp, neck) with the
  identity's blend targets, Loop-subdivided and remeshed to ~20k vertices,
  millimetres (:func:`generators.registration.head_scan`): the registration
  itself finds and fits the facial mask on it;
* ``full head + cut 15 % + noise + z-up inches``: all of it at once.

Each case reports, against the true face (:func:`generators.registration.truth_errors`):
the whole registered mesh's median distance to the true surface after a
similarity ICP onto it (target < 0.5 % of the truth's extent; the
vertex-to-same-vertex figure, which also counts sliding along the surface, is
printed beside it), the error
in the unobserved part against the mean face's there (target: no worse),
the height and width against the truth's (target: within 15 %), the
observed fraction of the mask and the seconds taken.

    python benchmarks/registration.py [--identities 3] [--cases "cut 8 %,full head"]
        [--limit 1] [--json out.json] [--sheet registration_cases.png]
"""
import argparse
import json
import os
import pathlib
import sys
import time

import numpy as np

# run as a script, this folder comes first on sys.path, where benchmarks/generators.py
# would shadow the generators package
_HERE = pathlib.Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if pathlib.Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))

HELD_OUT_SEED = 777
TARGET_WHOLE = 0.005
TARGET_EXTENT_RATIO = 0.15
SCAN_VERTICES = 10000
HEAD_VERTICES = 20000
NOISE_MM = 0.2
HOLE_RADIUS_MM = 15.0
Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])   # +y up -> +z up, facing -y
INCH = 0.0254


def with_hole(v, f, radius):
    """The mesh without the triangles within ``radius`` of a point on its left cheek."""
    centre = np.median(v, axis=0)
    target = centre[:2] + [0.6 * (v[:, 0].max() - centre[0]), 0.0]
    cheek = v[np.argmin(np.linalg.norm(v[:, :2] - target, axis=1))]
    hole = np.linalg.norm(v - cheek, axis=1) < radius
    used, local = np.unique(f[~hole[f].any(axis=1)], return_inverse=True)
    return v[used], local.reshape(-1, 3)


def make_case(name, truth, identity, faces, model, rng):
    """(vertices, faces) of one case, in the case's unit and orientation."""
    from generators import registration as reg

    if name.startswith("cut"):
        v, f = reg.cut_top(truth, faces, float(name.split()[1]) / 100.0)
        v, f = reg.remesh(v, f, SCAN_VERTICES)
        return v * 1000.0, f
    if name == "hole + noise":
        v, f = reg.remesh(truth, faces, SCAN_VERTICES)
        v, f = with_hole(v * 1000.0, f, HOLE_RADIUS_MM)
        return v + rng.normal(0.0, NOISE_MM, v.shape), f
    if name == "z-up cm":
        v, f = reg.remesh(truth, faces, SCAN_VERTICES)
        return v @ Z_UP.T * 100.0, f
    if name == "full head":
        v, f = reg.head_scan(identity, model, target_vertices=HEAD_VERTICES)
        return v * 1000.0, f
    if name == "full head + cut 15 % + noise + z-up inches":
        v, f = reg.head_scan(identity, model, target_vertices=HEAD_VERTICES)
        v, f = reg.cut_top(v, f, 0.15)
        v = v + rng.normal(0.0, NOISE_MM / 1000.0, v.shape)
        return v @ Z_UP.T / INCH, f
    raise SystemExit(f"unknown case {name!r}; cases: {', '.join(CASES)}")


CASES = ("cut 8 %", "cut 15 %", "cut 25 %", "hole + noise", "z-up cm", "full head",
         "full head + cut 15 % + noise + z-up inches")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--identities", type=int, default=3)
    parser.add_argument("--seed", type=int, default=HELD_OUT_SEED)
    parser.add_argument("--limit", type=int, help="register only the first LIMIT of the sampled identities "
                                                  "(the sample depends on --identities)")
    parser.add_argument("--cases", default=",".join(CASES), help="comma-separated case names")
    parser.add_argument("--json", help="write every case's figures here")
    parser.add_argument("--sheet", help="write a contact sheet of the first identity's cases here")
    args = parser.parse_args(argv)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

    from generators import registration as reg
    from generators.faces import load_face_model, sampling
    from stimuli.registration import FrontalRenderer, builtin_template, contact_sheet

    face_set, template = builtin_template()
    model = load_face_model()
    identities = sampling.sample_identities(model, args.identities, args.seed)
    truths = sampling.identity_vertices(identities, model)
    if args.limit is not None:
        identities, truths = identities[:args.limit], truths[:args.limit]
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    rows, sheet = [], ([], [], [])
    with FrontalRenderer() as render:
        for i, (identity, truth) in enumerate(zip(identities, truths)):
            rng = np.random.default_rng([args.seed, i])
            for case in cases:
                v, f = make_case(case, truth, identity, face_set.faces, model, rng)
                start = time.perf_counter()
                r = reg.register_scan(v, f, template, render, name=f"id{i + 1:02d} {case}")
                seconds = time.perf_counter() - start
                err = reg.truth_errors(r.vertices, truth, face_set.faces, r.observed, template.mean)
                ok = (err["whole_fraction"] < TARGET_WHOLE
                      and max(abs(err["height_ratio"] - 1), abs(err["width_ratio"] - 1)) <= TARGET_EXTENT_RATIO
                      and not err["unobserved_mm"] > err["mean_face_unobserved_mm"])
                rows.append({"identity": f"id{i + 1:02d}", "case": case, "vertices": len(v), "units": r.units,
                             "orientation": r.orientation, "seconds": round(seconds, 2),
                             "median_distance_fraction": r.median_distance / r.extent, **err, "ok": ok})
                print(f"id{i + 1:02d} {case:42s} {len(v):6d} v {r.units:12s} {r.orientation:17s} "
                      f"whole {err['whole_fraction']:.3%} (vertex-wise {err['correspondence_fraction']:.2%})  unobserved {err['unobserved_mm']:.1f} mm "
                      f"(mean face {err['mean_face_unobserved_mm']:.1f})  height x{err['height_ratio']:.2f} "
                      f"width x{err['width_ratio']:.2f}  observed {err['observed_fraction']:.0%}  "
                      f"{seconds:.1f} s  {'ok' if ok else 'MISSED'}", flush=True)
                if i == 0 and args.sheet:
                    sheet[0].append((v, f, None))
                    sheet[1].append(r)
                    sheet[2].append(case)
    whole = np.array([r["whole_fraction"] for r in rows])
    print(f"{sum(r['ok'] for r in rows)} of {len(rows)} cases within the targets; whole-mesh error median "
          f"{np.median(whole):.3%}, largest {whole.max():.3%} (target < {TARGET_WHOLE:.1%})")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"seed": args.seed, "cases": rows}, fh, indent=1)
    if args.sheet:
        contact_sheet(sheet[0], sheet[1], face_set.faces, sheet[2]).save(args.sheet)
        print(f"sheet: {args.sheet}")


if __name__ == "__main__":
    main()
