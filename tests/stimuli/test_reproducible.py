"""The same stimuli whatever the derived-data cache held (issue 31).

Every build here runs as a user runs it, ``caristudy stimuli build`` in a new
process, with ``CARISTUDY_CACHE`` pointing at a folder of the test's own: a
first build on an empty cache, then a rebuild on the cache it filled.  Derived
data built on a cold cache used to differ in the last bits from the same data
read back from the cache (the face model's subdivision matrix came back with
sorted indices), so every generation key, mesh hash and render key of the
warm rebuild differed from the cold build's and it regenerated everything.

Cost: each cold start builds the face set (~15 s and the population's PCA on
an idle 2-core machine; several minutes when the machine is shared by many
jobs, hence the longer timeouts).
"""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from stimuli.manifest import read_manifest
from tests.helpers import run_cli

# edfm (the population's PCA) and sela (the face model, any mesh operator):
# both read the cached face set; geo and deep add minutes, not a different path
BUILD = """
[build]
identities = 2
size = 48
methods = ["edfm", "sela"]
"""
HASHES = ("generation_key", "mesh_sha256", "render_key", "image_sha256")
COLD_TIMEOUT_S = 1500   # per test (pytest-timeout's default is 600 s); idle machine: ~1-2 min


def _env(cache) -> dict:
    return {**os.environ, "CARISTUDY_CACHE": str(cache), "PYTHONHASHSEED": "0"}


def _build(config, out, cache):
    r = run_cli("stimuli", "build", "--config", config, "--out", out, timeout=COLD_TIMEOUT_S,
                env=_env(cache))
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout + r.stderr


def _hashes(out) -> dict:
    return {(row["identity"], row["method"]): tuple(row[k] for k in HASHES)
            for row in read_manifest(out)}


@pytest.mark.timeout(COLD_TIMEOUT_S)
def test_a_rebuild_on_the_cache_a_cold_build_filled_reuses_everything(tmp_path):
    config = tmp_path / "study.toml"
    config.write_text(BUILD, encoding="utf-8")
    cache, out = tmp_path / "cache", tmp_path / "set"
    first = _build(config, out, cache)                        # an empty cache
    assert "generated 4, rendered 6" in first, first[-500:]   # 2 x 2 caricatures, 2 x 3 images
    cold = _hashes(out)
    assert len(cold) == 6 and all(all(h) for h in cold.values())
    manifest = (out / "manifest.csv").read_bytes()

    again = _build(config, out, cache)                        # the cache the first build filled
    assert "generated 0, rendered 0" in again, again[-500:]
    assert _hashes(out) == cold and (out / "manifest.csv").read_bytes() == manifest


PRINT_DERIVED = """
import hashlib, numpy as np
from generators.faces import default_face_set, study_faces
fs = default_face_set()
h = hashlib.sha256()
for a in (fs.vertices, fs.caricatures.vertices, fs.regions, fs.stats.mean, fs.stats.components,
          fs.stats.eigenvalues, study_faces()[1]):
    h.update(np.ascontiguousarray(a).tobytes())
print(h.hexdigest())
"""


@pytest.mark.timeout(COLD_TIMEOUT_S)
def test_derived_data_read_back_from_the_cache_equal_the_data_computed_cold(tmp_path):
    """The face set, its PCA and the study faces: bit-identical when built on
    an empty cache and when read back from it."""
    def digest():
        r = subprocess.run([sys.executable, "-c", PRINT_DERIVED], capture_output=True, text=True,
                           timeout=COLD_TIMEOUT_S, env=_env(tmp_path / "cache"))
        assert r.returncode == 0, r.stderr[-2000:]
        return r.stdout.strip()

    cold = digest()
    assert any((tmp_path / "cache" / "faces").iterdir())      # the first run filled the cache
    assert digest() == cold


def _must_not_build():
    raise AssertionError("the file is there: a hit builds nothing")


def test_a_built_face_model_equals_the_one_read_back(tmp_path, monkeypatch):
    """In one process: the freshly built face model (stored, then read back)
    and a second read of the file give the same fine meshes, bit for bit."""
    from caristudy_common.cache import disk_cached_arrays
    from generators.faces import face_model

    monkeypatch.setenv("CARISTUDY_CACHE", str(tmp_path))
    built = face_model.build_face_model()
    path = tmp_path / "model.npz"
    stored = face_model._from_arrays(disk_cached_arrays(path, lambda: face_model._to_arrays(built)))
    reread = face_model._from_arrays(disk_cached_arrays(path, _must_not_build))
    coarse = np.random.default_rng(0).normal(size=(4, len(built.template), 3))
    np.testing.assert_array_equal(stored.fine(coarse), reread.fine(coarse))
    # the built matrix itself sums in another order: this is what the read-back removes
    assert stored.subdivision.has_sorted_indices


THREADS_SCRIPT = """
import hashlib, sys
import numpy as np
import generators
from caristudy_common.cache import disk_cached_arrays
from generators.faces import default_face_set, face_model, sampling, study_faces

model = face_model.load_face_model()
# population faces 78, 82 and 91 of seed 1: measured to differ in the last bit
# between one and two OpenBLAS threads when built without the limit
people = [sampling.sample_identities(model, 100, 1)[i] for i in (78, 82, 91)]
built = disk_cached_arrays(sys.argv[1], lambda: {
    "coarse": np.stack([sampling.coarse_vertices(p, model) for p in people])})
h = hashlib.sha256(built["coarse"].tobytes())
fs = default_face_set()
face = study_faces()[1][0]
for method in ("edfm", "sela", "geo1"):
    out = generators.caricaturize(method, face, face_set=fs)
    h.update(out.tobytes())
    h.update(repr(generators.quality_flags(face, out, face_set=fs)).encode())
print(h.hexdigest())
"""


@pytest.mark.timeout(COLD_TIMEOUT_S)
def test_derived_data_and_caricatures_do_not_depend_on_the_blas_thread_count(tmp_path):
    """One OpenBLAS thread against two: the same cached arrays, caricatures and
    quality figures, bit for bit (before the limit in caristudy_common.threads,
    EDFM, Sela and Geo.1 of a study face and their quality figures differed)."""
    def digest(n):
        r = subprocess.run([sys.executable, "-c", THREADS_SCRIPT, str(tmp_path / f"coarse{n}.npz")],
                           capture_output=True, text=True, timeout=COLD_TIMEOUT_S,
                           env={**os.environ, "OPENBLAS_NUM_THREADS": n, "PYTHONHASHSEED": "0"})
        assert r.returncode == 0, r.stderr[-2000:]
        return r.stdout.strip()

    assert digest("1") == digest("2")
