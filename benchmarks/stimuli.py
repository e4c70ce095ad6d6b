"""Benchmark of the stimulus build (issue 5).

1. Seconds to build the default set (12 identities x edfm, sela, geo1, geo2,
   deep + originals, 768 px) into an empty folder: every caricature
   generated (with its quality flags) and every image rendered.  The face and
   generator caches stay warm unless ``--cold-cache`` points the cache at an
   empty folder.
2. Seconds for the rebuild right after (incremental: nothing to redo).
3. Per-image render time of ``stimuli.Renderer`` (lights, framing, normals,
   coverage-aware cartoonization) against a bare pyrender render of the same
   mesh at the same size in the same process: the overhead ratio.

Targets: the whole default set in under 60 s on two cores, overhead ratio
under 1.5.  Prints one JSON object last.

    .venv/bin/python benchmarks/stimuli.py [--identities 12] [--size 768] [--workers 2] [--cold-cache]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# this file is called stimuli.py: keep its folder from shadowing the stimuli package
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

SET_TARGET_S = 60.0
OVERHEAD_TARGET = 1.5
RENDER_REPEATS = 15


def render_times(vertices, faces, size, repeats):
    """Median seconds per image: (ours, bare pyrender), measured alternately so
    that both see the same load on a shared machine.

    Bare = the plainest pyrender render of the same mesh at the same size:
    scene, ``Mesh.from_trimesh``, camera, one light, ``render``.  Ours =
    ``stimuli.Renderer.render`` with the study's settings (group framing,
    three lights, normals, coverage-aware cartoonization, compositing).
    """
    import numpy as np
    import pyrender
    import trimesh

    from stimuli.render import Framing, Renderer

    framing = Framing.of(vertices, yaw=30.0)
    mesh = trimesh.Trimesh(vertices - vertices.mean(axis=0), faces, process=False)
    pose = np.eye(4)
    pose[2, 3] = 0.5
    # the bare renderer is left to the end of the process: pyrender's delete()
    # terminates the process's EGL display, which would end ours too
    bare_renderer = pyrender.OffscreenRenderer(size, size)
    ours, bare = [], []
    with Renderer(size) as renderer:
        for i in range(repeats + 2):
            start = time.perf_counter()
            scene = pyrender.Scene(bg_color=(1.0, 1.0, 1.0, 1.0))
            scene.add(pyrender.Mesh.from_trimesh(mesh, smooth=True))
            scene.add(pyrender.PerspectiveCamera(yfov=np.radians(25.0)), pose=pose)
            scene.add(pyrender.DirectionalLight(intensity=3.0), pose=pose)
            bare_renderer.render(scene)
            middle = time.perf_counter()
            renderer.render(vertices, faces, framing=framing)
            if i >= 2:  # the first renders compile shaders
                bare.append(middle - start)
                ours.append(time.perf_counter() - middle)
    return statistics.median(ours), statistics.median(bare)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--identities", type=int, default=12)
    parser.add_argument("--size", type=int, default=768)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--methods", default="edfm,sela,geo1,geo2,deep")
    parser.add_argument("--cold-cache", action="store_true",
                        help="use an empty cache folder (face data and generator caches rebuilt)")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        if args.cold_cache:
            os.environ["CARISTUDY_CACHE"] = os.path.join(tmp, "cache")
        from stimuli.build import build_set
        from stimuli.config import load_config

        config = load_config(None, size=args.size, identities=args.identities,
                             methods=[m for m in args.methods.split(",") if m])
        out = os.path.join(tmp, "set")
        start = time.perf_counter()
        report = build_set(config, out, workers=args.workers, progress=False)
        build_s = time.perf_counter() - start
        for line in report.summary():
            print(line)
        start = time.perf_counter()
        again = build_set(config, out, workers=args.workers, progress=False)
        rebuild_s = time.perf_counter() - start

    from generators.faces import load_face_model, study_faces

    _, vertices, _ = study_faces(n=1)
    faces = load_face_model().faces
    mine, bare = render_times(vertices[0], faces, args.size, RENDER_REPEATS)
    result = {
        "identities": args.identities, "methods": config.all_methods, "size": args.size,
        "workers": args.workers, "cold_cache": args.cold_cache,
        "images": sum(1 for c in report.cells if c.file),
        "failed": [f"{c.identity}/{c.method}" for c in report.failures],
        "flagged": len(report.flagged),
        "build_s": round(build_s, 2), "build_target_s": SET_TARGET_S,
        "worker_seconds": report.phase_seconds,
        "rebuild_s": round(rebuild_s, 2), "rebuild_rendered": again.rendered,
        "rebuild_generated": again.generated,
        "render_ms": round(1000 * mine, 1), "bare_pyrender_ms": round(1000 * bare, 1),
        "render_overhead_ratio": round(mine / bare, 3), "overhead_target": OVERHEAD_TARGET,
    }
    print(f"build {build_s:.1f} s (target < {SET_TARGET_S:.0f} s), rebuild {rebuild_s:.1f} s; "
          f"render {1000 * mine:.0f} ms vs bare pyrender {1000 * bare:.0f} ms per {args.size} px image "
          f"(ratio {mine / bare:.2f}, target < {OVERHEAD_TARGET})")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
