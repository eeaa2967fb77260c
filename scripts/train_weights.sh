#!/usr/bin/env bash
# Trains the shipped checkpoints (inaf_batch/weights/{icp_qe,dl_pe,direct,attention,inaf}.pt) from nothing:
# simulates drives along the real KITTI 00-08 motion (400 frames each, 04 whole), then trains
# icp_qe, dl_pe, and direct, attention and inaf (which fuse dl_pe's frozen encoder), and copies the best checkpoints
# into inaf_batch/weights/. About 45 minutes on 2 CPU cores. Resumes where it stopped.
#   scripts/train_weights.sh [WORK_DIR]     (default out/train)
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
WORK=${1:-out/train}
DATA=$WORK/data
CLI=.venv/bin/inaf-batch
for spec in 00:100:500 01:100:500 02:100:500 03:100:500 04:0:271 05:100:500 06:100:500 07:100:500 08:100:500; do
  IFS=: read -r seq first last <<< "$spec"
  if [ ! -f "$DATA/poses/$seq.txt" ]; then
    $CLI simulate --trajectory "kitti:$seq" --frames "$first:$last" --format kitti --seed 1 --out "$DATA"
  fi
done
common=(--data "$DATA" --train 00-08 --cache-dir "$WORK/cache")
$CLI train "${common[@]}" --pipeline icp_qe --out "$WORK/icp_qe"
$CLI train "${common[@]}" --pipeline dl_pe --out "$WORK/dl_pe" --epochs 15 --chained-weight 0
for name in direct attention inaf; do  # the fusions, on dl_pe's frozen encoder
  $CLI train "${common[@]}" --pipeline "$name" --out "$WORK/$name" --encoder "$WORK/dl_pe/dl_pe.pt"
done
for name in icp_qe dl_pe direct attention inaf; do
  cp "$WORK/$name/$name.pt" "inaf_batch/weights/$name.pt"
done
echo "weights in inaf_batch/weights/: $(ls inaf_batch/weights/*.pt | xargs -n1 basename | tr '\n' ' ')"
