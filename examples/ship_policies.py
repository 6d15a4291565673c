"""Evaluate finished curriculum runs and copy them into assets/policies/ with their recipe.

    python examples/ship_policies.py --karl runs/karl_final --earl runs/earl_final --episodes 1000
"""

import argparse
import json
from pathlib import Path

from karl.assets import ASSETS_DIR
from karl.control.ship import ship_policy, stage_summaries, write_readme
from karl.control.train import POLICY_FILE, stage_dir
from karl.eval.stage_eval import evaluate_stage

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--karl", type=Path, required=True)
    ap.add_argument("--earl", type=Path, required=True)
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    dest = ASSETS_DIR / "policies"
    records = {}
    for name, run in (("karl", args.karl), ("earl", args.earl)):
        final = stage_dir(run, len(stage_summaries(run)) - 1) / POLICY_FILE
        ev = {
            "KARL stage 5 (W_KARL, 70 % linear / 30 % random, 30 % blackouts, 35 s)": evaluate_stage(
                5, curriculum="karl", policy=final, episodes=args.episodes, seed=args.seed, judge="physics"),
            "EARL stage 2 (W_EARL, 70 % linear / 30 % random, 30 % blackouts, 35 s)": evaluate_stage(
                2, curriculum="earl", policy=final, episodes=args.episodes, seed=args.seed, judge="physics"),
        }
        ship_policy(run, name, dest, evaluation=ev)
        records[name] = json.loads((dest / f"{name}.json").read_text())
        print(name, {k: (v["success_pct"], v["collision_pct"], v["median_time_to_grasp_s"]) for k, v in ev.items()})
    write_readme(dest, records)
