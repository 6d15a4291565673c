#!/usr/bin/env bash
# The first milestone's shipped policies judged on the real task (cell-safe arm limits, physics-judged grasps
# inside the episode, measured re-registration, EARL without re-registration, per-episode seeding):
# the honest baseline before retraining.  Writes docs/eval/real-task/*.json; about 45 min on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl}
OUT=${OUT:-docs/eval/real-task}
N=${N:-200}
mkdir -p "$OUT"
K=".venv/bin/karl"
time $K eval stage 5 --curriculum karl --episodes 1000 --seed 9000 --json > "$OUT/stage5-karl-cylinder.json"
$K eval stage 5 --curriculum karl --episodes 480 --seed 9000 --object all --json > "$OUT/stage5-karl-all-objects.json"
$K eval stage 5 --curriculum karl --policy assets/policies/earl.pt --episodes 480 --seed 9000 --object all --json \
  > "$OUT/stage5-earl-all-objects.json"
for e in speed time-limit workspace tracking-loss ablation; do
  $K eval "$e" --episodes "$N" --seed 9000 --object builtin --out "$OUT/$e.json" > /dev/null
done
