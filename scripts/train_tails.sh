#!/usr/bin/env bash
# Train the final-stage tails of every finished real-task run (two runs at a time, one per core): KARL and
# EARL per training seed, the two ablations.  `karl train --resume` skips the finished stages and trains
# only what is missing, so this is scripts/train_real_task.sh for runs whose stages all finished before
# the tails existed, in parallel.
#
# Each pair of runs trains together; list the seeds of the shipped policies first to have them soonest.
#
#   bash scripts/train_tails.sh [SEEDS (default "0 1 2")]   (ABLATION_SEED, default 0: the ablations' run)
set -euo pipefail
cd "$(dirname "$0")/.."
SEEDS=${1:-0 1 2}
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONHASHSEED=0
jobs_list=()
for seed in $SEEDS; do
  for cur in karl earl; do jobs_list+=("$cur $seed"); done
done
ab=${ABLATION_SEED:-0}
jobs_list+=("karl_no_ekf $ab" "earl_ekf $ab")
run() {
  local cur=$1 seed=$2 stages
  case $cur in karl|karl_no_ekf) stages=0..5 ;; *) stages=0..2 ;; esac
  local out=runs/real/${cur}_s${seed}
  [ -d "$out" ] || { echo "skip $out (no run)"; return 0; }
  echo "== $cur seed $seed -> $out (tails)"
  .venv/bin/karl train --stage "$stages" --curriculum "$cur" --seed "$seed" --out "$out" --resume >> "$out.log" 2>&1 </dev/null
}
i=0
while [ $i -lt ${#jobs_list[@]} ]; do
  run ${jobs_list[$i]} &
  a=$!
  if [ $((i + 1)) -lt ${#jobs_list[@]} ]; then run ${jobs_list[$((i + 1))]}; fi
  wait $a
  i=$((i + 2))
done
