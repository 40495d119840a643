#!/usr/bin/env bash
# The paper's Table 7 ablation (PointRCNN alone, + MGE, + MGE + DSE without d, + MGE + DSE with d)
# on the simulator benchmark: the four det-sim*.yaml presets, identical except the plug-in, the same
# seed, frames and epochs; one after the other on one thread each.
#   usage: scripts/table7_ablation.sh [OUT] [CACHE] [SEEDS]      e.g. ... runs/det-ablation "" "0 1 2"
# Every run writes OUT/<preset>[-s<seed>]/{metrics.json,log.csv,best.pt,wall.txt} (no suffix for
# seed 0); the simulated frames are generated once into CACHE (default OUT/cache) and read back by
# the later runs. scripts/table7_report.py prints the tables of docs/detection-results.md.
set -euo pipefail
OUT=${1:-runs/det-ablation}
CACHE=${2:-$OUT/cache}
SEEDS=${3:-0}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
for seed in $SEEDS; do
  for preset in det-sim det-sim-mge det-sim-mge-dse-nod det-sim-mge-dse; do
    dir="$OUT/$preset"; [ "$seed" = 0 ] || dir="$dir-s$seed"
    [ -f "$dir/metrics.json" ] && continue
    resume=(); [ -f "$dir/last.pt" ] && resume=(--resume "$dir/last.pt")
    start=$(date +%s)
    pointenet detect train --preset "$preset" --out "$dir" --no-progress --json "${resume[@]}" \
      data.cache="$CACHE" train.seed="$seed"
    echo "$(( $(date +%s) - start ))" > "$dir/wall.txt"
  done
done
