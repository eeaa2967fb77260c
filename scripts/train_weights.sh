#!/usr/bin/env bash
# Trains the shipped checkpoints (inaf_batch/weights/{icp_qe,dl_pe,direct,attention,inaf}.pt) from nothing:
# simulates urban drives along the real KITTI 00-08 motion (300 frames each, 04 whole, 01 on the highway),
# a tunnel, two stop-and-go tunnels and a suburban drive (sequences 11-14), two tunnels with turns (25, 27) and the drives that
# direct and inaf validate on (15-19, 26), then trains icp_qe, dl_pe, and direct, attention and inaf (which fuse dl_pe's
# frozen encoder), and copies the best checkpoints into inaf_batch/weights/.
# Resumes where it stopped. DEVICE=cuda trains on a GPU.
#   scripts/train_weights.sh [WORK_DIR]     (default out/train)
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
WORK=${1:-out/train}
DATA=$WORK/data
CLI=.venv/bin/inaf-batch
for spec in 00:100:400 01:100:400 02:100:400 03:100:400 04:0:271 05:100:400 06:100:400 07:100:400 08:100:400; do
  IFS=: read -r seq first last <<< "$spec"
  [ -f "$DATA/poses/$seq.txt" ] || $CLI simulate --trajectory "kitti:$seq" --frames "$first:$last" --seed 1 --out "$DATA"
done
# Trained on by none: KITTI 09 and 10, the urban seeds 2 and up, and the tunnels at seeds 6, 7 and 9 and up (8: the tunnels with turns).
[ -f "$DATA/poses/11.txt" ] || $CLI simulate --trajectory corridor --frames 0:300 --seed 3 --sequence 11 --out "$DATA"
[ -f "$DATA/poses/12.txt" ] || $CLI simulate --trajectory stop-and-go --scene corridor --frames 0:300 --seed 4 --sequence 12 --out "$DATA"
[ -f "$DATA/poses/13.txt" ] || $CLI simulate --trajectory kitti:05 --scene suburban --frames 500:800 --seed 1 --sequence 13 --out "$DATA"
[ -f "$DATA/poses/14.txt" ] || $CLI simulate --trajectory stop-and-go --scene corridor --frames 0:300 --seed 5 --sequence 14 --out "$DATA"
[ -f "$DATA/poses/25.txt" ] || $CLI simulate --trajectory turns --scene corridor --frames 0:300 --seed 8 --sequence 25 --out "$DATA"
[ -f "$DATA/poses/27.txt" ] || $CLI simulate --trajectory kitti:00 --scene corridor --frames 0:300 --seed 8 --sequence 27 --out "$DATA"
# Validation drives of their own (seeds 3, 6 and 7, segments none of the others use): direct and inaf keep their best epoch on them.
[ -f "$DATA/poses/15.txt" ] || $CLI simulate --trajectory kitti:06 --frames 500:700 --seed 3 --sequence 15 --out "$DATA"
[ -f "$DATA/poses/16.txt" ] || $CLI simulate --trajectory kitti:00 --scene suburban --frames 1500:1700 --seed 3 --sequence 16 --out "$DATA"
[ -f "$DATA/poses/17.txt" ] || $CLI simulate --trajectory kitti:01 --frames 400:600 --seed 3 --sequence 17 --out "$DATA"
[ -f "$DATA/poses/18.txt" ] || $CLI simulate --trajectory corridor --frames 0:200 --seed 6 --sequence 18 --out "$DATA"
[ -f "$DATA/poses/19.txt" ] || $CLI simulate --trajectory stop-and-go --scene corridor --frames 0:300 --seed 7 --sequence 19 --out "$DATA"
[ -f "$DATA/poses/26.txt" ] || $CLI simulate --trajectory kitti:07 --scene corridor --frames 600:900 --seed 6 --sequence 26 --out "$DATA"
common=(--data "$DATA" --train 00-08,11-14 --cache-dir "$WORK/cache" --device "${DEVICE:-cpu}")
$CLI train "${common[@]}" --pipeline icp_qe --out "$WORK/icp_qe"
$CLI train "${common[@]}" --pipeline dl_pe --out "$WORK/dl_pe" --window 8 --batch-size 2 --epochs 16 --patience 3
# the fusions, on dl_pe's frozen encoder; direct and inaf with the tunnels with turns, validated on drives of their own
$CLI train "${common[@]}" --pipeline attention --out "$WORK/attention" --encoder "$WORK/dl_pe/dl_pe.pt"
fused=(--data "$DATA" --train 00-08,11-14,25,27 --val 15-19,26 --cache-dir "$WORK/cache" --device "${DEVICE:-cpu}" --encoder "$WORK/dl_pe/dl_pe.pt")
$CLI train "${fused[@]}" --pipeline direct --out "$WORK/direct"
# inaf: the loss also on its motion gate's mix of the branches, so that the gate itself leaves ICP
# where ICP stalls; all 200 epochs (the validation loss is noisy), the best on the validation drives
$CLI train "${fused[@]}" --pipeline inaf --out "$WORK/inaf" --base-weight 1 --patience 200
for name in icp_qe dl_pe direct attention inaf; do
  cp "$WORK/$name/$name.pt" "inaf_batch/weights/$name.pt"
done
.venv/bin/python -m inaf_batch.weights   # their digests, which key a run without loading them
echo "weights in inaf_batch/weights/: $(ls inaf_batch/weights/*.pt | xargs -n1 basename | tr '\n' ' ')"
