#!/usr/bin/env bash
# Sets everything up (scripts/setup.sh) and runs the main job on the built-in demo drive: for now the
# ten real KITTI 00 scans shipped in tests/data (the simulator will replace them).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec .venv/bin/inaf-batch run --input tests/data/kitti_real_00_f01-10 --sequence 00 --pipeline icp --out out/demo "$@"
