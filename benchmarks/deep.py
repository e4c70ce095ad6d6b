"""Deep method on CPU: inference time per face (median over warm calls, with a
reference style and with a sampled style) and training iterations per second
(built-in data, default batch size), for 1 and 2 torch threads.

Target: inference under 100 ms per face on the default (7,664-vertex) mesh.
Usage: .venv/bin/python benchmarks/deep.py [--repeats N] [--train-iterations N]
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
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--train-iterations", type=int, default=20)
    args = ap.parse_args()
    fs = default_face_set()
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
