#!/usr/bin/env bash
# Train the real-task policies from scratch: KARL and EARL per training seed, and the two ablations of
# experiment E.  Each run writes runs/real/<curriculum>_s<seed>/stage<N>/ (policy.pt, checkpoint.pt,
# summary.json with steps and wall time, tensorboard) and a plain log runs/real/<curriculum>_s<seed>.log.
# Re-running the script continues every unfinished run from its last checkpoint (--resume) and skips
# finished stages, so it can be stopped and started at will.  Ship with scripts/ship_real_task.py.
#
#   bash scripts/train_real_task.sh [SEEDS (default "0")] [CURRICULA (default "karl earl karl_no_ekf earl_ekf")]
#
# Runs go one after another (each uses both cores: the simulator and the PPO update); the ablations are
# trained for the first seed only.
set -euo pipefail
cd "$(dirname "$0")/.."
SEEDS=${1:-0}
CURRICULA=${2:-karl earl karl_no_ekf earl_ekf}
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONHASHSEED=0
mkdir -p runs/real
first=${SEEDS%% *}
for seed in $SEEDS; do
  for cur in $CURRICULA; do
    case $cur in
      karl_no_ekf|earl_ekf) [ "$seed" = "$first" ] || continue ;;
    esac
    case $cur in karl|karl_no_ekf) stages=0..5 ;; *) stages=0..2 ;; esac
    out=runs/real/${cur}_s${seed}
    resume=()
    [ -d "$out" ] && resume=(--resume)
    echo "== $cur seed $seed -> $out ${resume[*]:-}"
    .venv/bin/karl train --stage "$stages" --curriculum "$cur" --seed "$seed" --out "$out" "${resume[@]}" \
      >> "$out.log" 2>&1 </dev/null
  done
done
