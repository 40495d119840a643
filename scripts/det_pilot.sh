#!/usr/bin/env bash
# The pilot table of the detector's training options: PointRCNN (`det-sim`) at one fixed pilot
# budget, PointRCNN's rules (row "base") and each option changed alone, then the options of
# the det-sim presets together (row "all").
#
#   usage: scripts/det_pilot.sh [OUT] [CACHE] [SEED] [BUDGET override ...]
#     OUT     runs folder                       (default runs/pilot)
#     CACHE   simulated frames, generated once  (default: ~/.cache/pointenet/simulated; "" = default)
#     SEED    train.seed of every row           (default 0)
#     BUDGET  overrides given to every row      (default: the pilot budget below)
#
# Every row is one run of scripts/table7_ablation.sh in OUT/<row> (so two copies of this script
# side by side share the rows through its claims; one thread each):
#
#   nohup scripts/det_pilot.sh runs/pilot > pilot-a.log 2>&1 &
#   nohup scripts/det_pilot.sh runs/pilot > pilot-b.log 2>&1 &
#   python scripts/det_pilot_report.py runs/pilot
set -euo pipefail
OUT=${1:-runs/pilot}
CACHE=${2:-}
CACHE=${CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/pointenet/simulated}
SEED=${3:-0}
shift $(( $# < 3 ? $# : 3 ))
BUDGET=("$@")
if [ ${#BUDGET[@]} -eq 0 ]; then
  BUDGET=(train.epochs=2 data.train_size=1000 data.val_size=100 data.test_size=300)
fi
# The pilot's frame size and test-time proposal NMS (the presets' values when it ran).
BUDGET+=(data.num_points=4096 model.num_points=4096 model.rpn.nms_test=0.85)
# Every row starts from BASE, PointRCNN's rules (the det-sim presets' values before the pilot), and
# changes what its name says; the last row changes them all to the det-sim presets' values when the
# pilot ran (the presets now sample points with data.sampling=range_weighted).
BASE="train.schedule_per=epoch train.warmup_epochs=0 train.grad_clip=null model.rpn.beta=1.0"
BASE="$BASE model.box_coder=bin model.head_norm=bn model.rpn.proposal_nms=per_class data.sampling=far"
STEP="train.schedule_per=step train.warmup_epochs=0.5"
# row name | overrides after BASE (space separated)
ROWS=(
  "base|"
  "agnostic-proposals|model.rpn.proposal_nms=agnostic"
  "step-warmup|$STEP"
  "stratified|data.sampling=stratified"
  "beta-1-9|model.rpn.beta=0.111"
  "residual|model.box_coder=residual"
  "head-norm-none|model.head_norm=none"
  "clip10|train.grad_clip=10"
  "all|$STEP train.grad_clip=10 model.rpn.beta=0.111 data.sampling=stratified"
)
here="$(cd "$(dirname "$0")" && pwd)"
status=0
for row in "${ROWS[@]}"; do
  name=${row%%|*}; read -r -a extra <<< "$BASE ${row#*|}"
  "$here/table7_ablation.sh" "$OUT/$name" "$CACHE" "$SEED" det-sim "${BUDGET[@]}" "${extra[@]}" || status=1
done
exit $status
