#!/usr/bin/env bash
# Keep a set of finished training runs in git, small enough to commit: every part's summary.json and wall.json
# and each run's final policy (its final stage's last finished tail), in the run-folder layout that
# scripts/ship_real_task.py --runs reads.  Checkpoints and tensorboard logs are left out (runs/ is not kept
# between sessions; this folder is).
#
#   bash scripts/archive_runs.sh [SRC (default runs/real)] DEST
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -eq 1 ]; then SRC=runs/real; DEST=$1; else SRC=${1:?SRC}; DEST=${2:?DEST}; fi
[ -d "$SRC" ] || { echo "archive_runs: no such folder $SRC" >&2; exit 2; }
mkdir -p "$DEST"
for run in "$SRC"/*_s*; do
  [ -d "$run" ] || continue
  name=$(basename "$run")
  cur=${name%_s*}
  case $cur in karl|karl_no_ekf) last=5 ;; earl|earl_ekf) last=2 ;; *) continue ;; esac
  pol=$(.venv/bin/python -c 'import sys; from pathlib import Path; from karl.control.train import final_policy; print(final_policy(Path(sys.argv[1]), int(sys.argv[2])))' "$run" "$last")
  [ -f "$pol" ] || { echo "archive_runs: $run has not finished (no $pol); skipped" >&2; continue; }
  (cd "$SRC" && find "$name" \( -name summary.json -o -name wall.json \) -print) | while read -r f; do
    mkdir -p "$DEST/$(dirname "$f")"
    cp "$SRC/$f" "$DEST/$f"
  done
  rel=${pol#"$SRC"/}
  mkdir -p "$DEST/$(dirname "$rel")"
  cp "$pol" "$DEST/$rel"
  echo "archived $run -> $DEST/$name (final policy $rel)"
done
