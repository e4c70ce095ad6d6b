"""Deep method on CPU: inference time per face (median over warm calls, with a
reference style and with a sampled style) and training iterations per second
(built-in data, default batch size), for 1 and 2 torch threads.

Target: inference under 100 ms per face on the default (7,664-vertex) mesh.
Usage: .venv/bin/python benchmarks/deep.py [--repeats N] [--train-iterations N]
"""
import argparse
import statistics
import time

import numpy as np
import torch

from generators.deep.method import caricaturize
from generators.deep.train import TrainConfig, Trainer
from generators.faces import default_face_set, study_faces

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
    for threads in (1, 2):
        torch.set_num_threads(threads)
        ref_ms = inference_ms(fs, faces, args.repeats, style_reference=ref)
        sampled_ms = inference_ms(fs, faces, args.repeats)
        its, batch = training_its(fs, args.train_iterations)
        print(f"threads={threads}: inference {ref_ms:6.1f} ms/face with a reference style, "
              f"{sampled_ms:6.1f} ms/face with a sampled style (target < {TARGET_MS:.0f} ms: "
              f"{'ok' if max(ref_ms, sampled_ms) < TARGET_MS else 'MISSED'}); "
              f"training {its:5.2f} it/s at batch {batch} ({its * batch:5.1f} meshes/s)")


if __name__ == "__main__":
    main()
