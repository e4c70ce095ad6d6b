#!/usr/bin/env bash
# Runs the whole test suite in the project's virtualenv, over four worker
# processes (pytest-xdist; TEST_WORKERS=N for another count, 0 for one
# process).  Four on two cores because the tests wait a good part of their
# time (servers starting, browsers, subprocesses): on this 2-core machine an
# empty-cache run took 12 min 35 s over four workers (CPU 174 %) against
# 16 min 51 s over two.  Services the tests need (PostgreSQL, nginx) are started by the
# test fixtures themselves, per worker.  The rules a test follows to run
# under it: tests/conftest.py.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
export PYTHONHASHSEED=0
exec "$VENV/bin/python" -m pytest -n "${TEST_WORKERS:-4}" --dist loadgroup --no-loadscope-reorder \
    --durations=30 "$@"
