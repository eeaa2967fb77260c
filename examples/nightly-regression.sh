#!/usr/bin/env bash
# Nightly KITTI 00-10 regression with a baseline gate, on simulated drives:
#   1. simulate a small KITTI 00-10 (FRAMES scans a sequence),
#   2. run the regression once and keep it as the baseline (--update-baseline),
#   3. run it again against that baseline: the gate passes (exit 0),
#   4. run it with a degraded ICP setting (--set): the gate fails (exit 1) and regression.md says
#      which metric of which sequence got worse, and by how much.
# Settings (environment): FRAMES (200), SEQUENCES ("00 01 ... 10"), EXECUTOR (local or ray),
# JOBS (cores), OUT (out/nightly), PIPELINE (icp), DEGRADE (the --set of step 4).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin/inaf-batch
FRAMES=${FRAMES:-200}
SEQUENCES=${SEQUENCES:-"00 01 02 03 04 05 06 07 08 09 10"}
EXECUTOR=${EXECUTOR:-local}
JOBS=${JOBS:-$(nproc)}
OUT=${OUT:-out/nightly}
PIPELINE=${PIPELINE:-icp}   # the geometric pipeline, twice as fast; PIPELINE=inaf for the paper's method
# A 3 m ICP voxel instead of 1 m: a plausible "someone changed a default" regression (on
# simulated 02, 04, 06 it raised t_err by up to 260 % and ATE by up to 190 %).
DEGRADE=${DEGRADE:-icp_qe.voxel_size=3.0}
ROOT=$OUT/kitti-$FRAMES   # one root per frame count, so changing FRAMES never mixes drives
LIST=$(echo $SEQUENCES | tr ' ' ',')
COMMON=(--kitti-root "$ROOT" --sequences "$LIST" --pipeline "$PIPELINE" --executor "$EXECUTOR" --jobs "$JOBS" --cache-dir "$OUT/cache")

echo "== 1. simulate KITTI $LIST, $FRAMES frames each, into $ROOT"
for s in $SEQUENCES; do
  [ -f "$ROOT/poses/$s.txt" ] && continue   # already simulated
  $BIN simulate --trajectory "kitti:$s" --frames "0:$FRAMES" --format kitti --seed 1 --out "$ROOT" --overwrite > /dev/null &
  while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n; done
done
wait

echo "== 2. baseline"
$BIN regress "${COMMON[@]}" --out "$OUT/baseline-run" --baseline "$OUT/baseline.json" --update-baseline

echo "== 3. tonight's run against the baseline (the stages are cached: quick)"
$BIN regress "${COMMON[@]}" --out "$OUT/tonight" --baseline "$OUT/baseline.json"

echo "== 4. the same with --set $DEGRADE: the gate must fail"
status=0
$BIN regress "${COMMON[@]}" --out "$OUT/degraded" --baseline "$OUT/baseline.json" --set "$DEGRADE" || status=$?
sed -n '/^## Gate/,/^## Sequences/p' "$OUT/degraded/regression.md" | sed '$d'
if [ "$status" -ne 1 ]; then
  echo "expected exit 1 from the degraded run, got $status" >&2
  exit 1
fi
echo "degraded run: exit 1, as it should; reports in $OUT/{baseline-run,tonight,degraded}/regression.md"
