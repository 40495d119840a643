#!/usr/bin/env bash
# The paper's Table 7 ablation on the simulator benchmark, for both detectors on the shared
# backbone: every preset x every seed with `pointenet detect train`, one thread per run.
#
#   usage: scripts/table7_ablation.sh [OUT] [CACHE] [SEEDS] [PRESETS] [EXTRA override ...]
#     OUT      runs folder                          (default results/table7: the committed table;
#              its finished runs are skipped, so the default continues it)
#     CACHE    simulated frames, generated once     (default OUT/cache; "" = default)
#     SEEDS    train.seed values, space separated   (default "0 1 2")
#     PRESETS  space separated preset names         (default: the rows below; "" = default)
#     EXTRA    key=value overrides given to every run, e.g. train.epochs=10 (the presets'
#              defaults are the benchmark: 1,000 / 100 / 300 frames, 5 epochs)
#
# Default rows: the five rows of the paper's Table 7 (with the control) and the learned d on the
# two-stage detector (pointrcnn), the detector that converges at the presets' 5-epoch budget:
#   det-sim                       PointRCNN alone
#   det-sim-mge                   + MGE
#   det-sim-mge-dse-nod           + MGE + DSE without d (focal loss, alpha 0.25)
#   det-sim-mge-dse-nod-noalpha   control: + MGE + DSE without d, alpha none (differs from the
#                                 next row only in d)
#   det-sim-mge-dse               + MGE + DSE with d (the full plug-in)
#   det-sim-mge-dse-learned       + MGE + DSE, d learned from the task loss
# then the single-stage detector (point-ssd) alone and with the full plug-in: det-sim-ssd,
# det-sim-ssd-mge-dse (its other rows, det-sim-ssd-mge, ...-nod, ...-nod-noalpha, ...-learned,
# are presets too: name them in PRESETS).
#
# Every run writes OUT/<preset>-s<seed>/{config.yaml,log.csv,last.pt,best.pt,metrics.json,wall.txt}
# (always with the seed suffix; wall.txt: the run's seconds, summed over the legs of a run that was
# interrupted and resumed, then with a second line "resumed"). Seeds are the outer loop: every
# preset's seed 0 comes before any seed 1. A folder with metrics.json is done and skipped; one with
# last.pt is resumed; one with run files but no last.pt (stopped in its first epoch) starts over
# (the seconds of its earlier legs dropped).
#
# Two (or more) copies may run side by side on the same OUT and share the work: before training a
# run, a copy claims it with an atomic `mkdir OUT/<preset>-s<seed>.claim` (holding a file `owner`:
# host, pid, start time) and skips runs that another copy has claimed; the claim is removed when
# the run is done or the copy is interrupted (Ctrl-C, kill). Each copy trains one run at a time on
# one thread (OMP_NUM_THREADS=1), so two copies use two cores:
#
#   nohup scripts/table7_ablation.sh results/table7 "" "0 1 2" > table7-a.log 2>&1 &
#   nohup scripts/table7_ablation.sh results/table7 "" "0 1 2" > table7-b.log 2>&1 &
#
# Give every copy the same SEEDS, PRESETS and EXTRA. The simulated frames are generated in the first
# epochs and stored in CACHE (written atomically): copies started together may both simulate a
# frame that is not cached yet, which costs time once and changes nothing.
#
# Stale claims: a copy killed with SIGKILL, or a machine that went down, leaves its claim behind,
# and a run that fails (an error in training) keeps its claim with a file `failed` in it, so that
# the other copy does not repeat the failure; a copy that meets a claimed run says so and goes on.
# When no copy is running (check the pid in OUT/<run>.claim/owner: `ps -p PID`), clear a claim with
#   rm -r OUT/<preset>-s<seed>.claim          (all of them: rm -r OUT/*.claim)
# and start the script again: the run resumes from its last.pt.
#
# The exit status is 1 when a run failed in this copy, else 0. scripts/table7_report.py OUT
# prints the tables (mean ± std over seeds, paired differences, seconds per training frame).
set -euo pipefail
OUT=${1:-results/table7}
CACHE=${2:-}
CACHE=${CACHE:-$OUT/cache}
SEEDS=${3:-0 1 2}
ROWS="det-sim det-sim-mge det-sim-mge-dse-nod det-sim-mge-dse-nod-noalpha det-sim-mge-dse det-sim-mge-dse-learned"
ROWS="$ROWS det-sim-ssd det-sim-ssd-mge-dse"
PRESETS=${4:-$ROWS}
shift $(( $# < 4 ? $# : 4 ))
EXTRA=("$@")
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
if [ -z "${POINTENET:-}" ]; then
  if command -v pointenet > /dev/null; then POINTENET=pointenet
  else POINTENET="$(cd "$(dirname "$0")/.." && pwd)/.venv/bin/pointenet"; fi
fi
mkdir -p "$OUT"

claim=""                                   # the claim this copy holds (removed on interruption)
child=""                                   # the training process (run in the background, so that
release() {                                # a signal reaches this script at once)
  if [ -n "$child" ]; then                 # interrupted: stop the run, keep its time so far
    kill -TERM "$child" 2> /dev/null || true; wait "$child" 2> /dev/null || true
    [ -d "$dir" ] && echo "$(( $(date +%s) - start ))" >> "$dir/wall.partial"
  fi
  child=""
  if [ -n "$claim" ]; then rm -rf "$claim"; fi
  claim=""
}
trap 'release; exit 130' INT
trap 'release; exit 143' TERM HUP
trap 'release' EXIT

failed=()
for seed in $SEEDS; do
  for preset in $PRESETS; do
    run="$preset-s$seed"; dir="$OUT/$run"
    [ -f "$dir/metrics.json" ] && continue
    if ! mkdir "$OUT/$run.claim" 2> /dev/null; then
      owner=$( { tr '\n' ' ' < "$OUT/$run.claim/owner"; } 2> /dev/null || true)
      [ -e "$OUT/$run.claim/failed" ] && owner="$owner; FAILED"
      echo "skip $run: claimed by another copy (${owner:-starting})"
      continue
    fi
    claim="$OUT/$run.claim"
    echo "host $(hostname) pid $$ since $(date -u +%FT%TZ)" > "$claim/owner"
    if [ -f "$dir/metrics.json" ]; then   # another copy finished it between the test and the claim
      release; continue
    fi
    again=()
    if [ -f "$dir/last.pt" ]; then again=(--resume "$dir/last.pt")
    elif [ -d "$dir" ] && [ -n "$(ls -A "$dir")" ]; then   # starts over: earlier legs do not count
      again=(--overwrite); rm -f "$dir/wall.partial"
    fi
    echo "$(date -u +%FT%TZ) start $run ${again[*]:-} ${EXTRA[*]:-}"
    start=$(date +%s)
    "$POINTENET" detect train --preset "$preset" --out "$dir" --no-progress --json "${again[@]}" \
      data.cache="$CACHE" train.seed="$seed" "${EXTRA[@]}" &
    child=$!
    rc=0; wait "$child" || rc=$?
    child=""
    if [ "$rc" = 0 ]; then
      wall=$(( $(date +%s) - start ))
      if [ -f "$dir/wall.partial" ]; then    # earlier, interrupted legs of a resumed run
        while read -r leg; do wall=$(( wall + leg )); done < "$dir/wall.partial"; rm -f "$dir/wall.partial"
      fi
      echo "$wall" > "$dir/wall.txt"
      [ "${again[0]:-}" = --resume ] && echo resumed >> "$dir/wall.txt"
      echo "$(date -u +%FT%TZ) done $run in ${wall}s"
      release
    else
      echo "$(date -u +%FT%TZ) FAILED $run (exit $rc; claim kept: $claim; see the notes at the top to clear it)"
      date -u +%FT%TZ > "$claim/failed"
      claim=""; failed+=("$run")
    fi
  done
done
if [ ${#failed[@]} -gt 0 ]; then
  echo "failed: ${failed[*]}"
  exit 1
fi
