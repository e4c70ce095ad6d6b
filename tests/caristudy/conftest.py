"""Fixtures of the command tests: one cold build of the demo's stimulus set per run.

The demo (tests/caristudy/test_demo.py) and the README's commands
(test_readme.py: ``caristudy demo`` at 768 px, ``caristudy stimuli build
... --size 384``) all build examples/study.toml: 12 identities x 5 methods,
the same 60 caricatures at every image size (a caricature's generation key
does not depend on the size).  Generating them is most of a build's cost, so
the run generates them once: :func:`study_set` runs ``caristudy stimuli build``
of examples/study.toml on an empty folder (the cold build, checked here:
60 generated, 72 rendered), and those tests start their stimulus folders as a
copy of it, so their commands reuse its caricatures and render their own
images at their own size (which they check).
"""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.helpers import run_cli

ROOT = Path(__file__).resolve().parents[2]
SHARED_SIZE = 64          # the smallest size the builds take: only its meshes are reused
COLD_BUILD_TIMEOUT_S = 1800   # idle 2-core machine: ~1.5-2.5 min; cold caches on a shared one: far more


def _run_root(tmp_path_factory) -> Path:
    """The folder every worker of this run shares (pytest-xdist gives each worker
    its own base folder inside it; a serial run has just its own)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if base.name.startswith("popen-gw") else base


@pytest.fixture(scope="session")
def study_set(tmp_path_factory) -> Path:
    """examples/study.toml built once per run (shared by the xdist workers: the
    first one builds it under a lock, the others wait for it), at SHARED_SIZE px."""
    from caristudy_common.cache import build_lock

    root = _run_root(tmp_path_factory)
    done = root / "study_set"
    with build_lock(root / "study_set"):
        if not (done / "manifest.csv").is_file():
            partial = root / "study_set.partial"
            shutil.rmtree(partial, ignore_errors=True)
            r = run_cli("stimuli", "build", "--config", ROOT / "examples" / "study.toml", "--out",
                        partial, "--size", SHARED_SIZE, "--quiet", timeout=COLD_BUILD_TIMEOUT_S)
            assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
            summary = r.stdout + r.stderr
            assert "generated 60, rendered 72, reused 0" in summary, summary[-2000:]
            partial.rename(done)
    return done


def seed_stimuli(study_set: Path, folder: Path) -> Path:
    """``folder`` (which must not exist) as a copy of the run's built set."""
    shutil.copytree(study_set, folder)
    return folder
