#!/usr/bin/env bash
# The paper's Table 5 ablation (geometry branches x aggregation) on the ModelNet10 train split,
# 10 % held out for validation (carved by the seed).  Five rows x SEEDS seeds at the same budget:
# preset `modelnet10`, EPOCHS epochs of its recipe (cosine over those epochs), POINTS points.
# Each run's last epoch is scored under the validation protocol (clean and shifted, see
# scripts/validation_protocol.py) into OUT/<row>-s<seed>/protocol.json.
#   usage: scripts/table5_ablation.sh ROOT/modelnet10 [OUT] [EPOCHS] [POINTS] [SEEDS]
# Runs one after the other on one thread each; prints nothing itself; a second copy started with
# the same arguments takes the runs the first has not started (two cores: two copies); after an
# interrupted run, remove its OUT/<row>-s<seed>.claim folder and start again (it resumes).
# scripts/table5_report.py tabulates OUT.
set -euo pipefail
DATA=${1:?usage: $0 MODELNET10_ROOT [OUT] [EPOCHS] [POINTS] [SEEDS]}
OUT=${2:-runs/table5}
EPOCHS=${3:-10}
POINTS=${4:-512}
SEEDS=${5:-"0 1 2"}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
HERE=$(cd "$(dirname "$0")" && pwd)
declare -A ROWS=(
  [spatial]="model.branches=[spatial] model.aggregation=maa"
  [spatial-normal]="model.branches=[spatial,normal] model.aggregation=maa"
  [spatial-curvature]="model.branches=[spatial,curvature] model.aggregation=maa"
  [all-concat]="model.branches=[spatial,normal,curvature] model.aggregation=concat"
  [all-maa]="model.branches=[spatial,normal,curvature] model.aggregation=maa"
)
mkdir -p "$OUT"
for seed in $SEEDS; do
  for row in all-maa spatial all-concat spatial-normal spatial-curvature; do
    dir="$OUT/$row-s$seed"
    [ -f "$dir/protocol.json" ] && continue
    mkdir "$dir.claim" 2>/dev/null || continue  # another copy of this script runs it
    if [ ! -f "$dir/metrics.json" ]; then
      resume=(); [ -f "$dir/last.pt" ] && resume=(--resume "$dir/last.pt")
      pointenet train --preset modelnet10 --data "folder:$DATA" --out "$dir" --no-progress \
        "${resume[@]}" train.epochs="$EPOCHS" train.seed="$seed" model.num_points="$POINTS" \
        data.num_points="$POINTS" ${ROWS[$row]}
    fi
    python "$HERE/validation_protocol.py" --data "folder:$DATA" --checkpoint "$dir/last.pt" \
      --shifted-only --json > "$dir/protocol.json.part"
    mv "$dir/protocol.json.part" "$dir/protocol.json"
    rmdir "$dir.claim"
  done
done
