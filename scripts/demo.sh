#!/usr/bin/env bash
# Sets everything up (scripts/setup.sh) and runs the main job on the built-in demo drive: a
# simulated drive that comes back to its start, written as MCAP and run through the pipeline.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec .venv/bin/inaf-batch demo --out out/demo "$@"
