#!/usr/bin/env bash
# Sets everything up (scripts/setup.sh) and runs the test suite, one pytest-xdist worker a core
# (each test file on one worker, so that its module fixtures are built once). Extra arguments go to
# pytest: -n 0 runs it in one process.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec .venv/bin/python -m pytest -q -n auto --dist loadfile --no-loadscope-reorder "$@"
