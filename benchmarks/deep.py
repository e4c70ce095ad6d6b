"""Deep method on CPU: how much it exaggerates, inference time per face (median
over warm calls, with a reference style and with a sampled style) and training
iterations per second (built-in data, default batch size), for 1 and 2 torch threads.

Exaggeration: on held-out identities (``sample_identities(seed=1234)``, not in
the training population), the median RMS displacement of the raw output
(``smoothing=0``, sampled training-caricature style) from its input, against
the median displacement of the built-in stand-in caricatures from their source
faces; with the held-out domain classifier's caricature fraction, the identity
check, the roughness of both displacements and the flipped triangles of the
output (normal turned by more than 90 degrees, as the quality flags count them;
median and maximum per face, of 15,040).  The same row for the 12 study
identities (``study_faces()``, style seeds 0..11 as ``stimuli build`` uses them).

Targets: displacement ratio >= 0.8, >= 90 % classified caricature, every output
nearest its own input, median flipped triangles <= 20 per face; inference under
100 ms per face on the 7,664-vertex mesh.
Usage: .venv/bin/python benchmarks/deep.py [--identities N] [--pairs N] [--repeats N] [--train-iterations N]
       [--model DIR] [--no-timing]
"""
import argparse
import pathlib
import statistics
import sys
import time

# run as a script, this folder comes first on sys.path, where benchmarks/generators.py
# would shadow the generators package
_HERE = pathlib.Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if pathlib.Path(p or ".").resolve() != _HERE]

import torch  # noqa: E402

from generators.deep.method import caricaturize  # noqa: E402
from generators.deep.train import TrainConfig, Trainer  # noqa: E402
from generators.faces import default_face_set, study_faces  # noqa: E402

TARGET_MS = 100.0
TARGET_RATIO = 0.8
TARGET_CARICATURE = 0.9
TARGET_FLIPPED = 20      # median flipped triangles per face (the stage-1 model had 19)


def exaggeration(face_set, n_identities, n_pairs, smoothings, model_dir=None):
    from generators.deep.evaluate import DomainClassifier, caricature_pairs, displacements_mm
    from generators.deep.model import load_model
    from generators.faces import load_face_model, study_faces
    from generators.faces.sampling import identity_vertices, sample_identities

    model = load_model(model_dir)
    sources, cars = caricature_pairs(n_pairs)
    car_disp = displacements_mm(sources, cars)
    held_out = identity_vertices(sample_identities(load_face_model(), n_identities, 1234), load_face_model())
    _, study, _ = study_faces()
    clf = DomainClassifier.fit(face_set.vertices, face_set.caricatures.vertices)
    for smoothing in smoothings:
        _exaggeration_row(face_set, model, clf, f"{n_identities} held-out identities", held_out, 1234,
                          sources, cars, car_disp, smoothing, model_dir)
        _exaggeration_row(face_set, model, clf, f"{len(study)} study identities", study, 0,
                          sources, cars, car_disp, smoothing, model_dir)


def _exaggeration_row(face_set, model, clf, what, inputs, seed, sources, cars, car_disp, smoothing, model_dir):
    import numpy as np

    from generators.deep.evaluate import displacements_mm, identity_kept, roughness
    from generators.operators import turned_over

    n_pairs = len(cars)
    outputs = np.stack([caricaturize(v, face_set=face_set, seed=seed + i, smoothing=smoothing, model_dir=model_dir)
                        for i, v in enumerate(inputs)])
    disp = displacements_mm(inputs, outputs)
    frac = float((clf.decision(outputs) > 0).mean())
    kept = float(identity_kept(inputs, outputs).mean())
    flipped = turned_over(inputs, outputs, face_set.faces).sum(axis=-1)
    car_flipped = turned_over(sources, cars, face_set.faces).sum(axis=-1)
    work_faces = model.transfer.work_faces
    ratio = np.median(disp) / np.median(car_disp)
    ok = (ratio >= TARGET_RATIO and frac >= TARGET_CARICATURE and kept == 1.0
          and np.median(flipped) <= TARGET_FLIPPED)
    print(f"exaggeration (smoothing={smoothing:g}), {what}: deep median {np.median(disp):.2f} mm, "
          f"caricature set median {np.median(car_disp):.2f} mm over {n_pairs} pairs, "
          f"ratio {ratio:.2f} (target >= {TARGET_RATIO}); classified caricature {100 * frac:.0f} % "
          f"(target >= {100 * TARGET_CARICATURE:.0f} %); identity kept {100 * kept:.0f} %; roughness deep "
          f"{np.median(roughness(outputs - inputs, model.transfer, work_faces)):.3f}, caricature set "
          f"{np.median(roughness(cars - sources, model.transfer, work_faces)):.3f}; flipped triangles median "
          f"{np.median(flipped):g}, max {flipped.max()} of {len(face_set.faces)} (target median <= "
          f"{TARGET_FLIPPED}; caricature set median {np.median(car_flipped):g}, max {car_flipped.max()}): {'ok' if ok else 'MISSED'}")


def inference_ms(face_set, faces, repeats, **params):
    caricaturize(faces[0], face_set=face_set, **params)  # warm: model load, caches
    times = []
    for i in range(repeats):
        v = faces[i % len(faces)]
        start = time.perf_counter()
        caricaturize(v, face_set=face_set, seed=i, **params)
        times.append(1000 * (time.perf_counter() - start))
    return statistics.median(times)


def training_its(face_set, iterations):
    trainer = Trainer(face_set.vertices, face_set.caricatures.vertices, face_set.faces,
                      face_set.topology_key, seed=0, config=TrainConfig(iterations=iterations + 3))
    for _ in range(3):  # warm up
        trainer.step()
    start = time.perf_counter()
    for _ in range(iterations):
        trainer.step()
    return iterations / (time.perf_counter() - start), trainer.config.batch_size


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--identities", type=int, default=8, help="held-out identities for the exaggeration")
    ap.add_argument("--pairs", type=int, default=1000, help="caricature-source pairs of the built-in set")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--train-iterations", type=int, default=20)
    ap.add_argument("--model", default=None, help="model folder (default: the committed model)")
    ap.add_argument("--no-timing", action="store_true", help="exaggeration rows only")
    args = ap.parse_args()
    torch.set_num_threads(1)
    fs = default_face_set()
    exaggeration(fs, args.identities, args.pairs, (0.0, 1.0), args.model)
    if args.no_timing:
        return
    _, faces, _ = study_faces()
    ref = fs.caricatures.vertices[0]
    # inference always runs on one torch thread (generators.deep.model.INFERENCE_THREADS)
    ref_ms = inference_ms(fs, faces, args.repeats, style_reference=ref)
    sampled_ms = inference_ms(fs, faces, args.repeats)
    smooth_ms = inference_ms(fs, faces, args.repeats, smoothing=1.0)
    print(f"inference: {ref_ms:6.1f} ms/face with a reference style, {sampled_ms:6.1f} ms/face with a "
          f"sampled style, {smooth_ms:6.1f} ms/face with smoothing=1 (target < {TARGET_MS:.0f} ms: "
          f"{'ok' if max(ref_ms, sampled_ms, smooth_ms) < TARGET_MS else 'MISSED'})")
    for threads in (1, 2):
        torch.set_num_threads(threads)
        its, batch = training_its(fs, args.train_iterations)
        print(f"training, threads={threads}: {its:5.2f} it/s at batch {batch} ({its * batch:5.1f} meshes/s)")


if __name__ == "__main__":
    main()
