#!/usr/bin/env bash
# Re-run one stage from the cache: the first run computes everything; changing an ICP setting
# recomputes icp_qe and what follows it, never ingest; --force metrics recomputes metrics alone.
set -euo pipefail
cd "$(dirname "$0")/.."
INPUT=${1:-tests/data/kitti_real_00_f01-10}
BIN=.venv/bin/inaf-batch
$BIN run --input "$INPUT" --sequence 00 --out out/rerun
$BIN stages --input "$INPUT" --sequence 00 --set icp_qe.max_iterations=20
$BIN run --input "$INPUT" --sequence 00 --out out/rerun --set icp_qe.max_iterations=20
$BIN run --input "$INPUT" --sequence 00 --out out/rerun --force metrics
