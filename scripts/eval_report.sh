#!/usr/bin/env bash
# Re-run every table of the evaluation report and the seed spread, in two processes (one per core), then
# rebuild report.md and the plots:
#
#   bash scripts/eval_report.sh [OUT (default docs/eval/report)] [EPISODES (default 100)] [SEED (default 9000)] \
#                               [RUNS (default runs/real)]
#
# Tables A, B, E in one process; C, D, the per-object table and the seed spread in the other.  The seed spread
# covers every finished training seed of KARL and EARL under RUNS: runs/real/, or a committed archive of
# scripts/archive_runs.sh such as assets/runs/real-2026-12-21, so that the report names files a clone has.
# Logs: runs/eval/report_A.log, report_B.log.  Takes about 16 min at 100 episodes per cell on the project's
# 2-core machine with nothing else running (about 71 min at 500).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-docs/eval/report}
EPISODES=${2:-100}
SEED=${3:-9000}
RUNS=${4:-runs/real}
[ -d "$RUNS" ] || { echo "eval_report: no such runs folder $RUNS" >&2; exit 2; }
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONHASHSEED=0
mkdir -p "$OUT" runs/eval
rm -f "$OUT/run.json"  # a fresh run: the policies and tables of this one only
seeds=()
for run in "$RUNS"/karl_s* "$RUNS"/earl_s*; do
  [ -d "$run" ] || continue
  case $run in *.log) continue ;; esac
  cur=$(basename "$run" | sed 's/_s[0-9]*$//')
  case $cur in karl) last=5 ;; earl) last=2 ;; *) continue ;; esac
  # the final stage's last finished part (its last finished tail), as karl.control.train.final_policy says
  pol=$(.venv/bin/python -c 'import sys; from karl.control.train import final_policy; print(final_policy(sys.argv[1], int(sys.argv[2])))' "$run" "$last")
  [ -f "$pol" ] && seeds+=(--seed-policy "$cur=$pol")
done
common=(--out "$OUT" --episodes "$EPISODES" --seed "$SEED")
.venv/bin/karl eval all "${common[@]}" --tables speed,time-limit,ablation > runs/eval/report_A.log 2>&1 &
first=$!
sleep 20  # the first process writes nothing shared before its first table; stagger the starts anyway
.venv/bin/karl eval all "${common[@]}" --tables workspace,tracking-loss,objects "${seeds[@]}" > runs/eval/report_B.log 2>&1
wait "$first"
.venv/bin/karl eval all "${common[@]}" --report-only
