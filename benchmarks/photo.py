"""Seconds from a photo to a textured caricature: landmarks, fit, texture, one method.

The photo is scikit-image's astronaut (512 x 512, a public-domain NASA
portrait).  Everything that is loaded once per process (the face set, the
landmark model, MediaPipe's graphs, the method's model) is warmed up first,
then each run times the per-photo work; prints the median of every stage and
of the whole, against the 0.5 s target (3D-CariNet: 0.23 s on a GPU).

    python benchmarks/photo.py [--runs 20] [--method edfm]
"""
import argparse
import pathlib
import sys
import time

import numpy as np

# run as a script, this folder comes first on sys.path, where benchmarks/generators.py
# would shadow the generators package
_HERE = pathlib.Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if pathlib.Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))

TARGET_S = 0.5


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--method", default="edfm", help="caricature method applied to the fitted face")
    args = parser.parse_args(argv)

    from skimage import data

    from generators import caricaturize
    from generators.faces import default_face_set
    from generators.photo import detect_landmarks, fit_landmarks, landmark_model
    from generators.photo.photoface import _texturing_for
    from generators.photo.texture import apply_style, texture_from_photo

    image = np.ascontiguousarray(data.astronaut())
    start = time.perf_counter()
    face_set = default_face_set()
    model = landmark_model(face_set)
    mesh = _texturing_for(face_set)
    lm = detect_landmarks(image)
    fit = fit_landmarks(lm, model, image=image)
    caricaturize(args.method, fit.vertices, face_set=face_set)
    print(f"warm-up (face set, landmark model, MediaPipe graphs, {args.method} model): "
          f"{time.perf_counter() - start:.2f} s")

    stages = {"landmarks": [], "fit": [], "texture": [], args.method: [], "total": []}
    for _ in range(args.runs):
        t0 = time.perf_counter()
        lm = detect_landmarks(image)
        t1 = time.perf_counter()
        fit = fit_landmarks(lm, model, image=image)
        t2 = time.perf_counter()
        colors, _, _ = texture_from_photo(image, fit.vertices, fit.camera, lm.points, mesh)
        apply_style(colors, "natural")
        t3 = time.perf_counter()
        caricaturize(args.method, fit.vertices, face_set=face_set)
        t4 = time.perf_counter()
        for name, dt in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0)):
            stages[name].append(dt)
    print(f"photo -> textured caricature, median of {args.runs} runs (astronaut, 512 x 512 px):")
    for name, times in stages.items():
        print(f"  {name:>10}: {np.median(times):.3f} s   (min {np.min(times):.3f}, max {np.max(times):.3f})")
    # the whole public call, as a user makes it: face_from_photo (landmarks, fit with the
    # calibrated shape regressor, texture, style) and the caricature
    from generators.photo import face_from_photo

    whole = []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        face = face_from_photo(image, texture_style="orange", face_set=face_set)
        caricaturize(args.method, face.vertices, face_set=face_set)
        whole.append(time.perf_counter() - t0)
    print(f"  face_from_photo + {args.method} (one call each): median {np.median(whole):.3f} s "
          f"(min {np.min(whole):.3f}, max {np.max(whole):.3f})")
    total = max(float(np.median(stages["total"])), float(np.median(whole)))
    print(f"target < {TARGET_S} s: {'met' if total < TARGET_S else 'NOT met'} ({total:.3f} s); "
          f"reprojection error {fit.reprojection_error_px:.2f} px, {fit.iterations} iterations")


if __name__ == "__main__":
    main()
