#!/usr/bin/env bash
# The paper's Table 5 ablation (geometry branches x aggregation) on the ModelNet10 train split,
# 10 % held out for validation.  Five rows x two seeds, the same budget for every run
# (preset `modelnet10`, EPOCHS epochs of its recipe, cosine schedule over those epochs).
#   usage: scripts/table5_ablation.sh ROOT/modelnet10 [OUT] [EPOCHS]
# Runs one after the other on one thread each; prints nothing itself: every run writes
# OUT/<row>-s<seed>/metrics.json and log.csv.  docs/results.md tabulates them.
set -euo pipefail
DATA=${1:?usage: $0 MODELNET10_ROOT [OUT] [EPOCHS]}
OUT=${2:-runs/table5}
EPOCHS=${3:-4}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
declare -A ROWS=(
  [spatial]="model.branches=[spatial] model.aggregation=maa"
  [spatial-normal]="model.branches=[spatial,normal] model.aggregation=maa"
  [spatial-curvature]="model.branches=[spatial,curvature] model.aggregation=maa"
  [all-concat]="model.branches=[spatial,normal,curvature] model.aggregation=concat"
  [all-maa]="model.branches=[spatial,normal,curvature] model.aggregation=maa"
)
for seed in 0 1; do
  for row in spatial spatial-normal spatial-curvature all-concat all-maa; do
    dir="$OUT/$row-s$seed"
    [ -f "$dir/metrics.json" ] && continue
    resume=(); [ -f "$dir/last.pt" ] && resume=(--resume "$dir/last.pt")
    pointenet train --preset modelnet10 --data "folder:$DATA" --out "$dir" --no-progress \
      "${resume[@]}" train.epochs="$EPOCHS" train.seed="$seed" ${ROWS[$row]}
  done
done
