#!/usr/bin/env bash
# Runs the whole test suite in the project's virtualenv.  Services the tests
# need (PostgreSQL) are started by the test fixtures themselves.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
export PYTHONHASHSEED=0
exec "$VENV/bin/python" -m pytest "$@"
