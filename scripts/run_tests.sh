#!/usr/bin/env bash
# Runs the whole test suite in the project's virtualenv, over two worker
# processes (pytest-xdist; TEST_WORKERS=N for another count, 0 for one
# process).  Services the tests need (PostgreSQL, nginx) are started by the
# test fixtures themselves, per worker.  The rules a test follows to run
# under it: tests/conftest.py.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
export PYTHONHASHSEED=0
exec "$VENV/bin/python" -m pytest -n "${TEST_WORKERS:-2}" --dist loadgroup --no-loadscope-reorder \
    --durations=30 "$@"
