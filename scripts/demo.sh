#!/usr/bin/env bash
# Set everything up and run the main job: one simulated episode of the pipeline
# (video + summary in out/run/).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
.venv/bin/karl run --object "${KARL_OBJECT:-cereal box}" --seed "${KARL_SEED:-1}" --out out/run "$@"
